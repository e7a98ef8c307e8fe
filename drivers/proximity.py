"""The proximity driver: the three VL53L0X sensors of the distal section on one I2C bus,
published on `sensor/proximity` at their measurement rate (docs/protocol.md, Agents and
Keys; docs/hardware.md)."""

from __future__ import annotations

import argparse
import importlib
import logging
import time
from collections.abc import Callable, Sequence

from drivers.tca9548a import ChannelBus, Multiplexer, MultiplexerError
from drivers.vl53l0x import (
    DEFAULT_ADDRESS,
    MODEL_ID,
    VL53L0X,
    SensorTimeout,
    SMBusLike,
    VL53L0XError,
)
from tendril import keys
from tendril.agent import Agent, every
from tendril.config import Config, Sensors
from tendril.messages import Proximity
from tendril.ranging import STATUS_READ_ERROR, reading_from_device_mm

READ_TIMEOUT_BUDGETS = 4
"""A measurement not ready within this many timing budgets is a read error."""
FIRST_ADDRESS, LAST_ADDRESS = 0x08, 0x77
"""The 7-bit addresses I2C leaves free for devices."""


class ProximityError(RuntimeError):
    """The driver cannot go on; the message says what to check."""


def load_factory(spec: str) -> Callable[[int], SMBusLike]:
    """The callable named `module:attribute` that opens a bus by number (smbus2:SMBus)."""
    module, _, attribute = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), attribute)
    except (ImportError, AttributeError) as e:
        raise ProximityError(f"--bus-factory {spec}: {e}") from e


def open_bus(factory: Callable[[int], SMBusLike], number: int) -> SMBusLike:
    """The I2C bus /dev/i2c-<number>, or a `ProximityError` saying what to check."""
    path = f"/dev/i2c-{number}"
    try:
        return factory(number)
    except FileNotFoundError as e:
        raise ProximityError(
            f"I2C bus {number} ({path}) does not exist: enable I2C (Raspberry Pi: "
            "raspi-config > Interface Options > I2C, or dtparam=i2c_arm=on in config.txt, "
            "then reboot), list the buses with `ls /dev/i2c-*`, and choose one with "
            "--set sensors.i2c_bus=N") from e
    except PermissionError as e:
        raise ProximityError(
            f"no permission to open I2C bus {number} ({path}): add the user to the i2c "
            "group (sudo usermod -aG i2c $USER, then log in again)") from e
    except OSError as e:
        raise ProximityError(f"could not open I2C bus {number} ({path}): {e}") from e


def answers(bus: SMBusLike, address: int) -> bool:
    """Whether a VL53L0X answers at `address`; a `ProximityError` if another device does."""
    try:
        found = VL53L0X(bus, address).model_id()
    except VL53L0XError:
        return False
    if found != MODEL_ID:
        raise ProximityError(
            f"the device at 0x{address:02X} has model id 0x{found:02X}, not the VL53L0X's "
            f"0x{MODEL_ID:02X}: another device holds that address; choose free ones with "
            "--set sensors.i2c_addresses=[...]")
    return True


def sensor_buses(bus: SMBusLike, cfg: Sensors) -> list[SMBusLike]:
    """The bus each sensor is reached on: `bus` itself, or with a multiplexer (checked
    first) the sensor's channel, one `ChannelBus` per channel.

    With `sensors.mux_address` set, a TCA9548A sits between the bus and the sensors, sensor
    i on channel `sensors.mux_channels[i]` (TI SCPS207: one control register, bit n
    connects channel n; a plain byte write sets it). Before each access to a sensor its
    channel is connected alone (a write only when it changes, and again after a failed
    transfer); sensors on different channels may share an address, e.g. all stay at 0x29
    and need no XSHUT sequence."""
    problem = cfg.mux_problem()
    if problem is not None:
        raise ProximityError(problem)
    if not cfg.mux_address:
        return [bus] * len(cfg.i2c_addresses)
    mux = Multiplexer(bus, cfg.mux_address)
    try:
        mux.check(cfg.i2c_bus)
    except MultiplexerError as e:
        raise ProximityError(f"sensors.mux_address: {e}") from e
    channels = {c: ChannelBus(mux, c) for c in set(cfg.mux_channels)}
    return [channels[c] for c in cfg.mux_channels]


