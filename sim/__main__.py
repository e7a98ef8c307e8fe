"""The simulator process: the arm, its servos and sensors, and the targets, behind the same
keys as the real robot, in lockstep by default or on the wall clock (docs/protocol.md, Keys
and Lockstep)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from sim.world import Reading, World, placed_targets, placement_of
from tendril import keys
from tendril.agent import LOG_DROPS_EVERY, LOG_FIRST_DROPS, Agent, every, on
from tendril.config import Config
from tendril.journal import JournalError
from tendril.latch import EstopLatch
from tendril.messages import (
    MOTORS,
    Clock,
    EpisodeResult,
    Estop,
    KnowledgeRecord,
    MotorGoal,
    SimDisturb,
    Target,
)
from tendril.servo import limited
from tendril.throttle import worth_a_line

if TYPE_CHECKING:
    from sim.physical_world import PhysicalWorld

FIRST_TICK_AGAIN_S = 0.1
"""How long the first tick's goal may take before the tick is sent again (unsaid: its copies
change nothing), and again: the first puts of a new session (or of one whose stages have
just begun a new episode, redeclaring their subscribers) can go out before the routes to
every stage have reached it, and a lost first tick would otherwise wait the whole lockstep
timeout."""
MAX_TARGETS = 64
"""The most targets a `sim/disturb` may place."""
MAX_COORD_MM = 5000.0
"""A disturbed target's centre lies within this of the base on every axis..."""
MAX_RADIUS_MM = 1000.0
"""...and its radius in (0, MAX_RADIUS_MM]; a tendon offset is within +-motors.max_pull_mm."""


def world_for(cfg: Config, targets: tuple[Target, ...]) -> World | PhysicalWorld:
    """The bench of `cfg.sim.physics`: the kinematic `World`, or the MuJoCo arm's
    (imported only then: the kinematic simulator does not pay MuJoCo's import)."""
    if cfg.sim.physics == "mujoco":
        from sim.physical_world import PhysicalWorld

        return PhysicalWorld(cfg, targets)
    return World(cfg, targets)

