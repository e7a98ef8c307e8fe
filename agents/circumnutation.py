"""Abstract behaviour (i), circular shift: the exploration phase, after plants'
circumnutation (paper III.B(i), III.C(i), IV.C)."""

from __future__ import annotations

import math

from tendril import keys
from tendril.agent import Agent, on
from tendril.config import Controller
from tendril.messages import BendCmd, Phase, Proximity
from tendril.pacing import StepClock

SOURCE = "circumnutation"


def schedule(step: int, c: Controller) -> tuple[float, float] | None:
    """(direction_rad, amplitude_mm) of exploration step `step`, None once it is over:
    counter-clockwise, `steps_per_rotation` per turn, the amplitude rising linearly
    from `amplitude_start_mm` to `amplitude_max_mm` after each complete rotation."""
    rotation, index = divmod(step, c.steps_per_rotation)
    if rotation >= c.rotations:
        return None
    rise = rotation / (c.rotations - 1) if c.rotations > 1 else 1.0
    amplitude = c.amplitude_start_mm + (c.amplitude_max_mm - c.amplitude_start_mm) * rise
    return 2.0 * math.pi * index / c.steps_per_rotation, amplitude


class Circumnutation(Agent):
    """Abstract: sweep the bending direction counter-clockwise with growing amplitude."""

    publishes = (keys.BEND_CMD, keys.PHASE)
    tunable = ("controller.early_stop", "controller.early_stop_rise_mm")
    readings = 0
    clock: StepClock | None = None
    exploring = True
    closest_mm: float | None = None
    last = BendCmd(direction_rad=0.0, amplitude_mm=0.0, source=SOURCE)

    @on(keys.SENSOR_PROXIMITY)
    def circular_shift(self, reading: Proximity) -> None:
        """The exploration's step at this reading: "A circular shift of bending is applied
        from actuators in a counter clockwise direction, with an increasing amplitude.
        Specifically, the amplitude of the bending is gradually increased after one complete
        rotation in 100 steps." The resistance to bending stays disabled. Each step is held
        `controller.step_s` seconds of the readings' clock (simulated or wall time), whatever
        the sensors' rate. The phase ends when the schedule is done, or, with
        `controller.early_stop`, once the sensed distance has risen clearly past a minimum
        (`passed_minimum`)."""
        if not self.exploring:
            return
        c = self.cfg.controller
        if self.clock is None:
            self.clock = StepClock(c.step_s)
            self.publish(keys.PHASE, Phase(phase="explore"))
            self.log.info("exploring: %d rotations of %d steps of %g s", c.rotations,
                          c.steps_per_rotation, c.step_s)
        step = schedule(self.clock.step(reading.t), c)
        self.readings += 1
        if step is None or self.passed_minimum(reading.sensed_mm):
            self.exploring = False
            self.log.info("exploration done after %d readings", self.readings - 1)
            self.publish(keys.PHASE, Phase(phase="reach"))
            self.publish(keys.BEND_CMD, self.last)  # hold it: the reaching starts next tick
            return
        direction, amplitude = step
        self.last = BendCmd(direction_rad=direction, amplitude_mm=amplitude, source=SOURCE)
        self.publish(keys.BEND_CMD, self.last)

    def passed_minimum(self, sensed: float | None) -> bool:
        """Early stop: the sensed distance rose `early_stop_rise_mm` above its minimum."""
        if sensed is not None and (self.closest_mm is None or sensed < self.closest_mm):
            self.closest_mm = sensed
        c = self.cfg.controller
        if not c.early_stop or self.closest_mm is None:
            return False
        return sensed is None or sensed > self.closest_mm + c.early_stop_rise_mm


if __name__ == "__main__":
    Circumnutation.main()