def place_sensors(bus: SMBusLike, addresses: Sequence[int], log: logging.Logger,
                  indices: Sequence[int] | None = None) -> list[bool]:
    """Whether each sensor on `bus` (sensor numbers `indices`, default 0, 1, ...) answers
    at its address, after moving a sensor waiting at 0x29 to the first address that did
    not (VL53L0X_SetDeviceAddress). A sensor alone on its bus or channel may stay at 0x29.

    Every VL53L0X powers up at 0x29, so three on one bus must be moved to
    `sensors.i2c_addresses` (0x30, 0x31, 0x32) one at a time while the others are held in
    reset by their XSHUT pins; the address holds until power-down. GPIO is outside smbus2,
    so tendril does not drive XSHUT: the driver's start and `--readdress`, for a power-up
    script that releases XSHUT one sensor at a time (docs/hardware.md), move one sensor."""
    indices = list(range(len(addresses))) if indices is None else list(indices)
    bad = [a for a in addresses if not FIRST_ADDRESS <= a <= LAST_ADDRESS
           or (a == DEFAULT_ADDRESS and len(addresses) > 1)]
    if bad or len(set(addresses)) != len(addresses):
        raise ProximityError(
            f"sensors.i2c_addresses {[hex(a) for a in addresses]} must be distinct 7-bit "
            f"addresses in 0x{FIRST_ADDRESS:02X}-0x{LAST_ADDRESS:02X} other than 0x29 (0x29 "
            "only for a sensor alone on its multiplexer channel)")
    present = [answers(bus, a) for a in addresses]
    if not all(present) and answers(bus, DEFAULT_ADDRESS):
        i = present.index(False)
        VL53L0X(bus, DEFAULT_ADDRESS, f"sensor {indices[i]}").set_address(addresses[i])
        present[i] = answers(bus, addresses[i])
        log.info("moved sensor %d from 0x%02X to 0x%02X", indices[i], DEFAULT_ADDRESS,
                 addresses[i])
    return present


def place_all(buses: Sequence[SMBusLike], addresses: Sequence[int],
              log: logging.Logger) -> list[bool]:
    """`place_sensors` for the sensors of each bus (each multiplexer channel) in turn."""
    groups: dict[int, list[int]] = {}
    for index, bus in enumerate(buses):
        groups.setdefault(id(bus), []).append(index)
    present = [False] * len(addresses)
    for indices in groups.values():
        found = place_sensors(buses[indices[0]], [addresses[i] for i in indices], log, indices)
        for index, ok in zip(indices, found, strict=True):
            present[index] = ok
    return present


def where(index: int, cfg: Sensors) -> str:
    """Sensor `index`'s address, and its multiplexer channel if any."""
    text = f"0x{cfg.i2c_addresses[index]:02X}"
    if cfg.mux_address:
        text += f" on channel {cfg.mux_channels[index]} of the TCA9548A at 0x{cfg.mux_address:02X}"
    return text


def missing_sensor(index: int, cfg: Sensors) -> ProximityError:
    return ProximityError(
        f"sensor {index} does not answer at {where(index, cfg)}, and no sensor waits at 0x29 "
        "to take that address: check its wiring (VIN, GND, SDA, SCL), that its XSHUT pin is "
        f"high, and what answers on the bus with `i2cdetect -y {cfg.i2c_bus}`; sensors let "
        "out of reset together all move to the first address, so release their XSHUT pins "
        "one at a time (docs/hardware.md)")


