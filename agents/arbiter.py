"""The arbiter: every behaviour's tendon pulls composed into one safe motor goal, as
behaviour-based control sums its behaviours' contributions (docs/protocol.md, Agents)."""

from __future__ import annotations

import numpy as np

from tendril import keys
from tendril.agent import Agent, each_tick, on
from tendril.latch import EstopLatch
from tendril.messages import MOTORS, Estop, MotorGoal, Pull
from tendril.servo import limited


def composed(previous_mm: np.ndarray, contributions: list[np.ndarray], max_pull_mm: float,
             step_mm: float) -> np.ndarray:
    """The next goal: the sum of the contributions in [0, max_pull_mm], reached from
    `previous_mm` by at most `step_mm` per tendon (`limited`)."""
    return limited(previous_mm, sum(contributions, np.zeros(MOTORS)), max_pull_mm, step_mm)


class Arbiter(Agent):
    """Compose pull/* into motor/goal: sum, clip, rate-limit; estop holds."""

    tunable = ("arbiter.max_rate_mm_per_s",)
    goal_mm = np.zeros(MOTORS)
    last_t: float | None = None

    def setup(self) -> None:
        self.latch = EstopLatch()

    @on(keys.ESTOP, immediate=True)
    def stop_motion(self, msg: Estop) -> None:
        """An estop holds the last goal until an operator clears it (`tendril estop
        --clear`), also across a restart of the arbiter (its journal); the simulator and
        the drivers hold on their own too."""
        if not msg.clear:
            self.latch.engage(msg.reason)
            self.log.warning("estop: %s; holding the goal until it is cleared", msg.reason)
        elif self.latch.release() is not None:
            self.log.warning("estop cleared (%s): composing goals again", msg.reason)

    @each_tick(keys.PULL_ANY, out=keys.MOTOR_GOAL)
    def compose(self, pulls: dict[str, Pull]) -> MotorGoal:
        """The contributions are pull/bend, pull/resist and any pull/<name> a user adds; the
        goal is their sum in [0, motors.max_pull_mm] (tendons only pull), and no tendon's
        goal moves faster than `arbiter.max_rate_mm_per_s`, the rule the simulator and the
        servo driver apply again to every goal they take. In lockstep it waits each tick for
        every live contributor."""
        if not self.latch.engaged:
            step_mm = self.cfg.arbiter.max_rate_mm_per_s * self.elapsed_s()
            self.goal_mm = composed(self.goal_mm, [np.asarray(p.pull_mm) for p in pulls.values()],
                                    self.cfg.motors.max_pull_mm, step_mm)
        return MotorGoal(pull_mm=self.goal_mm)

    def elapsed_s(self) -> float:
        """Time since the last goal: one tick in lockstep, the clock's otherwise."""
        if self.tick >= 0:
            return self.cfg.sim.tick_s
        now, last = self.now(), self.last_t
        self.last_t = now
        return self.cfg.sim.tick_s if last is None else now - last


if __name__ == "__main__":
    Arbiter.main()
