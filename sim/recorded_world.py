"""The bench played back from a recording (sim.replay): each tick's readings as they were
recorded, whatever the goals (tendril.recording), so that a recorded lockstep episode is
re-driven into the behaviours as it was sensed."""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

import numpy as np

from sim.world import Reading
from tendril import keys
from tendril.messages import MotorGoal, MotorState, Proximity, SimTruth, Target, decode
from tendril.recording import RecordingError, read

DIVERGED = "the replay diverged"
"""How the simulator's warning of the first tick whose goal is not the recording's begins:
"the replay diverged at tick N: ..." (the launcher's summary says so)."""
READINGS = {keys.MOTOR_STATE.expr: MotorState, keys.SENSOR_PROXIMITY.expr: Proximity,
            keys.SIM_TRUTH.expr: SimTruth}


class RecordingEnded(RecordingError):
    """A tick beyond the recording's last."""


class RecordedWorld:
    """The readings of a recorded lockstep episode, tick by tick: the simulator sends tick
    n's recorded `motor/state`, `sensor/proximity` and `sim/truth`, waits for tick n's goal
    as always, and steps to tick n+1's. The behaviours unchanged, their goals are the
    recording's byte for byte; changed, they see the sensor stream of the original run, open
    loop, and the first tick whose goal differs from the recording's is logged (DIVERGED)."""

    def __init__(self, path: Path, log: logging.Logger) -> None:
        self.path, self.log = path, log
        parts: dict[int, dict[str, object]] = {}
        self.goals: dict[int, tuple[float, ...]] = {}
        wanted = (*READINGS, keys.MOTOR_GOAL.expr)
        for recorded in read(path, wanted):
            cls = READINGS.get(recorded.key, MotorGoal)
            msg = decode(cls, recorded.payload)
            if msg.tick < 0:
                raise RecordingError(f"recording {path}: {recorded.key} of tick {msg.tick}: a "
                                     f"realtime run has no ticks to play back in lockstep; "
                                     f"replay it on the wall clock (tendril replay)")
            if isinstance(msg, MotorGoal):
                self.goals.setdefault(msg.tick, msg.pull_mm)
            else:
                parts.setdefault(msg.tick, {}).setdefault(recorded.key, msg)
        self.readings = {tick: Reading(*(got[k] for k in READINGS))
                         for tick, got in parts.items() if len(got) == len(READINGS)}
        if 0 not in self.readings:
            raise RecordingError(f"recording {path}: no whole reading of tick 0 (motor/state, "
                                 f"sensor/proximity and sim/truth): not a recording of a "
                                 f"simulated lockstep episode from its start")
        self.last_tick = next(n for n in itertools.count() if n + 1 not in self.readings)
        """The last tick of the unbroken run from tick 0."""
        self.diverged_at: int | None = None
        """The first tick whose goal was not the recording's."""
        self.tendon_offset_mm = np.zeros(len(self.readings[0].state.pull_mm))
        log.info("replaying %s: ticks 0-%d", path, self.last_tick)

    def step(self, goal_pull_mm: np.ndarray, dt_s: float, tick: int) -> Reading:
        """The recorded reading of `tick`; the goal that led to it compared with the
        recording's (`dt_s` is the recording's own)."""
        if tick > 0 and self.diverged_at is None and tick - 1 in self.goals \
                and not np.array_equal(goal_pull_mm, self.goals[tick - 1]):
            self.diverged_at = tick - 1
            self.log.warning("%s at tick %d: its goal is not the recording's (by up to %.3f "
                             "mm); from here the behaviours are driven open loop", DIVERGED,
                             tick - 1,
                             np.max(np.abs(goal_pull_mm - np.asarray(self.goals[tick - 1]))))
        if tick > self.last_tick:
            raise RecordingEnded(f"recording {self.path} ends at tick {self.last_tick}; the "
                                 f"episode asks for tick {tick}")
        return self.readings[tick]

    def move_targets(self, targets: tuple[Target, ...]) -> None:
        self.log.warning("replaying a recording: sim/disturb is not applied")