class Ranging:
    """The sensors' readings, one per sensor per call, with their read errors counted and
    power-cycled or reset sensors brought back.

    A sensor that fails a read gets None with `STATUS_READ_ERROR` for that reading, and the
    error is counted and logged. One that stops answering at its address may have been
    power-cycled (a loose supply wire, a brown-out): it then waits at 0x29 with its power-on
    registers. On every such failed read a VL53L0X at 0x29 (on the sensor's multiplexer
    channel, if any) that answers is taken for that sensor: moved back to its address,
    initialised, ranging again, and logged. A sensor that answers but whose measurement
    does not come in time (reset in place, ranging stopped) is initialised again, once
    until it gives a reading. A failed read that is recovered does not count toward
    `sensors.max_read_errors`; one that is not (nothing answers at the address nor waits at
    0x29, or a second time-out in a row) does, and that many in a row stop the driver with
    a message naming the sensor. Without a multiplexer, sensors that lose power together
    all come back at 0x29 and cannot be told apart: the one address write moves them all,
    the others stay missing and stop the driver (release their XSHUT pins one at a time
    again)."""

    def __init__(self, sensors: Sequence[VL53L0X], cfg: Sensors, log: logging.Logger) -> None:
        self.sensors = list(sensors)
        self.cfg = cfg
        self.log = log
        self.timeout_s = READ_TIMEOUT_BUDGETS * cfg.timing_budget_s
        self.errors = [0] * len(sensors)
        """Failed reads of each sensor since start."""
        self.in_a_row = [0] * len(sensors)
        """Failed reads in a row that were not recovered."""
        self.recoveries = [0] * len(sensors)
        """Times each sensor was brought back."""
        self.reinitialised = [False] * len(sensors)
        """Re-initialised after a time-out, no reading since."""

    def read(self) -> tuple[tuple[float | None, ...], tuple[int, ...]]:
        """(range_mm, status) of every sensor, as sensor/proximity carries them."""
        readings = [self._read(i, sensor) for i, sensor in enumerate(self.sensors)]
        return tuple(r for r, _ in readings), tuple(s for _, s in readings)

    def _read(self, index: int, sensor: VL53L0X) -> tuple[float | None, int]:
        try:
            m = sensor.read(self.timeout_s)
        except VL53L0XError as e:
            self.errors[index] += 1
            if self._recover(index, sensor, e):
                self.recoveries[index] += 1
                self.in_a_row[index] = 0
                return None, STATUS_READ_ERROR
            self.in_a_row[index] += 1
            if self.in_a_row[index] >= self.cfg.max_read_errors:
                raise ProximityError(
                    f"{sensor} failed {self.in_a_row[index]} reads in a row (the last: {e}); "
                    "check its wiring and power, then start the driver again") from e
            self.log.warning("%s (read error %d since start)", e, self.errors[index])
            return None, STATUS_READ_ERROR
        self.in_a_row[index] = 0
        self.reinitialised[index] = False
        return reading_from_device_mm(m.range_mm, m.range_status, self.cfg)

    def _recover(self, index: int, sensor: VL53L0X, error: VL53L0XError) -> bool:
        """Bring back a sensor whose read failed with `error`, if it was reset: True when
        it is ranging again."""
        if isinstance(error, SensorTimeout):
            if self.reinitialised[index]:
                return False
            self.reinitialised[index] = True
            return self._restart(sensor, f"{error}; it answers, so it was reset in place: "
                                 "initialised it again")
        if sensor.address == DEFAULT_ADDRESS or not self._waiting(sensor.bus):
            return False
        try:
            VL53L0X(sensor.bus, DEFAULT_ADDRESS, sensor.name).set_address(sensor.address)
        except VL53L0XError as e:
            self.log.warning("%s: could not move the sensor waiting at 0x29 back: %s",
                             sensor, e)
            return False
        return self._restart(sensor, f"{sensor} stopped answering ({error}) and a sensor "
                             f"waited at 0x29, power-cycled: moved it back to "
                             f"0x{sensor.address:02X} and initialised it again")

    @staticmethod
    def _waiting(bus: SMBusLike) -> bool:
        """Whether a VL53L0X answers at 0x29 on `bus`."""
        try:
            return VL53L0X(bus, DEFAULT_ADDRESS).model_id() == MODEL_ID
        except VL53L0XError:
            return False

    def _restart(self, sensor: VL53L0X, what: str) -> bool:
        """Initialise `sensor` and start it ranging, logging `what` happened."""
        try:
            sensor.init(self.cfg.timing_budget_s)
            sensor.start_continuous()
        except VL53L0XError as e:
            self.log.warning("%s; that failed: %s", what, e)
            return False
        self.log.warning("%s; ranging again", what)
        return True


