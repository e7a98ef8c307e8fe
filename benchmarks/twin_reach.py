"""Reaching on the digital twin, beside a CPU hog: the default episode of
`python launch.py --hardware --emulate` (the real drivers on the wall clock against the
emulated servos and sensors, sim/twin.py) run N times per reach goal, and the rate reached.

A report, not a test: it exits 0 whatever the figures."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

from tendril import bus

ROOT = Path(__file__).resolve().parent.parent
GOALS = ("sensed_surface", "best_record")
TARGET = 0.9
"""Of the runs of each goal, the share that must reach: 9 of 10 (docs/hardware.md)."""
EPISODE_TIMEOUT_S = 300.0
HOG = "while True: pass"


class Run(NamedTuple):
    goal: str
    seed: int
    reached: bool
    final_distance_mm: float | None
    wall_s: float
    failure: str


@contextlib.contextmanager
def hogs(count: int) -> Iterator[None]:
    """`count` processes, each a busy loop: one core each, at normal priority."""
    procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(count)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def episode(goal: str, seed: int, out: Path) -> Run:
    """One dry run's default episode with `goal`; a run that fails says why."""
    started = time.monotonic()
    run = subprocess.run(
        [sys.executable, "launch.py", "--hardware", "--emulate", "--listen",
         bus.free_endpoint(), "--out", str(out), "--quiet", "--no-figure", "--rerun", "off",
         "--timeout", str(EPISODE_TIMEOUT_S), "--seed", str(seed),
         "--set", f"controller.reach_goal={goal}"],
        cwd=ROOT, capture_output=True, text=True, timeout=EPISODE_TIMEOUT_S + 120)
    wall_s = time.monotonic() - started
    summary = out / "summary.json"
    if run.returncode != 0 or not summary.exists():
        why = (run.stderr.strip().splitlines() or [f"exit {run.returncode}"])[-1]
        return Run(goal, seed, False, None, wall_s, why)
    s = json.loads(summary.read_text())
    return Run(goal, seed, bool(s["reached"]), s["final_distance_mm"], wall_s,
               s.get("failure", ""))


def describe(run: Run) -> str:
    final = "-" if run.final_distance_mm is None else f"{run.final_distance_mm:.1f} mm"
    return (f"{run.goal:>14}  seed {run.seed:2d}  {'reached' if run.reached else 'missed '}"
            f"  final {final:>8}  {run.wall_s:5.0f} s{'  ' + run.failure if run.failure else ''}")


def main(argv: list[str] | None = None) -> int:
    """Run i of each goal has seed i (the twin's sensor noise); the goals take turns, so
    that both meet the same load, beside `--hogs` busy processes that last as long. Printed:
    each run as it ends (goal, seed, reached, final distance by the twin's truth, wall s),
    then the machine (cores, hogs, the load average over the runs) and per goal the rate
    reached against TARGET."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.twin_reach",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=10, help="episodes per goal (default: 10)")
    p.add_argument("--goals", default=",".join(GOALS),
                   help="controller.reach_goal values, comma-separated (default: %(default)s)")
    p.add_argument("--hogs", type=int, default=1,
                   help="busy processes beside the runs, one core each (default: 1)")
    p.add_argument("--out", type=Path, help="keep the run folders here (default: a temporary one)")
    args = p.parse_args(argv)
    goals = [g for g in args.goals.split(",") if g]
    runs: list[Run] = []
    with contextlib.ExitStack() as stack:
        out = args.out or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        load_before = os.getloadavg()
        started = time.monotonic()
        with hogs(args.hogs):
            for seed in range(args.runs):
                for goal in goals:
                    runs.append(episode(goal, seed, out / f"{goal}-{seed:02d}"))
                    print(describe(runs[-1]), flush=True)
        minutes = (time.monotonic() - started) / 60
        load = os.getloadavg()
    print(f"\nmachine: {os.cpu_count()} cores, {args.hogs} hog(s) busy beside the runs; load "
          f"average {load_before[0]:.2f} before, {load[1]:.2f} over the last 5 min, "
          f"{load[2]:.2f} over 15 ({minutes:.0f} min of runs)")
    for goal in goals if runs else ():
        of = [r for r in runs if r.goal == goal]
        reached = sum(r.reached for r in of)
        verdict = "met" if reached >= TARGET * len(of) else "missed"
        print(f"{goal}: reached {reached} of {len(of)} (target {TARGET * len(of):.0f} of "
              f"{len(of)}: {verdict})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
