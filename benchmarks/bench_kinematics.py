"""Benchmark of the arm model, `tendril.kinematics.forward` (pulls to shape, backbone and
sensor poses): a single call on the all-taut fast path and on the slack (QP) path, and a
batch's throughput, each next to its target."""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np

from tendril import kinematics
from tendril.config import Robot, Sensors

SINGLE_FAST_US = 30.0
SINGLE_SLACK_US = 150.0
BATCH_CONFIGS_PER_S = 500_000.0


def timings_s(call: Callable[[np.ndarray], object], inputs: Sequence[np.ndarray], rounds: int,
              repeats: int) -> list[float]:
    """Seconds per call of each repeat: `rounds` passes over `inputs`, after a warm-up."""
    for x in inputs:
        call(x)
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(rounds):
            for x in inputs:
                call(x)
        runs.append((time.perf_counter() - start) / (rounds * len(inputs)))
    return runs


def taut_pulls(robot: Robot, rng: np.random.Generator, count: int) -> np.ndarray:
    """Pull vectors on the all-taut path: those that hold random tendon tensions (the tip
    tendons' at least their share of the spring preload)."""
    tension = rng.uniform(0.0, 1.0, (count, robot.motor_count))
    tension[:, -3:] += robot.spring_preload_n / 3
    return kinematics.pulls_for_tensions(tension, robot)


def slack_pulls(robot: Robot, rng: np.random.Generator, count: int) -> np.ndarray:
    """Principal bends (one route pulled, more toward the tip) with antagonists pulled by
    alpha = 0..0.5 of it: the slack path with one to six slack tendons."""
    pull = np.zeros((count, robot.sections, 3))
    route = rng.integers(0, 3, count)
    agonist = rng.uniform(2.0, 12.0, (count, 1)) * np.arange(1, robot.sections + 1)
    pull[:, :, :] = rng.uniform(0.0, 0.5, (count, 1, 1)) * agonist[:, :, None]
    pull[np.arange(count), :, route] = agonist
    return pull.reshape(count, -1)


def main(argv: list[str] | None = None) -> int:
    """Print each figure, the median over repeats (the best in brackets) after a warm-up
    (`timings_s`, time.perf_counter); 1 when a target is missed. The machine's cores and
    load average are printed before and after the timings: a miss under load (another
    process busy on the cores) is told from a slower model by them, not by the exit code."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_kinematics",
                                     description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("--repeats", type=int, default=9, help="timed repeats (default 9)")
    parser.add_argument("--batch", type=int, default=10_000,
                        help="configurations per batch (default 10000)")
    parser.add_argument("--points", type=int, default=10,
                        help="backbone points per section (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random pulls")
    args = parser.parse_args(argv)

    robot, sensors = Robot(), Sensors()
    rng = np.random.default_rng(args.seed)
    fast, slack = taut_pulls(robot, rng, 64), slack_pulls(robot, rng, 64)
    if kinematics.shape_from_pulls(fast, robot).slack.any():
        raise SystemExit("benchmarks.bench_kinematics: the fast-path pulls are not all taut")
    if not kinematics.shape_from_pulls(slack, robot).slack.any(axis=-1).all():
        raise SystemExit("benchmarks.bench_kinematics: the slack-path pulls do not all need the QP")
    batch = taut_pulls(robot, rng, args.batch)

    def one(pull: np.ndarray) -> object:
        return kinematics.forward(pull, robot, sensors, args.points)

    load_before = f"{os.getloadavg()[0]:.2f}"
    single_fast = [t * 1e6 for t in timings_s(one, list(fast), 30, args.repeats)]
    single_slack = [t * 1e6 for t in timings_s(one, list(slack), 10, args.repeats)]
    rates = [args.batch / t for t in timings_s(one, [batch], 3, args.repeats)]

    print(f"tendril.kinematics.forward: shape, {args.points} backbone points per section, "
          f"{len(sensors.azimuth_deg)} sensor poses; median (best) of {args.repeats}")
    print(f"  machine: {os.cpu_count()} cores, load average {load_before} before the "
          f"timings, {os.getloadavg()[0]:.2f} after (1 min)")
    rows = [
        ("single call, all-taut fast path", single_fast, "{:.1f} us", SINGLE_FAST_US, min),
        ("single call, slack path (QP)", single_slack, "{:.1f} us", SINGLE_SLACK_US, min),
        (f"batch of {args.batch}, fast path", rates, "{:,.0f} configs/s", BATCH_CONFIGS_PER_S,
         max),
    ]
    missed = []
    for name, values, unit, target, best in rows:
        median = statistics.median(values)
        ok = median <= target if best is min else median >= target
        figure = f"{unit.format(median)} ({unit.format(best(values)).split()[0]})"
        goal = f"{'<=' if best is min else '>='} {unit.format(target)}"
        print(f"  {name:34s} {figure:>30s}   target {goal:20s} {'ok' if ok else 'MISSED'}")
        missed += [] if ok else [name]
    if missed:
        print(f"benchmarks.bench_kinematics: missed {len(missed)} of {len(rows)} targets "
              f"({'; '.join(missed)}); with a load average near or above the cores, run it "
              "again on an idle machine")
    return 1 if missed else 0


if __name__ == "__main__":
    raise SystemExit(main())
