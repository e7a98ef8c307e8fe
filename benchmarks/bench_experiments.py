"""Benchmark of the experiments' runner: trials per minute on this machine, with one worker
and with several side by side, on the same small protocol (docs/benchmarks.md,
Experiments). A report, not a test: it always exits 0."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def protocol(trials: int, rotations: int) -> str:
    """The protocol: each trial a whole lockstep episode on the default target, strategy off
    and proportional, `trials` each, `controller.rotations` as given (6 the paper's)."""
    return (f'name = "bench"\ntrials = {trials}\nstrategies = ["off", "proportional"]\n'
            f'settings = {{ "controller.rotations" = {rotations} }}\n\n'
            '[[scenarios]]\nname = "default"\nplacements = [0]\n')


def trials_per_minute(path: Path, out: Path, workers: int, trials: int) -> float:
    """The protocol at `path` run by `python -m sim.experiments run` with `workers`. The
    benchmark runs it once with one worker and once with `--workers`, one after the other,
    so that their ratio holds on a noisy machine."""
    started = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "sim.experiments", "run", str(path),
                          "--workers", str(workers), "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True)
    minutes = (time.monotonic() - started) / 60.0
    if run.returncode != 0:
        raise SystemExit(f"the run failed:\n{run.stdout[-2000:]}{run.stderr[-2000:]}")
    return 2 * trials / minutes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_experiments",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=3, help="trials per strategy "
                        "(default: %(default)s)")
    parser.add_argument("--rotations", type=int, default=6,
                        help="exploration rotations of each trial (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 2,
                        help="the parallel run's workers (default: the cores, %(default)s)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.toml"
        path.write_text(protocol(args.trials, args.rotations))
        single = trials_per_minute(path, Path(folder) / "one", 1, args.trials)
        parallel = trials_per_minute(path, Path(folder) / "many", args.workers, args.trials)
    load = os.getloadavg()[0]
    print(f"{2 * args.trials} trials of {args.rotations} rotations each, load {load:.1f} on "
          f"{os.cpu_count()} cores")
    print(f"| workers | trials per minute | against one |\n|---|---|---|\n"
          f"| 1 | {single:.1f} | 1.00 |\n"
          f"| {args.workers} | {parallel:.1f} | {parallel / single:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
