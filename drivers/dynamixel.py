"""The servo driver: the nine Dynamixel XM430-W210-R behind motor/goal, motor/state, estop.

Through the ROBOTIS Dynamixel SDK, Protocol 2.0, on `motors.port` at `motors.baudrate`.

Start. Open the port; ping every id of `motors.ids` and check that each is an
XM430-W210 (model 1030) without a hardware error; then per servo: torque off,
Operating Mode 5, current-based position control (multi-turn like extended position
mode 4, and the only position mode that applies the current limit: e-Manual,
Current Limit(38)), a velocity-based profile (Drive Mode bit 2 cleared; the
direction bit is left as it is), Current Limit and Goal Current from `motors.current_limit_ma`,
Profile Velocity and Acceleration from the config (after the mode: a mode change
resets them), and indirect addresses that gather what a cycle reads into one block.
EEPROM registers are written only when they differ (they live in flash).

Zero. The present positions at start are the zero, the taut rest configuration, of
every tendon: the researcher tensions the tendons with the arm straight before
starting the driver (paper II: the motors are mounted "such that the tendons are
taut"). A zero kept in the config would not survive a power cycle: at power-on an
XM430 resets Present Position to within one turn (e-Manual, Present Position), so
the turn count, and with it any stored multi-turn zero, is lost. Goal Position is
set to the present position before torque comes on, so no servo moves at start.

Run. A motor/goal is clipped to [0, motors.max_pull_mm] and becomes the goal ticks
(spool radius, direction); every `1 / motors.state_rate_hz` s one bus cycle writes
the newest goal (one SYNC_WRITE, only when it changed) and reads every servo (one
SYNC_READ) into motor/state. One write per cycle bounds the bus load whatever the
goal rate: at 57600 baud the bus, not the controller, is the bottleneck. A malformed
goal is dropped and counted by the Agent base and never reaches the servos. A failed
cycle is counted and logged; `motors.max_comm_failures` in a row stop the driver
(exit 1) with a message saying what to check.

Estop: torque off on every servo at once, and goals are ignored until the driver
restarts. Without torque the spring backbone and rubber bands pull the tendons back
out and the arm straightens toward its rest shape; it does not hold its bend. While
stopped, any servo still reporting torque on is sent torque off again each cycle.

Exit: torque off (the arm straightens, as above) and the port closed, also when
the start fails halfway.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import serial
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler
from numpy.typing import NDArray

from drivers import xm430
from tendril import keys
from tendril.agent import Agent, every, on
from tendril.config import Motors
from tendril.messages import Estop, MotorGoal, MotorState
from tendril.servo import pull_mm_to_ticks, ticks_to_pull_mm

STATE_REGISTERS = (xm430.TORQUE_ENABLE, xm430.HARDWARE_ERROR_STATUS, xm430.PRESENT_CURRENT,
                   xm430.PRESENT_POSITION, xm430.PRESENT_TEMPERATURE)
"""What a cycle reads of each servo: mapped by indirect addressing, in this order, to
Indirect Data 1.. so that one SYNC_READ gets them all (e-Manual, Indirect Address)."""
STATE_BYTES = sum(r.size for r in STATE_REGISTERS)
STATE_ADDRESSES = tuple(xm430.INDIRECT_DATA_1.address + sum(r.size for r in STATE_REGISTERS[:i])
                        for i in range(len(STATE_REGISTERS)))
"""Where each of STATE_REGISTERS lands in the indirect data block."""
SETUP_ATTEMPTS = 5
"""Tries of each start-up exchange: a status lost on a noisy bus is not a missing servo."""
LOG_FIRST_FAILURES = 5
"""Failed cycles logged one by one; after these, one line every LOG_FAILURES_EVERY."""
LOG_FAILURES_EVERY = 100
HW_ERROR_BITS = {xm430.INPUT_VOLTAGE_ERROR: "input voltage", xm430.OVERHEATING_ERROR: "overheating",
                 xm430.MOTOR_ENCODER_ERROR: "motor encoder",
                 xm430.ELECTRICAL_SHOCK_ERROR: "electrical shock", xm430.OVERLOAD_ERROR: "overload"}
CHECK_PORT = ("check that the USB interface (U2D2) is plugged in and named so (ls /dev/ttyUSB*), "
              "that you may open it (the dialout group: sudo usermod -aG dialout $USER, then log "
              "in again), that no other program holds it; or name the port: motors.port in the "
              "config, or launch.py --set motors.port=...")
CHECK_CHAIN = ("check the servos' 12 V supply, the baud rate (motors.baudrate; the factory "
               "setting is 57600), the ids (motors.ids; Dynamixel Wizard scans for them) and the "
               "daisy-chain cables")


T = TypeVar("T")


class DriverError(RuntimeError):
    """The servos cannot be driven; the message says what to check."""


class CommError(RuntimeError):
    """One bus exchange failed: no, or a corrupt, status packet."""


def describe_hw_error(bits: int) -> str:
    """The Hardware Error Status(70) bits in words (e-Manual, Shutdown(63))."""
    return ", ".join(name for bit, name in HW_ERROR_BITS.items() if bits & bit) or f"{bits:#04x}"


@dataclass(frozen=True)
class Reading:
    """One SYNC_READ of every servo, in `motors.ids` order."""

    torque_on: NDArray[np.bool_]
    hw_error: NDArray[np.int64]
    current_ma: NDArray[np.float64]
    position_ticks: NDArray[np.int64]
    temperature_c: NDArray[np.float64]


class ServoChain:
    """The daisy chain of `motors.ids` on `motors.port`, through the Dynamixel SDK."""

    def __init__(self, motors: Motors) -> None:
        self.motors = motors
        self.ids = motors.ids
        self.port = PortHandler(motors.port)
        self.packets = PacketHandler(2.0)
        self._state = GroupSyncRead(self.port, self.packets, xm430.INDIRECT_DATA_1.address,
                                    STATE_BYTES)
        for dxl_id in self.ids:
            self._state.addParam(dxl_id)

    def open(self) -> str | None:
        """Open the port at `motors.baudrate` (the SDK opens it when it sets the rate) and
        ask for low latency, which on Linux sets an FTDI interface's (the U2D2's) latency
        timer to 1 ms instead of 16 (ROBOTIS, USB Latency Setting); why it could not, if not
        (a pseudo-terminal, another chip, another system), else None."""
        try:
            opened = self.port.setBaudRate(self.motors.baudrate)
        except serial.SerialException as e:
            raise DriverError(f"cannot open the servo port {self.motors.port}: {e}; "
                              f"{CHECK_PORT}") from None
        if not opened:
            raise DriverError(f"motors.baudrate = {self.motors.baudrate} is not a rate the "
                              "Dynamixel SDK can set; the servos' factory rate is 57600")
        try:
            self.port.ser.set_low_latency_mode(True)
        except (ValueError, AttributeError) as e:
            return str(e)
        return None

    @property
    def is_open(self) -> bool:
        return self.port.is_open

    def start(self) -> NDArray[np.int64]:
        """Check and configure every servo, hold it where it is, torque on; the zero ticks."""
        self._check_models()
        motors = self.motors
        limit = xm430.units(motors.current_limit_ma, xm430.CURRENT_UNIT_MA,
                            xm430.CURRENT_LIMIT_MAX)
        velocity = xm430.units(motors.profile_velocity_rpm, xm430.PROFILE_VELOCITY_UNIT_RPM,
                               xm430.PROFILE_MAX)
        acceleration = xm430.units(motors.profile_acceleration_rpm2,
                                   xm430.PROFILE_ACCELERATION_UNIT_RPM2, xm430.PROFILE_MAX)
        sources = [r.address + i for r in STATE_REGISTERS for i in range(r.size)]
        indirect = [b for a in sources for b in xm430.to_bytes(xm430.indirect_address(1), a)]
        faults = {}
        for dxl_id in self.ids:
            self._write(dxl_id, xm430.TORQUE_ENABLE, 0)
            if bits := self._read(dxl_id, xm430.HARDWARE_ERROR_STATUS):
                faults[dxl_id] = describe_hw_error(bits)
                continue
            self._write_eeprom(dxl_id, xm430.OPERATING_MODE, xm430.CURRENT_BASED_POSITION_MODE)
            drive_mode = self._read(dxl_id, xm430.DRIVE_MODE)  # the profile in rpm, not ms
            self._write_eeprom(dxl_id, xm430.DRIVE_MODE, drive_mode & ~xm430.TIME_BASED_PROFILE)
            self._write_eeprom(dxl_id, xm430.CURRENT_LIMIT, limit)
            self._write_bytes(dxl_id, xm430.INDIRECT_ADDRESS_1.address, indirect,
                              "Indirect Address 1..")
            self._write(dxl_id, xm430.GOAL_CURRENT, limit)
            self._write(dxl_id, xm430.PROFILE_ACCELERATION, acceleration)
            self._write(dxl_id, xm430.PROFILE_VELOCITY, velocity)
        if faults:
            raise DriverError(f"servos report a hardware error, which keeps their torque off: "
                              f"{faults}; remove the cause, then power-cycle them")
        zero = self._retried(self.read).position_ticks
        for dxl_id, ticks in zip(self.ids, zero, strict=True):
            self._write(dxl_id, xm430.GOAL_POSITION, int(ticks))
        for dxl_id in self.ids:
            self._write(dxl_id, xm430.TORQUE_ENABLE, 1)
        return zero

    def read(self) -> Reading:
        """Every servo's torque, hardware error, current, position and temperature."""
        result = self._state.txRxPacket()
        if result != COMM_SUCCESS:
            raise CommError(f"SYNC_READ: {self.packets.getTxRxResult(result)}")
        values = np.array([[xm430.from_unsigned(r, self._state.getData(dxl_id, a, r.size))
                            for r, a in zip(STATE_REGISTERS, STATE_ADDRESSES, strict=True)]
                           for dxl_id in self.ids], np.int64).T
        torque, hw_error, current, position, temperature = values
        return Reading(torque_on=torque == 1, hw_error=hw_error,
                       current_ma=current * xm430.CURRENT_UNIT_MA, position_ticks=position,
                       temperature_c=temperature.astype(float))

    def write_goal(self, ticks: NDArray[np.int64]) -> None:
        """Goal Position of every servo in one SYNC_WRITE (no status comes back)."""
        self._sync_write(xm430.GOAL_POSITION, ticks)

    def torque_off(self) -> None:
        """Torque Enable 0 on every servo at once, in one SYNC_WRITE."""
        self._sync_write(xm430.TORQUE_ENABLE, np.zeros(len(self.ids), np.int64))

    def close(self) -> None:
        self.port.closePort()

    def _sync_write(self, register: xm430.Register, values: NDArray[np.int64]) -> None:
        group = GroupSyncWrite(self.port, self.packets, register.address, register.size)
        for dxl_id, value in zip(self.ids, values, strict=True):
            group.addParam(dxl_id, xm430.to_bytes(register, int(value)))
        result = group.txPacket()
        if result != COMM_SUCCESS:
            raise CommError(f"SYNC_WRITE of {register.name}: "
                            f"{self.packets.getTxRxResult(result)}")

    def _check_models(self) -> None:
        models = {dxl_id: self._ping(dxl_id) for dxl_id in self.ids}
        missing = [i for i, model in models.items() if model is None]
        if missing:
            answering = [i for i, model in models.items() if model is not None]
            raise DriverError(
                f"servos {missing} of motors.ids do not answer on {self.motors.port} at "
                f"{self.motors.baudrate} baud (answering: {answering or 'none'}); {CHECK_CHAIN}")
        wrong = {i: m for i, m in models.items() if m != xm430.MODEL_XM430_W210}
        if wrong:
            raise DriverError(f"servos of another model {wrong} (id: model number): the driver "
                              f"drives XM430-W210 ({xm430.MODEL_XM430_W210}) only")

    def _ping(self, dxl_id: int) -> int | None:
        for _ in range(SETUP_ATTEMPTS):
            model, result, _ = self.packets.ping(self.port, dxl_id)
            if result == COMM_SUCCESS:
                return model
        return None

    def _read(self, dxl_id: int, register: xm430.Register) -> int:
        def read() -> int:
            data, result, error = self.packets.readTxRx(self.port, dxl_id, register.address,
                                                       register.size)
            self._check(dxl_id, result, error, f"reading {register.name}")
            return xm430.from_bytes(register, data)

        return self._retried(read)

    def _write(self, dxl_id: int, register: xm430.Register, value: int) -> None:
        self._write_bytes(dxl_id, register.address, xm430.to_bytes(register, value),
                          register.name)

    def _write_eeprom(self, dxl_id: int, register: xm430.Register, value: int) -> None:
        if self._read(dxl_id, register) != value:
            self._write(dxl_id, register, value)

    def _write_bytes(self, dxl_id: int, address: int, data: list[int], what: str) -> None:
        def write() -> None:
            result, error = self.packets.writeTxRx(self.port, dxl_id, address, len(data), data)
            self._check(dxl_id, result, error, f"writing {what}")

        self._retried(write)

    def _check(self, dxl_id: int, result: int, error: int, doing: str) -> None:
        if result != COMM_SUCCESS:
            raise CommError(f"servo {dxl_id}, {doing}: {self.packets.getTxRxResult(result)}")
        if error & ~xm430.ALERT:
            raise DriverError(f"servo {dxl_id} refused {doing}: "
                              f"{self.packets.getRxPacketError(error & ~xm430.ALERT)}")

    def _retried(self, exchange: Callable[[], T]) -> T:
        """`exchange()`, tried again on a communication error; a DriverError on the last."""
        for _ in range(SETUP_ATTEMPTS - 1):
            try:
                return exchange()
            except CommError:
                pass
        try:
            return exchange()
        except CommError as e:
            raise DriverError(f"{e}, {SETUP_ATTEMPTS} times; {CHECK_CHAIN}") from None