class Simulator(Agent):
    """Simulator of the tendon-driven continuum arm: servos, shape, ToF sensors; the arm
    kinematic or physical (sim.physics)."""

    publishes = (keys.MOTOR_STATE, keys.SENSOR_PROXIMITY, keys.SIM_TRUTH, keys.CLOCK)

    def setup(self) -> None:
        """The world: simulated, or with `sim.replay` (`launch.py --replay FILE`) the
        readings of a recorded lockstep episode instead of a simulated arm, tick by tick,
        whatever the goals (sim/recorded_world.py). A realtime world is not journaled, and a
        restarted one refuses to go on (docs/protocol.md, Recovery)."""
        if self.args.resume and not self.cfg.sim.lockstep:
            raise JournalError("a realtime world is stepped by the wall clock, not by what "
                               "the journal holds: it cannot be resumed, and the episode "
                               "cannot go on; start a new one")
        placement = placement_of(self.cfg)
        self.log.info("scenario %s, placement %s (reachable %s, observable %s), %s, %s "
                      "physics", self.cfg.sim.scenario, placement.name, placement.reachable,
                      placement.observable,
                      "lockstep" if self.cfg.sim.lockstep else "realtime", self.cfg.sim.physics)
        if self.cfg.sim.replay:  # imported only then: MCAP's reader is not the simulator's cost
            from sim.recorded_world import RecordedWorld

            self.world = RecordedWorld(Path(self.cfg.sim.replay), self.log)
        else:
            self.world = world_for(self.cfg, placed_targets(self.cfg, placement))
        self.goal_mm = np.zeros(MOTORS)
        """The goal the motors follow, taken through `limited`..."""
        self.wanted_mm = np.zeros(MOTORS)
        """...from the newest goal heard (realtime)."""
        self.clipped = 0
        self.sim_tick = 0
        self.first_tick: int | None = None
        """The tick this simulator sent first (the newest of its journal, resumed): set at
        the first look for a goal that has not come (`resend`)."""
        self.lockstep = self.cfg.sim.lockstep
        self.over = False
        self.latch = EstopLatch()
        self.send(self.world.step(self.goal_mm, 0.0, self.sim_tick if self.lockstep else -1))

    def send(self, reading: Reading) -> None:
        self.sent_at = time.monotonic()
        if not self.lockstep:
            now = time.time()
            reading = Reading(*(msgspec.structs.replace(m, t=now) for m in (
                reading.state, reading.proximity, reading.truth)))
        self.publish(keys.MOTOR_STATE, reading.state)
        self.publish(keys.SENSOR_PROXIMITY, reading.proximity)
        self.publish(keys.SIM_TRUTH, reading.truth)
        if self.lockstep:
            self.publish(keys.CLOCK, Clock(t=reading.state.t, tick=self.sim_tick))

    @on(keys.EPISODE_RESULT)
    def end(self, result: EpisodeResult) -> None:
        """The episode is over at the result's tick: in lockstep, step no further (the
        result comes in its tick, before that tick's goal)."""
        if self.lockstep and result.tick == self.sim_tick:
            self.over = True
            self.log.info("episode over at tick %d; holding", result.tick)

    @on(keys.KNOWLEDGE_RECORD)
    def recorded(self, record: KnowledgeRecord) -> None:
        """Nothing to do: waiting for it is the point (tick n is in the knowledge base)."""

    @on(keys.ESTOP, immediate=True)
    def stop_motion(self, msg: Estop) -> None:
        """An estop holds the motors where their goal was until it is cleared (`tendril
        estop --clear`): the world goes on stepping, the goals are not taken."""
        if not msg.clear:
            self.latch.engage(msg.reason)
            self.wanted_mm = self.goal_mm
            self.log.warning("estop: %s; the motors hold until it is cleared", msg.reason)
        elif self.latch.release() is not None:
            self.log.warning("estop cleared (%s): taking goals again", msg.reason)

    @on(keys.MOTOR_GOAL)
    def goal(self, goal: MotorGoal) -> None:
        """Realtime: the goal to step toward. Lockstep: the goal of tick n steps to n+1;
        any other goal (of another tick, or of none) is not the loop's and is ignored.
        Under an estop no goal is taken.

        In lockstep tick n is published (`motor/state`, `sensor/proximity`, `sim/truth`,
        then `clock`), then the simulator waits for the `motor/goal` of tick n, and for the
        knowledge agent's record of tick n when one is live (the world moves on once the
        tick is in the knowledge base), steps, and publishes tick n+1. The episode's result
        ends the lockstep: the world holds at the result's tick (`end`)."""
        if not self.lockstep:
            if not self.latch.engaged:
                self.wanted_mm = np.asarray(goal.pull_mm)
                self.check(goal, np.clip(self.wanted_mm, 0.0, self.cfg.motors.max_pull_mm))
        elif goal.tick == self.sim_tick and not self.over:
            if not self.latch.engaged:
                self.goal_mm = self.limited(goal.pull_mm)
                self.check(goal, self.goal_mm)
            self.sim_tick += 1
            self.send(self.world.step(self.goal_mm, self.cfg.sim.tick_s, self.sim_tick))

    def limited(self, wanted_mm: tuple[float, ...] | np.ndarray) -> np.ndarray:
        """The goal to step with: `wanted_mm` in [0, max_pull_mm], at most one tick's worth
        of the arbiter's rate from the goal before. Defence in depth, the arbiter's own rule
        (`tendril.servo.limited`): a goal from anywhere moves no simulated motor beyond the
        limit or faster than the rate. A goal the arbiter sent comes out unchanged, so a
        clean lockstep episode is the same byte for byte."""
        step_mm = self.cfg.arbiter.max_rate_mm_per_s * self.cfg.sim.tick_s
        return limited(self.goal_mm, wanted_mm, self.cfg.motors.max_pull_mm, step_mm)

    def check(self, goal: MotorGoal, taken_mm: np.ndarray) -> None:
        """Count and log a goal that was not taken as sent (first few, then every 1000th)."""
        if np.array_equal(taken_mm, goal.pull_mm):
            return
        self.clipped += 1
        if worth_a_line(self.clipped, LOG_FIRST_DROPS, LOG_DROPS_EVERY):
            self.log.warning("motor/goal #%d of tick %d clipped to [0, %g] mm and %g mm/s "
                             "(asked up to %.1f mm)", self.clipped, goal.tick,
                             self.cfg.motors.max_pull_mm, self.cfg.arbiter.max_rate_mm_per_s,
                             max(goal.pull_mm))

    @every(lambda cfg: cfg.sim.tick_s)
    def run_realtime(self) -> None:
        """Realtime (`sim.lockstep = false`): a step every `sim.tick_s` of wall time toward
        the latest goal, with tick -1 and `t` the wall time of the step, as the drivers
        stamp theirs (so that the knowledge agent can pair a reading with the commands of
        its time)."""
        if not self.lockstep:
            self.goal_mm = self.limited(self.wanted_mm)
            self.send(self.world.step(self.goal_mm, self.cfg.sim.tick_s, -1))

    @every(lambda cfg: min(cfg.arbiter.lockstep_timeout_s / 4, FIRST_TICK_AGAIN_S))
    def resend(self) -> None:
        """Tick n again when its goal has not come within the lockstep timeout: every stage
        that hears it again sends again what it sent, and a message lost on the way comes.
        The first tick goes again every FIRST_TICK_AGAIN_S, unsaid, until its goal comes: a
        session's first puts can go out before it has heard of every stage's subscriber."""
        waited_s = time.monotonic() - self.sent_at
        if not self.lockstep or self.over:
            return
        if self.first_tick is None:
            self.first_tick = self.sim_tick
        if self.sim_tick == self.first_tick and waited_s >= FIRST_TICK_AGAIN_S:
            self.log.debug("no goal for tick %d after %.1f s; sending it again", self.sim_tick,
                           waited_s)
        elif waited_s >= self.cfg.arbiter.lockstep_timeout_s:
            self.log.info("no goal for tick %d after %.1f s; sending it again", self.sim_tick,
                          waited_s)
        else:
            return
        self.sent_at = time.monotonic()
        self.send_again()

    @on(keys.SIM_DISTURB, immediate=True)
    def disturb(self, disturbance: SimDisturb) -> None:
        """A `sim/disturb` within the bounds (`out_of_bounds`) applied; one beyond them is
        refused, counted and logged, never applied."""
        if (why := self.out_of_bounds(disturbance)) is not None:
            self.drop(keys.SIM_DISTURB.expr, f"refused: {why}")
            return
        self.world.tendon_offset_mm = np.asarray(disturbance.tendon_offset_mm)
        if disturbance.targets is not None:
            self.world.move_targets(disturbance.targets)
        self.log.info("disturbed: tendon offsets %s mm, targets %s",
                      disturbance.tendon_offset_mm, disturbance.targets)

    def out_of_bounds(self, disturbance: SimDisturb) -> str | None:
        """What puts `disturbance` beyond the bounds (MAX_TARGETS, MAX_COORD_MM,
        MAX_RADIUS_MM, +-motors.max_pull_mm); None when it is within them."""
        max_pull_mm = self.cfg.motors.max_pull_mm
        if any(abs(o) > max_pull_mm for o in disturbance.tendon_offset_mm):
            return f"a tendon offset beyond +-{max_pull_mm:g} mm"
        targets = disturbance.targets or ()
        if len(targets) > MAX_TARGETS:
            return f"{len(targets)} targets, at most {MAX_TARGETS}"
        for i, target in enumerate(targets):
            if any(abs(c) > MAX_COORD_MM for c in target.center_mm):
                return f"target {i}'s centre beyond +-{MAX_COORD_MM:g} mm"
            if not 0.0 < target.radius_mm <= MAX_RADIUS_MM:
                return f"target {i}'s radius {target.radius_mm:g} mm not in (0, {MAX_RADIUS_MM:g}]"
        return None


if __name__ == "__main__":
    Simulator.main()
