"""Benchmark of the arm model (`tendril.kinematics.forward`): shape, backbone and sensors.

    python -m sim.bench [--repeats N] [--batch N] [--points N]

Prints the single-call time on the all-taut fast path and on the slack (QP) path, and
the batch throughput, each next to its target. Times are medians over repeats after a
warm-up, measured with time.perf_counter. A report, not a test: it never fails.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from tendril import kinematics
from tendril.config import Robot, Sensors

SINGLE_FAST_US = 30.0
SINGLE_SLACK_US = 150.0
BATCH_CONFIGS_PER_S = 500_000.0


def _median_s(call: Callable[[], object], number: int, repeats: int) -> float:
    """Median seconds per call over `repeats` runs of `number` calls, after a warm-up."""
    for _ in range(max(1, number // 10)):
        call()
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            call()
        runs.append((time.perf_counter() - start) / number)
    return statistics.median(runs)


def fast_pulls(robot: Robot, rng: np.random.Generator, count: int) -> np.ndarray:
    """Pull vectors on the all-taut path: those that hold random tendon tensions."""
    return kinematics.pulls_for_tensions(rng.uniform(0.0, 1.0, (count, 9)), robot)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.bench", description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats (median)")
    parser.add_argument("--batch", type=int, default=10_000, help="configurations per batch")
    parser.add_argument("--points", type=int, default=10, help="backbone points per section")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    robot, sensors = Robot(), Sensors()
    rng = np.random.default_rng(args.seed)
    fast = fast_pulls(robot, rng, 64)
    assert not kinematics.shape_from_pulls(fast, robot).slack.any(), "fast set must be taut"
    slack = np.zeros((64, 9))
    slack[:, 0::3] = rng.uniform(5.0, 40.0, (64, 3))  # one route pulled: antagonists slack
    assert kinematics.shape_from_pulls(slack, robot).slack.any(axis=-1).all()
    batch = fast_pulls(robot, rng, args.batch)

    def cycle(pulls: np.ndarray) -> Callable[[], object]:
        rows = [row for row in pulls]
        state = {"i": 0}

        def call() -> object:
            state["i"] = (state["i"] + 1) % len(rows)
            return kinematics.forward(rows[state["i"]], robot, sensors, args.points)

        return call

    single_fast = _median_s(cycle(fast), 2000, args.repeats) * 1e6
    single_slack = _median_s(cycle(slack), 500, args.repeats) * 1e6
    per_batch = _median_s(lambda: kinematics.forward(batch, robot, sensors, args.points), 3,
                          args.repeats)
    rate = args.batch / per_batch

    def line(name: str, value: str, target: str, ok: bool) -> None:
        print(f"{name:44s} {value:>16s}   target {target:>14s}   {'ok' if ok else 'MISSED'}")

    print(f"tendril.kinematics.forward: shape + {args.points} backbone points/section + "
          f"{len(sensors.azimuth_deg)} sensor poses")
    line("single call, all-taut fast path", f"{single_fast:.1f} us", f"<= {SINGLE_FAST_US:.0f} us",
         single_fast <= SINGLE_FAST_US)
    line("single call, slack path (QP)", f"{single_slack:.1f} us", f"<= {SINGLE_SLACK_US:.0f} us",
         single_slack <= SINGLE_SLACK_US)
    line(f"batch of {args.batch}, fast path", f"{rate:,.0f} cfg/s",
         f">= {BATCH_CONFIGS_PER_S:,.0f}", rate >= BATCH_CONFIGS_PER_S)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