class Dynamixel(Agent):
    """The Dynamixel XM430-W210-R servos: motor/goal in, motor/state out; estop turns
    their torque off. Set motors.port, motors.baudrate and motors.ids in the config."""

    publishes = (keys.MOTOR_STATE,)
    chain: ServoChain | None = None
    estop_reason: str | None = None
    failures_in_a_row = 0
    failures = 0
    ignored_goals = 0

    def setup(self) -> None:
        motors = self.cfg.motors
        self.chain = ServoChain(motors)
        try:
            if refused := self.chain.open():
                self.log.info("no low-latency mode on %s (%s); on a USB interface, 1 in "
                              "/sys/bus/usb-serial/devices/<tty>/latency_timer shortens each "
                              "bus cycle by up to 15 ms", motors.port, refused)
            self.zero_ticks = self.chain.start()
        except DriverError as e:
            self.fail(str(e))
            return
        self.goal_ticks = self.written_ticks = self.zero_ticks
        self.hw_error = np.zeros(len(motors.ids), np.int64)
        self.log.info("servos %s on %s at %d baud, torque on; zero (taut rest) at ticks %s",
                      list(motors.ids), motors.port, motors.baudrate, self.zero_ticks.tolist())

    @on(keys.MOTOR_GOAL)
    def goal(self, goal: MotorGoal) -> None:
        if self.estop_reason is not None:
            self.ignored_goals += 1
            if self.ignored_goals == 1:
                self.log.warning("ignoring motor/goal after the estop until the driver restarts")
            return
        pull_mm = np.clip(goal.pull_mm, 0.0, self.cfg.motors.max_pull_mm)
        self.goal_ticks = pull_mm_to_ticks(pull_mm, self.cfg.motors, self.zero_ticks)

    @on(keys.ESTOP, immediate=True)
    def estop(self, msg: Estop) -> None:
        self.estop_reason = msg.reason
        self.log.warning("estop (%s): torque off on every servo, the springs straighten the arm;"
                         " goals are ignored until the driver restarts", msg.reason)
        try:
            self.chain.torque_off()
        except CommError as e:
            self.comm_failed(e)

    @every(lambda cfg: 1.0 / cfg.motors.state_rate_hz)
    def cycle(self) -> None:
        """One bus cycle: the newest goal out if it changed, every servo read, motor/state."""
        try:
            if self.estop_reason is None and not np.array_equal(self.goal_ticks,
                                                                 self.written_ticks):
                self.chain.write_goal(self.goal_ticks)
                self.written_ticks = self.goal_ticks
            reading = self.chain.read()
            if self.estop_reason is not None and reading.torque_on.any():
                self.chain.torque_off()
        except CommError as e:
            self.comm_failed(e)
            return
        self.failures_in_a_row = 0
        self.report_hw_errors(reading.hw_error)
        motors = self.cfg.motors
        self.publish(keys.MOTOR_STATE, MotorState(
            pull_mm=ticks_to_pull_mm(reading.position_ticks, motors, self.zero_ticks),
            current_ma=reading.current_ma, temperature_c=reading.temperature_c,
            hw_error=reading.hw_error, torque_on=bool(reading.torque_on.all())))

    def comm_failed(self, error: CommError) -> None:
        self.failures += 1
        self.failures_in_a_row += 1
        if self.failures <= LOG_FIRST_FAILURES or self.failures % LOG_FAILURES_EVERY == 0:
            self.log.warning("bus cycle failed (#%d, %d in a row): %s", self.failures,
                             self.failures_in_a_row, error)
        limit = self.cfg.motors.max_comm_failures
        if self.failures_in_a_row >= limit:
            self.fail(f"the servos stopped answering on {self.cfg.motors.port}: {limit} bus "
                      f"cycles in a row failed (last: {error}); {CHECK_CHAIN}")

    def report_hw_errors(self, hw_error: NDArray[np.int64]) -> None:
        """Log each servo's hardware error once, when it appears."""
        for dxl_id, bits, before in zip(self.cfg.motors.ids, hw_error, self.hw_error,
                                        strict=True):
            if bits and bits != before:
                self.log.error("servo %d: hardware error (%s); its torque is off until it is "
                               "power-cycled", dxl_id, describe_hw_error(int(bits)))
        self.hw_error = hw_error

    def teardown(self) -> None:
        """Torque off, so that no servo holds a pull unwatched (the arm straightens), and the
        port closed; also after a start that failed halfway."""
        if self.chain is None or not self.chain.is_open:
            return
        try:
            self.chain.torque_off()
            self.log.info("torque off on every servo: the springs straighten the arm")
        except CommError as e:
            self.log.error("could not switch the torque off (%s): switch the servo power off",
                           e)
        self.chain.close()


if __name__ == "__main__":
    Dynamixel.main()
