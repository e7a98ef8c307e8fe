"""What a trial measured: the paper's metric (IV.D, Table I) and the stability it credits to
proportional pulling, from the trial's `sim/truth` ticks (what motion capture shows on the
bench)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from tendril.messages import SimTruth

SETTLE_S = 1.0
"""The final stretch of an episode whose stability is measured."""
SETTLED_MM = 0.5
"""A pushed tip this close to where it ends has settled (about the tip's RMS at rest)."""


@dataclass(frozen=True)
class Measured:
    """The paper compares "the best reaching performance" of each trial: here the least
    true arm-to-target gap during the reaching phase, `best_distance_mm`. Its reaching-trial
    figure credits proportional pulling with a steadier arm: over the last SETTLE_S of the
    episode (the arm held at its final bend), the tip's RMS distance from its mean
    (`tip_sd_mm`), the gap's standard deviation and the tip's mean speed. A trial whose tip
    is pushed (`mujoco.impulse_tick`) measures apart from reaching how the held arm takes it
    (`settling`)."""

    best_distance_mm: float | None
    reach_time_s: float | None
    tip_sd_mm: float | None
    distance_sd_mm: float | None
    tip_speed_mm_per_s: float | None
    settling_s: float | None = None
    disturbed_rms_mm: float | None = None


NOTHING = Measured(None, None, None, None, None)


def measure(truth: Mapping[int, SimTruth], reach_tick: int | None, end_tick: int,
            tick_s: float, contact_mm: float, push_tick: int = -1) -> Measured:
    """The measures of one lockstep episode: `truth` maps each tick to its `sim/truth`;
    the reaching starts at `reach_tick` (None: it never did), the tip is pushed at
    `push_tick` (-1: never) and the episode ends at `end_tick`."""
    if reach_tick is None:
        return NOTHING
    ticks = [n for n in range(reach_tick, end_tick + 1) if n in truth]
    if not ticks:
        return NOTHING
    gaps = np.array([truth[n].distance_mm for n in ticks])
    contact = next((n for n, g in zip(ticks, gaps, strict=True) if g <= contact_mm), None)
    settle = [n for n in ticks if n > end_tick - SETTLE_S / tick_s]
    tips = np.array([truth[n].tip_mm for n in settle], float)
    speeds = np.linalg.norm(np.diff(tips, axis=0), axis=1) / tick_s
    return Measured(
        best_distance_mm=float(gaps.min()),
        reach_time_s=None if contact is None else (contact - reach_tick) * tick_s,
        tip_sd_mm=float(math.sqrt(np.mean(np.sum((tips - tips.mean(axis=0)) ** 2, axis=1)))),
        distance_sd_mm=float(np.std([truth[n].distance_mm for n in settle])),
        tip_speed_mm_per_s=float(speeds.mean()) if len(speeds) else 0.0,
        **(settling(truth, push_tick, ticks, tick_s) if push_tick in ticks[:-1] else {}),
    )


def settling(truth: Mapping[int, SimTruth], push_tick: int, ticks: list[int], tick_s: float
             ) -> dict[str, float]:
    """After the push at `push_tick`: the time until the tip stays within SETTLED_MM of
    where it ends (at the last of `ticks`), and its RMS distance from there."""
    after = [n for n in ticks if n >= push_tick]
    tips = np.array([truth[n].tip_mm for n in after], float)
    off = np.linalg.norm(tips - tips[-1], axis=1)
    away = np.flatnonzero(off > SETTLED_MM)
    return {"settling_s": float(away[-1] + 1) * tick_s if len(away) else 0.0,
            "disturbed_rms_mm": float(math.sqrt(np.mean(off ** 2)))}


def missing_ticks(truth: Mapping[int, object], end_tick: int) -> list[int]:
    """The ticks 0..`end_tick` of which no truth was heard."""
    return [n for n in range(end_tick + 1) if n not in truth]