class ProximityDriver(Agent):
    """The three VL53L0X time-of-flight sensors over I2C: publishes sensor/proximity."""

    publishes = (keys.SENSOR_PROXIMITY,)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--bus-factory", default="smbus2:SMBus", metavar="MODULE:CALLABLE",
                            help="what opens the I2C bus, called with sensors.i2c_bus "
                            "(default: %(default)s; the tests pass an emulator, e.g. "
                            "tests.fixtures.benches:bench_three or sim.i2c_link:connect)")
        parser.add_argument("--readdress", action="store_true",
                            help="move the sensor waiting at 0x29 to the first configured "
                            "address that does not answer, say where each sensor is, and "
                            "exit (no router needed; run it after releasing each XSHUT)")

    def __init__(self, cfg: Config, args: argparse.Namespace) -> None:
        super().__init__(cfg, args)
        self.bus: SMBusLike | None = None
        self.sensors: list[VL53L0X] = []
        self.started: list[VL53L0X] = []
        """The sensors ranging, to stop on the way out."""
        self.ranging: Ranging | None = None

    def run(self) -> int:
        return self.readdress() if self.args.readdress else super().run()

    def readdress(self) -> int:
        """The --readdress step: 0 when every sensor answers or one was moved."""
        logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
        cfg = self.cfg.sensors
        try:
            self.bus = open_bus(load_factory(self.args.bus_factory), cfg.i2c_bus)
            buses = sensor_buses(self.bus, cfg)
            before = [answers(b, a) for b, a in zip(buses, cfg.i2c_addresses, strict=True)]
            present = place_all(buses, cfg.i2c_addresses, self.log)
        except ProximityError as e:
            self.log.error("%s", e)
            return 1
        finally:
            self._close_bus()
        for index, found in enumerate(present):
            self.log.info("sensor %d at %s: %s", index, where(index, cfg),
                          "answers" if found else "missing")
        if all(present) or sum(present) > sum(before):
            return 0
        self.log.error("%s", missing_sensor(present.index(False), cfg))
        return 1

    def setup(self) -> None:
        cfg = self.cfg.sensors
        try:
            self.bus = open_bus(load_factory(self.args.bus_factory), cfg.i2c_bus)
            buses = sensor_buses(self.bus, cfg)
            present = place_all(buses, cfg.i2c_addresses, self.log)
            for index, (address, found) in enumerate(zip(cfg.i2c_addresses, present,
                                                         strict=True)):
                if not found:
                    raise missing_sensor(index, cfg)
                self.sensors.append(VL53L0X(buses[index], address, f"sensor {index}"))
            for sensor in self.sensors:
                sensor.init(cfg.timing_budget_s)
            for sensor in self.sensors:
                sensor.start_continuous()
                self.started.append(sensor)
        except (ProximityError, VL53L0XError, ValueError) as e:
            self.fail(str(e))
            return
        self.ranging = Ranging(self.sensors, cfg, self.log)
        self.log.info("%d sensors ranging on /dev/i2c-%d at %s, every %.0f ms",
                      len(self.sensors), cfg.i2c_bus,
                      ", ".join(where(i, cfg) for i in range(len(self.sensors))),
                      cfg.timing_budget_s * 1e3)

    @every(lambda cfg: cfg.sensors.timing_budget_s)
    def measure(self) -> None:
        """Each sensor ranges back to back; every `sensors.timing_budget_s` each one's next
        measurement is taken and the three published through `tendril.ranging` (the
        simulator's mapping: 8190 no-target -> None), with tick -1 and `t` the wall time of
        the middle of the measurements: a measurement takes one timing budget (UM2039, the
        time one ranging takes) and, read as the driver's period comes round, it ended half
        a budget before on average, so `t` is one budget before the read."""
        try:
            range_mm, status = self.ranging.read()
        except ProximityError as e:
            self.fail(str(e))
            return
        measured_t = time.time() - self.cfg.sensors.timing_budget_s
        self.publish(keys.SENSOR_PROXIMITY, Proximity(t=measured_t, range_mm=range_mm,
                                                      status=status))

    def teardown(self) -> None:
        for sensor in self.started:
            try:
                sensor.stop_continuous()
            except VL53L0XError as e:
                self.log.warning("could not stop ranging: %s", e)
        self._close_bus()

    def _close_bus(self) -> None:
        close = getattr(self.bus, "close", None)
        if close is not None:
            close()
        self.bus = None


if __name__ == "__main__":
    ProximityDriver.main()
