"""The servo driver: the nine Dynamixel XM430-W210-R behind motor/goal, motor/state, estop
(docs/hardware.md, Servos). The bus exchanges are drivers/servo_chain.py's, the zero
drivers/calibration.py's; this file is the driver's rule."""

from __future__ import annotations

import argparse
import logging
import shlex
import time

import numpy as np
from numpy.typing import NDArray

from drivers import calibration, xm430
from drivers.calibration import CalibrationError, ServoZero
from drivers.servo_chain import (
    CHECK_CHAIN,
    CommError,
    DriverError,
    Reading,
    ServoChain,
    describe_hw_error,
)
from tendril import config, keys
from tendril.agent import Agent, every, on
from tendril.config import Config
from tendril.files import DiskError
from tendril.latch import EstopLatch
from tendril.messages import MOTORS, Estop, MotorGoal, MotorState
from tendril.servo import limited, pull_mm_to_ticks, pull_window_mm, ticks_to_pull_mm, zero_near
from tendril.throttle import worth_a_line

TENSION_SETTLE_S = 0.2
"""From holding a tendon to reading its servo's load: the current settles within cycles of
the servo's position loop (milliseconds); 0.2 s leaves the bus's latency too."""
LOG_FIRST_FAILURES = 5
"""Failed cycles logged one by one; after these, one line every LOG_FAILURES_EVERY."""
LOG_FAILURES_EVERY = 100


