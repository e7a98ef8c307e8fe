"""Compare the reaching strategies like the paper's Table I: `python -m sim.compare`.

Runs one simulated episode (`launch.py --sim`) per strategy and placement of the
scenarios, then writes a report of the final arm-to-target distance, grouped by
whether the placement is reachable: mean and spread per strategy, and the paired
differences between strategies as in Table I ("how much one strategy outperforms
the other"): for "A vs B", B's distance minus A's, negative where B ends closer.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from sim.scenarios import load_scenario
from tendril.bus import free_endpoint
from tendril.files import write_keeping_notes

STRATEGIES = ("off", "constant", "proportional")
PAIRS = (("off", "constant"), ("off", "proportional"), ("constant", "proportional"))
ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Trial:
    scenario: str
    placement: int
    name: str
    reachable: bool
    observable: bool
    strategy: str


def run_trial(trial: Trial, out: Path, seed: int, settings: Sequence[str] = ()) -> dict:
    folder = out / f"{Path(trial.scenario).stem}-{trial.placement:02d}-{trial.strategy}"
    cmd = [sys.executable, str(ROOT / "launch.py"), "--sim", "--quiet", "--overwrite",
           "--listen", free_endpoint(), "--out", str(folder), "--timeout", "600",
           "--scenario", trial.scenario, "--placement", str(trial.placement),
           "--strategy", trial.strategy, "--seed", str(seed),
           *(f"--set={item}" for item in settings),
           "--without", "rerun_bridge"]  # no recordings: the table needs only the summaries
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{folder.name} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return json.loads((folder / "summary.json").read_text())


def run_trials(trials: Sequence[Trial], out: Path, seed: int, settings: Sequence[str],
               jobs: int) -> list[dict]:
    """The summary of each trial (`run_trial`), `jobs` episodes at once, printing a line as
    each one ends with the time so far and an estimate of the time left."""
    results, start = [], time.monotonic()
    with ThreadPoolExecutor(jobs) as pool:
        futures = [pool.submit(run_trial, t, out, seed, settings) for t in trials]
        for n, (trial, future) in enumerate(zip(trials, futures, strict=True), 1):
            results.append(future.result())
            elapsed = time.monotonic() - start
            print(f"[{n}/{len(trials)}] {Path(trial.scenario).stem} {trial.name} "
                  f"{trial.strategy}: {results[-1]['final_distance_mm']:.1f} mm"
                  f"{'' if results[-1]['reached'] else ' (not reached)'} ({elapsed:.0f} s, "
                  f"about {elapsed / n * (len(trials) - n):.0f} s left)", flush=True)
    return results


def _stats(values: list[float]) -> str:
    if not values:
        return "-"
    spread = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.2f} ± {spread:.2f} mm"


def report(rows: list[tuple[Trial, dict]]) -> str:
    """The markdown report of the trials (of the strategies they hold)."""
    run = {t.strategy for t, _ in rows}
    strategies = [s for s in STRATEGIES if s in run]
    pairs = [(a, b) for a, b in PAIRS if a in run and b in run]
    final = {(t.scenario, t.placement, t.strategy): r["final_distance_mm"] for t, r in rows}
    places = sorted({(t.scenario, t.placement, t.name, t.reachable, t.observable)
                     for t, _ in rows})
    lines = ["# Reaching strategies compared (simulation)", "",
             "Final arm-to-target distance (sim truth) after one episode per placement and "
             "strategy; regenerate with `python -m sim.compare`. \"A vs B\": B's distance "
             "minus A's, mean ± standard deviation over the placements (negative: B closer).",
             "",
             "| target | " + " | ".join(strategies) + " | "
             + " | ".join(f"{a} vs {b}" for a, b in pairs) + " |",
             "|---" * (1 + len(strategies) + len(pairs)) + "|"]
    for reachable in (False, True):
        group = [p for p in places if p[3] == reachable]
        per = [_stats([final[(p[0], p[1], s)] for p in group]) for s in strategies]
        diffs = [_stats([final[(p[0], p[1], b)] - final[(p[0], p[1], a)] for p in group])
                 for a, b in pairs]
        label = f"{'reachable' if reachable else 'not reachable'} ({len(group)})"
        lines.append(f"| {label} | " + " | ".join(per + diffs) + " |")
    lines += ["", "## Every trial", "",
              "| scenario | placement | reachable | observable | "
              + " | ".join(strategies) + " |", "|---" * (4 + len(strategies)) + "|"]
    for scenario, index, name, reachable, observable in places:
        cells = [f"{final[(scenario, index, s)]:.1f}" for s in strategies]
        lines.append(f"| {scenario} | {name} | {reachable} | {observable} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", default="paper_100,paper_160",
                   help="comma-separated scenario names (default: %(default)s)")
    p.add_argument("--out", default="runs/compare", help="folder of the episodes' run folders")
    p.add_argument("--report", default="docs/strategies.md", help="markdown report to write")
    p.add_argument("--jobs", type=int, default=2, help="episodes at once (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--observable-only", action="store_true",
                   help="skip placements no sensor can see (they only measure exploration)")
    p.add_argument("--placements", metavar="INDEXES",
                   help="only these placements of each scenario, e.g. 0,5 (default: all)")
    p.add_argument("--strategies", default=",".join(STRATEGIES),
                   help="comma-separated strategies (default: %(default)s)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="a config value for every episode, as launch.py --set (repeatable)")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the report from <out>/trials.json without running episodes")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.report_only:
        fields = {f for f in Trial.__dataclass_fields__}
        saved = json.loads((out / "trials.json").read_text())
        write_report(Path(args.report), [(Trial(**{k: v for k, v in r.items() if k in fields}),
                                          r) for r in saved])
        return 0
    strategies = args.strategies.split(",")
    if unknown := set(strategies) - set(STRATEGIES):
        p.error(f"--strategies: unknown {', '.join(sorted(unknown))} (known: "
                f"{', '.join(STRATEGIES)})")
    chosen = {int(i) for i in args.placements.split(",")} if args.placements else None
    trials = []
    for name in args.scenarios.split(","):
        scenario = load_scenario(name)
        for i, place in enumerate(scenario.placements):
            if (args.observable_only and not place.observable) or (chosen and i not in chosen):
                continue
            trials += [Trial(name, i, place.name, place.reachable, place.observable, s)
                       for s in strategies]
    rows = list(zip(trials, run_trials(trials, out, args.seed, args.set, args.jobs),
                    strict=True))
    (out / "trials.json").write_text(json.dumps(
        [{**t.__dict__, **r} for t, r in rows], indent=1))
    print(write_report(Path(args.report), rows))
    return 0


def write_report(path: Path, rows: list[tuple[Trial, dict]]) -> str:
    """Write the report to `path`, keeping the notes below its NOTES line."""
    return write_keeping_notes(path, report(rows))


if __name__ == "__main__":
    sys.exit(main())
