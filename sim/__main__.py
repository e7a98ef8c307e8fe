"""The simulator process: the arm, its servos and sensors, and the targets, behind the
same keys as the real robot (DESIGN sections 3 and 5).

Lockstep (default): publish tick n (`motor/state`, `sensor/proximity`, `sim/truth`,
then `clock`), wait for the `motor/goal` of tick n, step, publish tick n+1. Tick n
is sent again every `arbiter.lockstep_timeout_s` until its goal arrives, so that a
message lost on the way is sent again (docs/protocol.md, Lockstep). The episode's
result ends the lockstep: the world holds at the result's tick. Realtime
(`sim.lockstep = false`): step every `sim.tick_s` of wall time toward the latest goal,
with tick -1.
"""

from __future__ import annotations

import time

import numpy as np

from sim.world import Reading, World, placement_of
from tendril import keys
from tendril.agent import Agent, every, on
from tendril.messages import MOTORS, Clock, EpisodeResult, MotorGoal, SimDisturb


class Simulator(Agent):
    """Kinematic simulator of the tendon-driven continuum arm: servos, shape, ToF sensors."""

    publishes = (keys.MOTOR_STATE, keys.SENSOR_PROXIMITY, keys.SIM_TRUTH, keys.CLOCK)

    def setup(self) -> None:
        placement = placement_of(self.cfg)
        self.log.info("scenario %s, placement %s (reachable %s, observable %s), %s",
                      self.cfg.sim.scenario, placement.name, placement.reachable,
                      placement.observable,
                      "lockstep" if self.cfg.sim.lockstep else "realtime")
        self.world = World(self.cfg, placement.targets)
        self.goal_mm = np.zeros(MOTORS)
        self.sim_tick = 0
        self.lockstep = self.cfg.sim.lockstep
        self.over = False
        self.send(self.world.step(self.goal_mm, 0.0, self.sim_tick if self.lockstep else -1))

    def send(self, reading: Reading) -> None:
        self.sent_at = time.monotonic()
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

    @on(keys.MOTOR_GOAL)
    def goal(self, goal: MotorGoal) -> None:
        """Realtime: the goal to step toward. Lockstep: the goal of tick n steps to n+1;
        any other goal (of another tick, or of none) is not the loop's and is ignored."""
        if not self.lockstep:
            self.goal_mm = np.asarray(goal.pull_mm)
        elif goal.tick == self.sim_tick and not self.over:
            self.goal_mm = np.asarray(goal.pull_mm)
            self.sim_tick += 1
            self.send(self.world.step(self.goal_mm, self.cfg.sim.tick_s, self.sim_tick))

    @every(lambda cfg: cfg.sim.tick_s)
    def run_realtime(self) -> None:
        if not self.lockstep:
            self.send(self.world.step(self.goal_mm, self.cfg.sim.tick_s, -1))

    @every(lambda cfg: cfg.arbiter.lockstep_timeout_s / 4)
    def resend(self) -> None:
        """Tick n again when its goal has not come within the lockstep timeout: every stage
        that hears it again sends again what it sent, and a message lost on the way comes."""
        waited_s = time.monotonic() - self.sent_at
        if self.lockstep and not self.over and waited_s >= self.cfg.arbiter.lockstep_timeout_s:
            self.log.info("no goal for tick %d after %.1f s; sending it again", self.sim_tick,
                          waited_s)
            self.sent_at = time.monotonic()
            self.send_again()

    @on(keys.SIM_DISTURB, immediate=True)
    def disturb(self, disturbance: SimDisturb) -> None:
        self.world.tendon_offset_mm = np.asarray(disturbance.tendon_offset_mm)
        if disturbance.targets is not None:
            self.world.move_targets(disturbance.targets)
        self.log.info("disturbed: tendon offsets %s mm, targets %s",
                      disturbance.tendon_offset_mm, disturbance.targets)


if __name__ == "__main__":
    Simulator.main()
