"""python -m sim.experiments: run an experiment's protocol (docs/experiments.md), be a worker
of one, write its report again (of a run, or of its shards merged), or trace one cell tick
by tick with the paper's figures of a trial. `python -m sim.experiments COMMAND --help`
says each command's flags."""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import shutil
import sys
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

from sim.experiments import protocol as protocols
from sim.experiments.runner import PROTOCOL, RECORDED, Runner, load_results, parse_shard
from sim.experiments.worker import work
from sim.scenarios import load_scenario
from tendril.bus import free_endpoint
from tendril.files import write_keeping_notes

if TYPE_CHECKING:
    from sim.experiments.stats import Design


@cache
def tags(scenario: str, placement: int) -> tuple[bool, bool]:
    """(reachable, observable) of a scenario's placement."""
    place = load_scenario(scenario).placements[placement]
    return place.reachable, place.observable


def group_of(scenario: str, placement: int) -> str | None:
    """Table I's group of a placement; None when no sensor can see it."""
    reachable, observable = tags(scenario, placement)
    return None if not observable else "reachable" if reachable else "not reachable"


PROVENANCE = ("worker", "wall_s", "received_at")
"""Fields of a result that say who ran the trial and how long it took, not what it found:
in results.jsonl, not in results.csv."""


def design_of(chosen: protocols.Protocol, out: Path, rows: list[dict]) -> Design:
    """What the protocol stated before its run, and when it was recorded (the run folder's
    recorded.json, by the first run of the folder; None for a folder older than it)."""
    from sim.experiments.stats import Design

    recorded = out / RECORDED
    at = json.loads(recorded.read_text())["recorded_at"] if recorded.exists() else None
    received = [r["received_at"] for r in rows if "received_at" in r]
    placements = {g: len({(s, p) for s, ps in chosen.scenarios for p in ps
                          if group_of(s, p) == g}) for g in ("reachable", "not reachable")}
    return Design(chosen.equivalence_mm, chosen.assumed_sd_mm, chosen.predictions, placements,
                  at, min(received, default=None), chosen.point_labels())


def write_outputs(out: Path, chosen: protocols.Protocol, rows: list[dict], docs: str | None,
                  run_dir: Path | None = None) -> str:
    """results.csv and report.md in `out` (and the report at `docs`), of the run whose
    folder is `run_dir` (`out` by default: it holds the run's record); the report's text.
    SciPy and matplotlib are imported here, not by a worker (1-3 s before its first trial).

    results.csv holds every trial's spec and measures, and its placement's tags, in trial
    order; who ran it and how long it took (PROVENANCE) are in results.jsonl only, so that
    the table is the same whoever ran the trials. report.md comes with its figures
    (sim.experiments.figures); a tracked doc is written only when `docs` names it (its
    notes, below the line tendril.files.NOTES, kept)."""
    from sim.experiments.figures import draw
    from sim.experiments.stats import report, shared

    out.mkdir(parents=True, exist_ok=True)
    with (out / "results.csv").open("w", newline="") as f:
        table = [{**{k: v for k, v in r.items() if k not in PROVENANCE},
                  "settings": ";".join(r["settings"]),
                  **dict(zip(("reachable", "observable"), tags(r["scenario"], r["placement"]),
                             strict=True))} for r in sorted(rows, key=lambda r: r["index"])]
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for t in table for k in t)))
        writer.writeheader()
        writer.writerows(table)
    design = design_of(chosen, run_dir or out, rows)
    every = shared(rows, chosen.shares())
    figures = draw(every, group_of, out, design.labels)
    text = report(chosen.name, every, group_of, design)

    def with_figures(names: list[str]) -> str:
        return text + "".join(f"\n![{f.stem}]({n})\n" for f, n in zip(figures, names,
                                                                      strict=True))

    (out / "report.md").write_text(with_figures([f.name for f in figures]))
    if docs:
        doc = Path(docs)
        beside = [f"{doc.stem}-{f.name}" for f in figures]
        for f, name_there in zip(figures, beside, strict=True):
            shutil.copyfile(f, doc.with_name(name_there))
        write_keeping_notes(doc, with_figures(beside))
    return text