class Dynamixel(Agent):
    """The Dynamixel XM430-W210-R servos: motor/goal in, motor/state out; estop turns
    their torque off until `tendril estop --clear`. Set motors.port, motors.baudrate and
    motors.ids in the config, and calibrate once (--calibrate) with the arm straight and
    the tendons taut."""

    publishes = (keys.MOTOR_STATE,)
    chain: ServoChain | None = None
    latch: EstopLatch
    failures_in_a_row = 0
    failures = 0
    ignored_goals = 0
    unpublished = 0
    unpublished_in_a_row = 0

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--calibrate", action="store_true",
                            help="with the arm straight and the tendons taut: store where each "
                            "tendon's zero is (Homing Offset, and motors.calibration_file), "
                            "then exit (no router needed)")

    def __init__(self, cfg: Config, args: argparse.Namespace) -> None:
        super().__init__(cfg, args)
        self.in_turn = np.zeros(MOTORS, np.int64)
        self.zero_ticks = np.zeros(MOTORS, np.int64)
        self.goal_pull_mm: np.ndarray | None = None
        """The newest goal heard; None until the first."""
        self.written_mm = np.zeros(MOTORS)
        """The goal the servos were last sent, taken through `limited`..."""
        self.written_at = time.monotonic()
        """...at this time."""
        self.hw_error = np.zeros(MOTORS, np.int64)
        self.switched_off: set[int] = set()
        self.unsure: dict[int, float] = {}
        """Servo id -> pull (mm) of the tendons that read pulled after a power cycle, which
        may be slack (`refuse_slack`)."""

    def run(self) -> int:
        return self.calibrate() if self.args.calibrate else super().run()

    def own_command(self, command: str) -> str:
        """`command` with this driver's --config and --set, so that it works as printed on
        the servos this driver drives (under the launcher, its run's config.toml)."""
        return config.command_with(command, self.args.config, self.args.set)

    def calibrate_command(self) -> str:
        return self.own_command("python -m drivers.dynamixel --calibrate")

    def doctor_hint(self) -> str:
        return (f"`{self.own_command('python -m drivers.doctor')}` lists the serial ports and "
                "the servos that answer at every baud rate")

    def clear_command(self) -> str:
        """`tendril estop --clear` for this driver's arm, on its router."""
        return " ".join(["tendril estop --clear",
                         *([f"--arm {shlex.quote(self.args.arm)}"] if self.args.arm else []),
                         *([f"--connect {shlex.quote(self.args.connect)}"]
                           if self.args.connect else [])])

    def calibrate(self) -> int:
        """The --calibrate step: per servo, torque off, a Homing Offset that puts the
        present position at a whole turn, and that position stored as the zero."""
        logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
        motors = self.cfg.motors
        self.chain = ServoChain(motors)
        zeros = {}
        try:
            self.chain.open()
            self.chain.check_models()
            for dxl_id in motors.ids:
                self.chain.write_register(dxl_id, xm430.TORQUE_ENABLE, 0)
                offset = self.chain.read_register(dxl_id, xm430.HOMING_OFFSET)
                actual = self.chain.read_register(dxl_id, xm430.PRESENT_POSITION) - offset
                homing = -(actual % xm430.TICKS_PER_TURN)
                self.chain.write_eeprom(dxl_id, xm430.HOMING_OFFSET, homing)
                zeros[dxl_id] = ServoZero(homing, self.chain.read_register(
                    dxl_id, xm430.PRESENT_POSITION))
        except DriverError as e:
            self.log.error("%s; %s", e, self.doctor_hint())
            return 1
        finally:
            if self.chain.is_open:
                self.chain.close()
        try:
            path = calibration.save(motors, zeros)
        except DiskError as e:
            self.log.error("%s", e)
            return 1
        self.log.info("calibrated servos %s: the zero of every tendon is where it is now "
                      "(torque is off); written to %s", list(motors.ids), path)
        return 0

    def setup(self) -> None:
        """The start: every servo set up (servo_chain), then each tendon's zero found from
        the calibration (`find_zeros`): the one turn of the calibrated zero that puts the
        pull in [0, motors.max_pull_mm] give or take `motors.zero_tolerance_mm`. A restart
        after a crash finds the tendons pulled and holds them there (motor/state says how
        far); a tendon farther out than that is no straight arm, and the driver refuses to
        start, naming it. A servo powered up since it was last set up knows its angle within
        one turn only, so a tendon of it that reads pulled may be slack by the rest of the
        turn (`refuse_slack`)."""
        self.latch = EstopLatch()
        motors = self.cfg.motors
        self.chain = ServoChain(motors)
        try:
            if refused := self.chain.open():
                self.log.info("no low-latency mode on %s (%s); on a USB interface, 1 in "
                              "/sys/bus/usb-serial/devices/<tty>/latency_timer shortens each "
                              "bus cycle by up to 15 ms", motors.port, refused)
            self.chain.check_models()
            zeros = calibration.load(motors, self.calibrate_command())
            powered_up = {i for i in motors.ids if self.chain.indirect_lost(i)}
            faults = {i: fault for i in motors.ids if (fault := self.chain.configure(i))}
            if faults:
                raise DriverError(f"servos report a hardware error, which keeps their torque "
                                  f"off: {faults}; remove the cause, then power-cycle them")
            if failed := self.chain.choose_read():
                self.log.warning("the servos do not answer FAST SYNC READ (%s) although their "
                                 "firmware should: reading them with SYNC READ, 55 bytes more "
                                 "a cycle", failed)
            self.find_zeros(zeros, powered_up)
        except DriverError as e:
            self.fail(f"{e}; {self.doctor_hint()}")
        except CalibrationError as e:
            self.fail(str(e))

    def ready(self) -> None:
        """Set up, and the journal replayed: every servo held where it is now, torque on;
        unless the journal left an estop latched, which keeps their torque off (configure
        turned it off) until it is cleared: a restart (--resume) first replays its journal,
        touching no servo, and writes no Torque Enable = 1 before it knows (docs/protocol.md,
        Recovery, 6). Goal Position is set to the present position before torque comes on,
        so no servo moves at start."""
        motors = self.cfg.motors
        if self.latch.engaged:
            self.log.warning("estop (%s) still latched, from before the restart: torque stays "
                             "off on every servo until it is cleared (`%s`)",
                             self.latch.reason, self.clear_command())
            return
        try:
            present = np.array([self.chain.read_register(i, xm430.PRESENT_POSITION)
                                for i in motors.ids])
            for dxl_id, ticks in zip(motors.ids, present, strict=True):
                self.chain.hold(dxl_id, int(ticks))
            self.refuse_slack()
        except (DriverError, CalibrationError) as e:
            self.fail(str(e))
            return
        self.written_mm = ticks_to_pull_mm(present, motors, self.zero_ticks)
        self.written_at = time.monotonic()
        self.log.info("servos %s on %s at %d baud (%s), torque on, pulls %s mm",
                      list(motors.ids), motors.port, motors.baudrate,
                      "FAST SYNC READ" if self.chain.fast else "SYNC READ",
                      np.round(self.written_mm, 1).tolist())

    def find_zeros(self, zeros: dict[int, ServoZero], powered_up: set[int]) -> None:
        """Each tendon's zero from the calibration (sets `zero_ticks`); of the servos
        `powered_up` since they were last set up (their angle known within one turn), those
        that read pulled, which may be slack (`unsure`)."""
        motors, chain = self.cfg.motors, self.chain
        changed = {i: (found, z.homing_offset) for i, z in zeros.items()
                   if (found := chain.read_register(i, xm430.HOMING_OFFSET)) != z.homing_offset}
        if changed:
            raise CalibrationError(
                f"servos {list(changed)} have another Homing Offset than calibrated (found, "
                f"calibrated: {changed}): reset to factory settings, replaced, or set up by "
                f"another program; {calibration.how(self.calibrate_command())}")
        self.in_turn = np.array([zeros[i].zero_ticks % motors.ticks_per_rev for i in motors.ids])
        present = np.array([chain.read_register(i, xm430.PRESENT_POSITION) for i in motors.ids])
        self.zero_ticks = zero_near(present, self.in_turn, motors)
        pull_mm = ticks_to_pull_mm(present, motors, self.zero_ticks)
        tolerance = motors.zero_tolerance_mm
        far = {i: round(float(p), 1) for i, p in zip(motors.ids, pull_mm, strict=True)
               if not -tolerance <= p <= motors.max_pull_mm + tolerance}
        if far:
            raise CalibrationError(
                f"servos {list(far)} are not where a tendon of this arm can be (pull in mm from "
                f"the calibrated zero: {far}; [0, {motors.max_pull_mm}] expected): a tendon "
                f"re-tensioned, slipped on its spool or a servo moved by hand? If the arm is "
                f"straight and taut now, run `{self.calibrate_command()}`")
        pulled = {i: round(float(p), 1) for i, p in zip(motors.ids, pull_mm, strict=True)
                  if p > tolerance}
        if pulled:
            self.log.warning("tendons pulled at start (mm, a restart after a crash?): %s; the "
                             "driver holds them there and motor/state says so", pulled)
        self.unsure = {i: p for i, p in pulled.items() if i in powered_up}

    def refuse_slack(self) -> None:
        """Of the `unsure` tendons, now held: CalibrationError, with every torque off, for
        those whose servo carries no load (|Present Current| under
        motors.tension_current_ma), which are slack, not pulled: held, a pulled tendon loads
        its servo."""
        if not self.unsure:
            return
        motors = self.cfg.motors
        time.sleep(TENSION_SETTLE_S)
        current_ma = {i: self.chain.read_register(i, xm430.PRESENT_CURRENT)
                      * xm430.CURRENT_UNIT_MA for i in self.unsure}
        slack = {i: round(pull, 1) for i, pull in self.unsure.items()
                 if abs(current_ma[i]) < motors.tension_current_ma}
        if not slack:
            return
        self.chain.torque_off()
        raise CalibrationError(
            f"servos {list(slack)} read pulled (mm: {slack}) after a power cycle, but carry no "
            f"load (Present Current {[round(current_ma[i]) for i in slack]} mA, under "
            f"motors.tension_current_ma {motors.tension_current_ma:g}): their tendons are "
            f"slack, by up to one spool turn ({2 * np.pi * motors.spool_radius_mm:.1f} mm). "
            f"With the servo power off, wind each spool until its tendon is taut with the arm "
            f"straight, then start again")

    @on(keys.MOTOR_GOAL)
    def goal(self, goal: MotorGoal) -> None:
        if self.latch.engaged:
            self.ignored_goals += 1
            if self.ignored_goals == 1:
                self.log.warning("ignoring motor/goal after the estop until it is cleared "
                                 "(`%s`)", self.clear_command())
            return
        self.goal_pull_mm = np.asarray(goal.pull_mm)

    @on(keys.ESTOP, immediate=True)
    def estop(self, msg: Estop) -> None:
        """Torque off on every servo at once, and goals ignored, latched until an operator
        clears it (`tendril estop --clear`, `clear`). Without torque the spring backbone and
        rubber bands pull the tendons back out and the arm straightens toward its rest
        shape; it does not hold its bend. While stopped, any servo still reporting torque on
        is sent torque off again each cycle."""
        if msg.clear:
            self.clear(msg.reason)
            return
        self.latch.engage(msg.reason)
        if self.replaying:  # its torque is off until `ready`, which knows of the latch
            return
        self.log.warning("estop (%s): torque off on every servo, the springs straighten the arm;"
                         " goals are ignored until it is cleared (`%s`)", msg.reason,
                         self.clear_command())
        try:
            self.chain.torque_off()
        except CommError as e:
            self.comm_failed(e)

    def clear(self, reason: str) -> None:
        """The operator's clear of the latched estop, which starts again as the start does:
        every servo without a hardware error held where it is now (Goal Position = present
        position, then torque on), the servos holding until the first goal after it, which
        moves them from there through `limited`. A clear that fails on the bus leaves the
        estop latched (the next cycle turns off any torque it turned on); one while not
        stopped is ignored; both are logged."""
        if not self.latch.engaged:
            self.log.warning("estop clear (%s) ignored: there is no estop to clear", reason)
            return
        if self.replaying:  # `ready` holds every servo as the start does
            self.latch.release()
            self.ignored_goals, self.goal_pull_mm = 0, None
            return
        motors = self.cfg.motors
        try:
            reading = self.chain.read()
            if (wrong := self.implausible(reading)).any():
                raise DriverError(f"servos {np.asarray(motors.ids)[wrong].tolist()} read "
                                  "values out of their range")
            faulted = [i for i, bits in zip(motors.ids, reading.hw_error, strict=True) if bits]
            for dxl_id, ticks in zip(motors.ids, reading.position_ticks, strict=True):
                if dxl_id not in faulted:
                    self.chain.hold(dxl_id, int(ticks))
            self.refuse_slack()
        except (CommError, DriverError, CalibrationError) as e:
            self.log.error("estop clear (%s) failed: %s; still stopped, torque off: clear "
                           "again", reason, e)
            return
        self.latch.release()
        self.ignored_goals = 0
        self.goal_pull_mm = None
        self.written_mm = ticks_to_pull_mm(reading.position_ticks, motors, self.zero_ticks)
        self.written_at = time.monotonic()
        self.log.warning("estop cleared (%s): torque on, every servo held where it is, pulls %s "
                         "mm; goals are taken again from there%s", reason,
                         np.round(self.written_mm, 1).tolist(),
                         f" (servos {faulted} keep their torque off: hardware error)"
                         * bool(faulted))

    @every(lambda cfg: 1.0 / cfg.motors.state_rate_hz)
    def cycle(self) -> None:
        """One bus cycle: every goal out, every servo read and checked, motor/state.

        Only the newest motor/goal counts (the Agent base hands every queued message over
        before a cycle); until the first, the servos hold where they were. Every Goal
        Position is written each cycle, so a SYNC WRITE lost on the wire is made good by the
        next. The state's `t` is when the read went out (each servo samples its registers as
        the instruction comes, e-Manual 2.0 Sync Read), not when the reply was in: at 57600
        baud the reply of nine servos takes some 25 ms. A servo that rebooted is set up
        again (`recover`); a reading wrong for another reason is not published. A failed
        cycle is counted and logged; `motors.max_comm_failures` in a row stop the driver
        (exit 1)."""
        motors = self.cfg.motors
        rebooted = np.zeros(MOTORS, bool)
        try:
            if not self.latch.engaged:
                self.chain.write_goal(pull_mm_to_ticks(self.next_goal(), motors,
                                                       self.zero_ticks))
            read_t = time.time()
            reading = self.chain.read()
            suspects = self.suspects(reading)
            if suspects.any():
                rebooted = self.recover(suspects)
                read_t = time.time()
                reading = self.chain.read()
            if self.latch.engaged and reading.torque_on.any():
                self.chain.torque_off()
        except CommError as e:
            self.comm_failed(e)
            return
        except DriverError as e:
            self.fail(f"a servo could not be set up again: {e}")
            return
        self.failures_in_a_row = 0
        if (wrong := self.implausible(reading)).any():
            self.unpublished += 1
            self.unpublished_in_a_row += 1
            self.log.warning("servos %s read values out of their range (torque %s, hardware "
                             "error %s, %s mA, %s ticks, %s C): not published (#%d)",
                             *([v[wrong].tolist() for v in (np.asarray(motors.ids),
                                reading.torque_byte, reading.hw_error, reading.current_ma,
                                reading.position_ticks, reading.temperature_c)]),
                             self.unpublished)
            if self.unpublished_in_a_row >= motors.max_comm_failures:
                self.fail(f"the servos read values out of range {self.unpublished_in_a_row} "
                          f"cycles in a row; {CHECK_CHAIN}; {self.doctor_hint()}")
            return
        self.unpublished_in_a_row = 0
        self.report_hw_errors(reading.hw_error)
        self.publish(keys.MOTOR_STATE, MotorState(
            t=read_t, pull_mm=ticks_to_pull_mm(reading.position_ticks, motors, self.zero_ticks),
            current_ma=reading.current_ma, temperature_c=reading.temperature_c,
            hw_error=reading.hw_error, torque_on=bool(reading.torque_on.all()),
            rebooted=tuple(bool(r) for r in rebooted)))

    def next_goal(self) -> np.ndarray:
        """The goal to write this cycle: the newest heard, through `limited` from the one
        written before, by the rate times the time since (at most two cycles'): the
        arbiter's own rule, within [0, motors.max_pull_mm] and at most
        `arbiter.max_rate_mm_per_s`, so a goal from anywhere moves no servo beyond the limit
        or faster than the rate."""
        now = time.monotonic()
        elapsed_s = min(now - self.written_at, 2.0 / self.cfg.motors.state_rate_hz)
        self.written_at = now
        if self.goal_pull_mm is not None:
            self.written_mm = limited(self.written_mm, self.goal_pull_mm,
                                      self.cfg.motors.max_pull_mm,
                                      self.cfg.arbiter.max_rate_mm_per_s * elapsed_s)
        return self.written_mm

    def suspects(self, reading: Reading) -> NDArray[np.bool_]:
        """Servos that may have rebooted: torque off while it should be on (and neither a
        hardware error nor, as found before, another program turned it off), or a value out
        of its range."""
        known_off = np.isin(self.cfg.motors.ids, list(self.switched_off))
        self.switched_off -= {i for i, on in zip(self.cfg.motors.ids, reading.torque_on,
                                                 strict=True) if on}
        unexpected_off = (~reading.torque_on & (reading.hw_error == 0) & ~known_off
                          if not self.latch.engaged else np.zeros(MOTORS, bool))
        return unexpected_off | self.implausible(reading)

    def implausible(self, reading: Reading) -> NDArray[np.bool_]:
        """Servos reading a value no servo of this arm gives: out of the register's range,
        or a pull no tendon can have."""
        motors = self.cfg.motors
        low, high = pull_window_mm(motors)
        pull_mm = ticks_to_pull_mm(reading.position_ticks, motors, self.zero_ticks)
        limit_ma = xm430.CURRENT_LIMIT_MAX * xm430.CURRENT_UNIT_MA
        return ((reading.torque_byte > 1) | (reading.hw_error & ~xm430.HW_ERROR_BITS != 0)
                | (np.abs(reading.current_ma) > limit_ma) | (pull_mm < low) | (pull_mm > high)
                | (reading.temperature_c <= 0) | (reading.temperature_c > xm430.TEMPERATURE_MAX_C))

    def recover(self, suspects: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Set up again, with its zero, every suspect servo that rebooted; which did. A
        servo that reads as reset (`suspects`) and whose indirect addresses are gone has
        rebooted: the others are held (no goal is written while it is set up), it is set up
        again, its zero found again within one turn, and it goes back to its goal at the
        profile velocity; motor/state marks it `rebooted` and the log says so."""
        motors, chain = self.cfg.motors, self.chain
        rebooted = np.zeros(MOTORS, bool)
        for m in np.flatnonzero(suspects):
            dxl_id = motors.ids[m]
            if not chain.indirect_lost(dxl_id):
                if dxl_id not in self.switched_off:
                    self.switched_off.add(dxl_id)
                    self.log.warning("servo %d's torque is off, and neither the driver nor a "
                                     "hardware error turned it off (its registers are as set "
                                     "up): another program on the bus?", dxl_id)
                continue
            if fault := chain.configure(dxl_id):
                self.log.error("servo %d rebooted with a hardware error (%s): its torque "
                               "stays off", dxl_id, fault)
                continue
            present = chain.read_register(dxl_id, xm430.PRESENT_POSITION)
            self.zero_ticks[m] = zero_near(np.full(MOTORS, present), self.in_turn, motors)[m]
            if not self.latch.engaged:
                chain.hold(dxl_id, present)
            rebooted[m] = True
            pull = ticks_to_pull_mm(np.full(MOTORS, present), motors, self.zero_ticks)[m]
            self.log.warning("servo %d rebooted (torque off, its RAM back to defaults): the "
                             "others held while it was set up again; zero restored, it is at "
                             "%.1f mm and goes back to its goal of %.1f mm", dxl_id, pull,
                             self.written_mm[m])
        return rebooted

    def comm_failed(self, error: CommError) -> None:
        self.failures += 1
        self.failures_in_a_row += 1
        if worth_a_line(self.failures, LOG_FIRST_FAILURES, LOG_FAILURES_EVERY):
            self.log.warning("bus cycle failed (#%d, %d in a row): %s", self.failures,
                             self.failures_in_a_row, error)
        limit = self.cfg.motors.max_comm_failures
        if self.failures_in_a_row >= limit:
            self.fail(f"the servos stopped answering on {self.cfg.motors.port}: {limit} bus "
                      f"cycles in a row failed (last: {error}); {CHECK_CHAIN}; "
                      f"{self.doctor_hint()}")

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
