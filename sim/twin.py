"""The digital twin: the real arm's devices, emulated, for a dry run of the real drivers
(`python launch.py --hardware --emulate`, docs/hardware.md), moved by the simulator's arm
and seeing its targets."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sim.dynamixel_emulator import DynamixelBus, Servo
from sim.i2c_link import I2CServer
from sim.servo_model import TORQUE_CONSTANT_NM_PER_A
from sim.vl53l0x_emulator import (
    VALID,
    Device,
    EmulatedBus,
    EmulatedTCA9548A,
    EmulatedVL53L0X,
)
from sim.world import Scene, placed_targets, placement_of
from tendril import keys
from tendril.agent import Agent, every
from tendril.config import Sensors
from tendril.servo import ticks_to_pull_mm

TTY = "dynamixel.tty"
"""The serial port of the emulated servos, a symlink in the run folder."""
SOCKET = "i2c.sock"
"""The Unix socket of the emulated I2C bus, in the run folder."""
REST_TURNS = 20
"""The servos' rest (taut, straight) horn positions are drawn within this many turns of
0: multi-turn positions a real arm's servos could stand at."""
MAX_SOCKET_PATH = 107
"""The longest Unix socket path Linux takes (sun_path holds 108 bytes, NUL included)."""


def i2c_devices(sensors: list[EmulatedVL53L0X], cfg: Sensors) -> list[Device]:
    """What is on the I2C bus: the sensors at their addresses, or a multiplexer with each
    sensor on its channel."""
    if not cfg.mux_address:
        return list(sensors)
    channels: dict[int, list[Device]] = {}
    for channel, sensor in zip(cfg.mux_channels, sensors, strict=True):
        channels.setdefault(channel, []).append(sensor)
    return [EmulatedTCA9548A(cfg.mux_address, channels)]


class Twin(Agent):
    """Digital twin: emulated servos and sensors for the real drivers, moved by the
    simulator's arm and seeing its targets; publishes sim/truth."""

    publishes = (keys.SIM_TRUTH,)
    bus: DynamixelBus | None = None
    i2c: I2CServer | None = None

    def setup(self) -> None:
        """The bench of docs/hardware.md, twinned: nine Dynamixel XM430-W210-R on one serial
        bus (sim/dynamixel_emulator.py, on a pseudo-terminal at `<run-dir>/dynamixel.tty`,
        at `motors.baudrate`, ids `motors.ids`) and three VL53L0X on one I2C bus
        (sim/vl53l0x_emulator.py, served on the Unix socket `<run-dir>/i2c.sock` by
        sim/i2c_link.py), at `sensors.i2c_addresses` as the XSHUT power-up sequence leaves
        them, or behind a TCA9548A at `sensors.mux_address` on `sensors.mux_channels`. The
        real drivers open them as they would /dev/ttyUSB0 and /dev/i2c-1. Between the two
        sits the simulator's arm (sim.world.Scene: the arm model, the targets of the
        config's scenario and placement, the sensor noise of its seed)."""
        cfg, motors = self.cfg, self.cfg.motors
        run_dir = Path(self.args.run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        socket_path = run_dir / SOCKET
        if len(os.fsencode(socket_path)) > MAX_SOCKET_PATH:
            self.fail(f"the I2C socket path {socket_path} is longer than a Unix socket "
                      f"path can be ({MAX_SOCKET_PATH} bytes): pick a shorter --out")
            return
        self.scene = Scene(cfg, placed_targets(cfg, placement_of(cfg)))
        rng = np.random.default_rng(cfg.sim.seed)
        turn = motors.ticks_per_rev
        self.rest_ticks = rng.integers(-REST_TURNS * turn, REST_TURNS * turn, len(motors.ids))
        self.bus = DynamixelBus([Servo(i, position_ticks=int(t), baudrate=motors.baudrate)
                                 for i, t in zip(motors.ids, self.rest_ticks, strict=True)])
        self.tty = run_dir / TTY
        self.tty.unlink(missing_ok=True)
        self.tty.symlink_to(self.bus.port)
        self.sensors = [EmulatedVL53L0X(address=a) for a in cfg.sensors.i2c_addresses]
        self.i2c = I2CServer(EmulatedBus(i2c_devices(self.sensors, cfg.sensors)),
                             socket_path)
        where = ", ".join(f"0x{a:02X}" for a in cfg.sensors.i2c_addresses)
        if cfg.sensors.mux_address:
            where += (f" behind a TCA9548A at 0x{cfg.sensors.mux_address:02X} on channels "
                      f"{', '.join(map(str, cfg.sensors.mux_channels))}")
        self.log.info("servos %s at %d baud on %s (-> %s); sensors at %s on %s; scenario %s, "
                      "placement %s", list(motors.ids), motors.baudrate, self.tty,
                      self.bus.port, where, socket_path, cfg.sim.scenario, cfg.sim.placement)

    @every(lambda cfg: cfg.sim.tick_s)
    def follow(self) -> None:
        """The servos' horns -> the arm -> the sensors' ranges, the servos' currents and
        the truth, every `sim.tick_s` of wall time.

        Each servo's horn the emulator turns toward the Goal Position the driver wrote: its
        turn from its rest (the arm straight and taut, wherever the servos happened to stand
        at power-on), with `motors.direction` and `motors.spool_radius_mm`, is the tendon's
        pull. From the pulls, the arm's shape; from the shape, each sensor's range (8190 for
        nothing, with a valid status, as the device reports it) and each servo's load
        current (the tendon's tension on the spool). `sim/truth` goes with tick -1 and wall
        time, so that `reach` reports the true final distance. Nothing the drivers publish
        is published here: `motor/state` and `sensor/proximity` come from them, through the
        emulated wires."""
        motors = self.cfg.motors
        servos = [self.bus.servos[i] for i in motors.ids]
        with self.bus.lock:
            for servo in servos:
                servo.advance()
            horns = np.rint([servo.horn_ticks for servo in servos])
        arm = self.scene.arm(ticks_to_pull_mm(horns, motors, self.rest_ticks))
        torque_nm = np.asarray(arm.shape.tension_n) * motors.spool_radius_mm / 1000.0
        current_ma = np.clip(np.asarray(motors.direction) * torque_nm
                             / TORQUE_CONSTANT_NM_PER_A * 1000.0,
                             -motors.current_limit_ma, motors.current_limit_ma)
        with self.bus.lock:
            for servo, current in zip(servos, current_ma, strict=True):
                servo.current_ma = float(current)
        ranges = self.scene.measure(arm)
        with self.i2c.lock:
            for sensor, raw_mm in zip(self.sensors, ranges, strict=True):
                sensor.range_mm = round(min(raw_mm, self.cfg.sensors.no_target_mm))
                sensor.device_status = VALID
        self.publish(keys.SIM_TRUTH, self.scene.truth(arm, self.now(), -1))

    def teardown(self) -> None:
        if self.i2c is not None:
            self.i2c.close()
        if self.bus is not None:
            self.tty.unlink(missing_ok=True)
            self.bus.close()


if __name__ == "__main__":
    Twin.main()