def run_trace(chosen: protocols.Protocol, args: argparse.Namespace, out: Path) -> int:
    """`trace`: one cell's trials, a strategy each, with the Rerun bridge on, and the
    paper's figures of a trial (sim.experiments.figures.draw_trace) in `out`, each
    strategy's run folder (and its `recording.rrd`) in `<out>/<strategy>/`."""
    from sim.experiments.figures import draw_trace
    from sim.experiments.trace import TraceError, cell_specs, trace_cell

    seed = chosen.seed if args.seed is None else args.seed
    try:
        traces = trace_cell(cell_specs(chosen, args.scenario, args.placement, seed), out)
    except TraceError as e:
        print(f"sim.experiments: {e}", file=sys.stderr)
        return 2
    figures = draw_trace(traces, out)
    if args.docs:
        doc = Path(args.docs)
        for f in figures:
            shutil.copyfile(f, doc.with_name(f"{doc.stem}-trace-{f.name}"))
    print(f"sim.experiments: figures {', '.join(str(f) for f in figures)}; recordings "
          f"{', '.join(str(out / t.spec.strategy / 'recording.rrd') for t in traces)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.experiments", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run a protocol's trials")
    run.add_argument("protocol", help="the protocol's TOML file (docs/experiments.md)")
    run.add_argument("--workers", type=int, default=2,
                     help="workers on this machine, one trial each at a time (default: "
                     "%(default)s; 0: only workers that join from elsewhere)")
    run.add_argument("--listen", metavar="ENDPOINT",
                     help="the runner's router (default: a free port on 127.0.0.1; "
                     "tcp/0.0.0.0:PORT lets workers on other machines join)")
    run.add_argument("--shard", metavar="I/N",
                     help="run only the trials whose index is I modulo N, e.g. 0/4 (one job "
                     "of a job array; `report` merges the N folders)")
    run.add_argument("--out", help="the results' folder (default: runs/<name>-<time>)")
    run.add_argument("--docs", metavar="FILE", help="also write the report there")
    worker = commands.add_parser("worker", help="take trials from a runner")
    worker.add_argument("--connect", required=True, metavar="ENDPOINT",
                        help="the runner's router, as its first line says")
    worker.add_argument("--experiment", required=True, help="the protocol's name")
    worker.add_argument("--out", default="runs/worker",
                        help="where the trials' run folders go (default: %(default)s)")
    again = commands.add_parser("report", help="write the report of a run folder again, or "
                                "of the shards' folders merged")
    again.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                       help="a run's folder, or the folders of its shards (--shard)")
    again.add_argument("--out", help="where the merged report goes (default: the first "
                       "RUN_DIR)")
    again.add_argument("--docs", metavar="FILE", help="also write the report there")
    trace = commands.add_parser("trace", help="one cell's trials tick by tick, and their "
                                "figures")
    trace.add_argument("protocol", help="the protocol's TOML file")
    trace.add_argument("--scenario", required=True, help="one of the protocol's scenarios")
    trace.add_argument("--placement", type=int, required=True, help="its placement's index")
    trace.add_argument("--seed", type=int, help="one of the protocol's seeds (default: its "
                       "first)")
    trace.add_argument("--out", help="the folder (default: runs/<name>-trace-<time>)")
    trace.add_argument("--docs", metavar="FILE", help="also copy the figures beside this "
                       "file, as <its stem>-trace-<figure>.png")
    args = parser.parse_args(argv)

    if args.command == "worker":
        return work(args.connect, args.experiment, Path(args.out))
    if args.command == "report":
        folders = [Path(d) for d in args.run_dirs]
        try:
            chosen = [protocols.load(d / PROTOCOL) for d in folders]
        except protocols.ProtocolError as e:
            parser.error(f"not an experiment's folder: {e}")
        if any(p.trial_specs() != chosen[0].trial_specs() for p in chosen[1:]):
            parser.error(f"{', '.join(map(str, folders))} hold other protocols: merge only "
                         "the shards of one")
        merged: dict[int, dict] = {}
        for folder in folders:
            merged |= load_results(folder)
        if not merged:
            parser.error(f"{', '.join(map(str, folders))}: no results yet")
        if missing := len(chosen[0].trial_specs()) - len(merged):
            print(f"sim.experiments: {missing} trials have no result yet; the report is of "
                  f"the {len(merged)} that have", file=sys.stderr)
        out = Path(args.out) if args.out else folders[0]
        print(write_outputs(out, chosen[0], [r for _, r in sorted(merged.items())],
                            args.docs, folders[0]))
        return 0
    try:
        chosen = protocols.load(args.protocol)
    except protocols.ProtocolError as e:
        print(f"sim.experiments: {e}", file=sys.stderr)
        return 2
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    if args.command == "trace":
        return run_trace(chosen, args, Path(args.out or f"runs/{chosen.name}-trace-{stamp}"))
    out = Path(args.out or f"runs/{chosen.name}-{stamp}")
    try:
        shard = parse_shard(args.shard) if args.shard else (0, 1)
    except ValueError as e:
        parser.error(str(e))
    rows = Runner(chosen, out, args.listen or free_endpoint(), shard).run(args.workers)
    print(write_outputs(out, chosen, rows, args.docs))
    print(f"sim.experiments: {len(rows)} trials in {out}/results.csv, report {out}/report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
