"""The readings' clock: a behaviour's steps counted on the time its readings were taken
(`t`, simulated time in lockstep, wall time on the arm), whatever the sensors' rate or
the machine's load (docs/protocol.md, Changes from the design)."""

from __future__ import annotations

import math

MAX_READING_GAP_S = 1.0
"""Readings further apart than this (or going back in time) are a jump of their clock, a
wall clock set or a pause, which the steps' own time skips."""
STEP_ROUNDING = 1e-9
"""Added to the steps elapsed before flooring: simulated time, a sum of ticks, lands a
hair below a step's start (twelve ticks of 0.02 s add up to 0.23999999999999996)."""


class StepClock:
    """The step at a reading's time `t`: one every `step_s` seconds from the first
    reading; a jump of the readings' clock is skipped, not stepped through."""

    def __init__(self, step_s: float) -> None:
        self.step_s = step_s
        self.started_t: float | None = None
        self.last_t = 0.0

    def step(self, t: float) -> int:
        if self.started_t is None:
            self.started_t = t
        elif not 0.0 <= t - self.last_t <= MAX_READING_GAP_S:
            self.started_t += t - self.last_t
        self.last_t = t
        return math.floor((t - self.started_t) / self.step_s + STEP_ROUNDING)


class Pacer:
    """A plan's ticks at each reading: one per reading in lockstep (its tick >= 0); on the
    wall clock one per `tick_s` of the readings' clock begun since the reading before, from
    the first reading after `restart`, so that a plan counted in ticks lasts its time
    whatever the sensors' rate, and a late reading moves it on by the ticks it missed."""

    def __init__(self, tick_s: float) -> None:
        self.tick_s = tick_s
        self.restart()

    def restart(self) -> None:
        self.clock: StepClock | None = None
        self.done = 0

    def ticks(self, tick: int, t: float) -> int:
        if tick >= 0:
            return 1
        if self.clock is None:
            self.clock = StepClock(self.tick_s)
        due = max(self.clock.step(t) + 1 - self.done, 0)
        self.done += due
        return due
