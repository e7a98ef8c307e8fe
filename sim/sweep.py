"""Sweep the workspace: single targets all round the arm, each run as a `launch.py --sim`
episode, `--jobs` at once, into a new folder under runs/: the generated scenario
(sweep.toml), a row per placement (sweep.csv), the report (sweep.md) and the map
(sweep.png). `--docs` writes the last two to docs/ (docs/sweep.md)."""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import get_args

from sim.scenarios import load_scenario
from sim.workspace import sample
from tendril.bus import free_endpoint
from tendril.config import Config, Controller, Sim
from tendril.files import write_keeping_notes
from tendril.messages import ResistModeName, Target

ROOT = Path(__file__).resolve().parent.parent

SURFACE_DISTANCES_MM = (70.0, 100.0, 130.0)
"""The target surface's distance from the arm's axis: at the tip's reach of bends of about
35, 50 and 70 degrees (the default target's is 98 mm). Of the surface, not the centre
(which stands one radius further out), so that the two sizes meet the workspace alike."""
HEIGHTS_MM = (220.0, 260.0)
"""Target centres' heights: below and above the straight arm's tip (252 mm)."""
DEFAULT_GOAL = Controller().reach_goal
PAPER_GOAL = "best_record"
"""docs/sweep.md is the sweep of the paper's reach rule; another goal's has
docs/sweep-<goal>.md."""
DEFAULT_PHYSICS = Sim().physics
FIELDS = ("name", "diameter_mm", "azimuth_deg", "surface_distance_mm", "height_mm",
          "reachable", "strategy_reachable", "observable", "strategy", "reached",
          "final_distance_mm", "best_sensed_mm", "ticks")


@dataclass(frozen=True)
class SweepPlacement:
    name: str
    diameter_mm: float
    azimuth_deg: float
    surface_distance_mm: float
    height_mm: float

    @property
    def target(self) -> Target:
        radius = self.diameter_mm / 2
        r = self.surface_distance_mm + radius
        a = math.radians(self.azimuth_deg)
        return Target(center_mm=(round(r * math.cos(a), 1), round(r * math.sin(a), 1),
                                 self.height_mm), radius_mm=radius)


def placements(azimuths: int, diameters_mm: Sequence[float],
               distances_mm: Sequence[float] = SURFACE_DISTANCES_MM,
               heights_mm: Sequence[float] = HEIGHTS_MM,
               first_azimuth_deg: float = 0.0) -> list[SweepPlacement]:
    """Every combination, `azimuths` azimuths evenly round from `first_azimuth_deg`."""
    return [SweepPlacement(f"d{d:03.0f}-az{az:05.1f}-s{s:03.0f}-z{z:03.0f}", d, az, s, z)
            for d in diameters_mm for z in heights_mm for s in distances_mm
            for az in (first_azimuth_deg + 360.0 * i / azimuths for i in range(azimuths))]


def scenario_text(sweep: Sequence[SweepPlacement], cfg: Config, name: str = "sweep",
                  reachable_only: bool = False, command: str = "python -m sim.sweep") -> str:
    """The placements as a scenario file named `name`, tagged by the arm model; with
    `reachable_only`, only those tagged reachable and observable."""
    lines = [f'name = "{name}"', 'description = "Single targets all round the arm, '
             f'generated ({command})."', ""]
    workspace = sample(cfg)
    for p in sweep:
        tags = workspace.tags((p.target,), cfg)
        if reachable_only and not (tags.reachable and tags.observable):
            continue
        centre = ", ".join(f"{c:.1f}" for c in p.target.center_mm)
        lines += ["[[placements]]", f'name = "{p.name}"',
                  f"targets = [{{center_mm = [{centre}], radius_mm = {p.target.radius_mm}}}]",
                  f"reachable = {str(tags.reachable).lower()}",
                  f"observable = {str(tags.observable).lower()}", ""]
    return "\n".join(lines)


def report(rows: list[dict], settings: Sequence[str]) -> str:
    """Markdown: per size, the fraction reached of the placements the strategy can reach
    and observe, and every one of those not reached."""
    strategy = rows[0]["strategy"]
    tagged = [r for r in rows if r["strategy_reachable"] and r["observable"]]
    goal = setting(settings, "controller.reach_goal", DEFAULT_GOAL)
    physics = setting(settings, "sim.physics", DEFAULT_PHYSICS)
    lines = ["# Workspace sweep" + ("" if goal == PAPER_GOAL else f": reach goal {goal}")
             + ("" if physics == DEFAULT_PHYSICS else f", {physics} simulator"), "",
             f"`python -m sim.sweep --strategy {strategy}"
             f"{''.join(f' --set {s}' for s in settings)}`: one episode per placement, "
             "the kinematic simulator unless set otherwise. Reachable: the arm model "
             f"comes within contact of the target in some bend; with {strategy}: in some bend "
             "held against that resistance (it shortens the arm's reach).", "",
             "| diameter | placements | reachable | reachable with "
             f"{strategy}, observable | run | reached | fraction |",
             "|---|---|---|---|---|---|---|"]
    for d in sorted({r["diameter_mm"] for r in rows}):
        group = [r for r in tagged if r["diameter_mm"] == d]
        run = [r for r in group if r["reached"] is not None]
        reached = sum(bool(r["reached"]) for r in run)
        lines.append(f"| {d:.0f} mm | {sum(r['diameter_mm'] == d for r in rows)} | "
                     f"{sum(r['diameter_mm'] == d and r['reachable'] for r in rows)} | "
                     f"{len(group)} | {len(run)} | {reached} | {_percent(reached, len(run))} |")
    run = [r for r in tagged if r["reached"] is not None]
    reached = sum(bool(r["reached"]) for r in run)
    beyond = [r for r in rows if r["reachable"] and not r["strategy_reachable"]
              and r["reached"] is not None]
    lines += ["", f"**Reached {reached} of {len(run)} placements reachable with {strategy} "
              f"and observable ({_percent(reached, len(run))}).** Of the {len(beyond)} run "
              f"that only the unresisted arm can reach, {sum(bool(r['reached']) for r in beyond)}"
              " reached.", "",
              "## Not reached, though reachable and observable", "",
              "| placement | final distance | best sensed |", "|---|---|---|"]
    for r in run:
        if not r["reached"]:
            lines.append(f"| {r['name']} | {r['final_distance_mm']:.1f} mm | "
                         f"{_mm(r['best_sensed_mm'])} |")
    return "\n".join(lines) + "\n"


def setting(settings: Sequence[str], key: str, default: str) -> str:
    """The value the episodes ran with for config `key`: the last `settings` gave it."""
    values = [s.split("=", 1)[1] for s in settings if s.startswith(f"{key}=")]
    return values[-1] if values else default


def docs_stem(settings: Sequence[str]) -> str:
    """docs/sweep for the paper's reach goal on the kinematic simulator;
    docs/sweep-<goal>, docs/sweep-<physics> or docs/sweep-<goal>-<physics> otherwise.
    `--docs` writes the report and the map there, keeping the notes at the end of the
    report; nothing else under docs/ changes."""
    goal = setting(settings, "controller.reach_goal", DEFAULT_GOAL)
    physics = setting(settings, "sim.physics", DEFAULT_PHYSICS)
    return "-".join(["sweep", *([goal] if goal != PAPER_GOAL else []),
                     *([physics] if physics != DEFAULT_PHYSICS else [])])


def _percent(part: int, whole: int) -> str:
    return f"{100 * part / whole:.0f}%" if whole else "-"


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} mm"


def draw(rows: list[dict], path: Path) -> None:
    """The map: a polar panel per height (rows) and size (columns), azimuth round and the
    surface distance out; each placement coloured by its final distance, a dot where
    reached, a cross where not, grey where the arm model says the strategy cannot reach it
    or no sensor can see it, or where it was not run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["diameter_mm"] for r in rows})
    heights = sorted({r["height_mm"] for r in rows}, reverse=True)
    fig, axes = plt.subplots(len(heights), len(sizes), subplot_kw={"projection": "polar"},
                             figsize=(4.8 * len(sizes) + 1.2, 4.0 * len(heights)), squeeze=False)
    fig.subplots_adjust(wspace=0.45, hspace=0.3, right=0.82, top=0.88)
    norm = matplotlib.colors.Normalize(0.0, 20.0)
    for i, z in enumerate(heights):
        for j, d in enumerate(sizes):
            ax = axes[i][j]
            group = [r for r in rows if r["height_mm"] == z and r["diameter_mm"] == d]
            for r in group:
                theta, rho = math.radians(r["azimuth_deg"]), r["surface_distance_mm"]
                if not (r["strategy_reachable"] and r["observable"]) or r["reached"] is None:
                    ax.scatter(theta, rho, s=18, c="0.75", marker="s")
                    continue
                colour = plt.cm.viridis_r(norm(min(r["final_distance_mm"], 20.0)))
                ax.scatter(theta, rho, s=60, color=colour, marker="o" if r["reached"] else "X",
                           edgecolors="k", linewidths=0.5)
            ax.set_rlim(0, max(SURFACE_DISTANCES_MM) * 1.15)
            ax.set_rlabel_position(112.0)
            ax.set_title(f"{d:.0f} mm target, centre at z = {z:.0f} mm", fontsize=9)
            ax.tick_params(labelsize=7)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="viridis_r"),
                 cax=fig.add_axes((0.86, 0.3, 0.02, 0.4)), label="final distance, mm")
    fig.suptitle("Azimuth round, target surface's distance from the arm's axis (mm) out. "
                 "Dot: reached; cross: not;\ngrey: out of the strategy's reach or of the "
                 "sensors' view, or not run", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_episode(scenario: Path, placement: int, out: Path, args: argparse.Namespace) -> dict:
    """One placement's `launch.py --sim` episode in `out`, without the Rerun bridge (the
    sweep needs only the summaries); its summary."""
    folder = out / f"{placement:03d}"
    cmd = [sys.executable, str(ROOT / "launch.py"), "--sim", "--quiet", "--overwrite",
           "--listen", free_endpoint(), "--out", str(folder), "--timeout", "600",
           "--scenario", str(scenario), "--placement", str(placement),
           "--strategy", args.strategy, "--seed", str(args.seed),
           *(f"--set={item}" for item in args.set), "--without", "rerun_bridge"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{folder} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return json.loads((folder / "summary.json").read_text())


def run_episodes(scenario: Path, chosen: Sequence[int], out: Path,
                 args: argparse.Namespace) -> dict[int, dict]:
    """Each chosen placement's summary, `args.jobs` episodes at once, with a line as each
    one ends: the time so far and an estimate of the time left."""
    results: dict[int, dict] = {}
    start = time.monotonic()
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run_episode, scenario, i, out, args) for i in chosen]
        for n, (i, future) in enumerate(zip(chosen, futures, strict=True), 1):
            results[i] = r = future.result()
            elapsed = time.monotonic() - start
            print(f"[{n}/{len(chosen)}] placement {i}: {r['final_distance_mm']:.1f} mm"
                  f"{'' if r['reached'] else ' (not reached)'} ({elapsed:.0f} s, about "
                  f"{elapsed / n * (len(chosen) - n):.0f} s left)", flush=True)
    return results


def run(args: argparse.Namespace, sizes: list[float], out: Path) -> list[dict]:
    """Run the sweep's episodes into `out`; its rows, also written to sweep.csv. One
    single-target placement per azimuth, distance and height for each target diameter
    (`placements`), tagged as the scenarios are tagged (`sim.workspace`: reachable,
    observable by the arm model) and also as reachable or not under the strategy's
    resistance (the arm bent and resisting at rest: proportional resistance shortens its
    reach)."""
    out.mkdir(parents=True, exist_ok=True)
    cfg = Config()
    sweep = placements(args.azimuths, sizes, first_azimuth_deg=args.first_azimuth)
    (out / "sweep.toml").write_text(scenario_text(sweep, cfg))
    (out / "settings.txt").write_text("".join(f"{item}\n" for item in args.set))
    scenario = load_scenario(out / "sweep.toml")
    chosen = [i for i, pl in enumerate(scenario.placements)
              if not args.reachable_only or (pl.reachable and pl.observable)]
    print(f"sim.sweep: {len(chosen)} episodes of {len(sweep)} placements into {out}",
          flush=True)
    results = run_episodes(out / "sweep.toml", chosen, out / "episodes", args)
    resisted = sample(cfg, strategy=args.strategy)
    rows = []
    for i, (pl, sp) in enumerate(zip(scenario.placements, sweep, strict=True)):
        result = results.get(i, {})
        rows.append({"name": pl.name, "diameter_mm": sp.diameter_mm,
                     "azimuth_deg": sp.azimuth_deg,
                     "surface_distance_mm": sp.surface_distance_mm, "height_mm": sp.height_mm,
                     "reachable": pl.reachable,
                     "strategy_reachable": resisted.tags(pl.targets, cfg).reachable,
                     "observable": pl.observable, "strategy": args.strategy,
                     "reached": result.get("reached"),
                     "final_distance_mm": result.get("final_distance_mm"),
                     "best_sensed_mm": result.get("best_sensed_mm"),
                     "ticks": result.get("ticks")})
    with (out / "sweep.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return rows


def _parsed(row: dict[str, str]) -> dict:
    """A row of sweep.csv with its numbers and flags typed again (empty: not run)."""
    flags = ("reachable", "strategy_reachable", "observable", "reached")
    text = ("name", "strategy")
    return {k: (v if k in text else None if v == "" else v == "True" if k in flags
                else float(v)) for k, v in row.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--azimuths", type=int, default=12, help="azimuths round the arm "
                   "(default: %(default)s)")
    p.add_argument("--first-azimuth", type=float, default=0.0, metavar="DEG",
                   help="the first azimuth (default: %(default)s, route 0)")
    p.add_argument("--sizes", default="100,160",
                   help="target diameters in mm, comma-separated (default: %(default)s)")
    p.add_argument("--reachable-only", action="store_true",
                   help="run only the placements tagged reachable and observable")
    p.add_argument("--strategy", default="proportional", choices=get_args(ResistModeName),
                   help="the resistance while reaching (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2, help="episodes at once (default: %(default)s)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="a config value for every episode, as launch.py --set (repeatable)")
    p.add_argument("--out", help="run folder (default: runs/sweep-<time>)")
    p.add_argument("--docs", action="store_true",
                   help="write the report and the map to docs/ (the report's notes kept)")
    p.add_argument("--report-only", action="store_true",
                   help="redraw the report and the map from --out's sweep.csv, running nothing")
    p.add_argument("--scenario-only", metavar="FILE", type=Path,
                   help="write the placements as a scenario (named as FILE's stem; with "
                   "--reachable-only, those reachable and observable), running nothing")
    args = p.parse_args(argv)
    if args.azimuths < 1:
        p.error("--azimuths: at least 1")
    try:
        sizes = [float(s) for s in args.sizes.split(",")]
    except ValueError:
        p.error(f"--sizes: diameters in mm, comma-separated, not {args.sizes!r}")
    if args.report_only and not (args.out and (Path(args.out) / "sweep.csv").exists()):
        p.error("--report-only redraws an earlier sweep: give its folder with --out (it "
                "holds sweep.csv)")
    if args.scenario_only:
        command = " ".join(["python -m sim.sweep", *(argv if argv is not None else sys.argv[1:])])
        args.scenario_only.write_text(scenario_text(
            placements(args.azimuths, sizes, first_azimuth_deg=args.first_azimuth), Config(),
            args.scenario_only.stem, args.reachable_only, command))
        print(f"wrote {args.scenario_only}: "
              f"{len(load_scenario(args.scenario_only).placements)} placements")
        return 0
    out = Path(args.out or ROOT / "runs" / time.strftime("sweep-%Y%m%d-%H%M%S"))
    if args.report_only:
        with (out / "sweep.csv").open() as f:
            rows = [_parsed(r) for r in csv.DictReader(f)]
        saved = out / "settings.txt"
        settings = saved.read_text().splitlines() if saved.exists() else []
    else:
        rows, settings = run(args, sizes, out), args.set
    text = report(rows, settings)
    (out / "sweep.md").write_text(text)
    draw(rows, out / "sweep.png")
    print(text)
    if args.docs:
        stem = docs_stem(settings)
        write_keeping_notes(ROOT / "docs" / f"{stem}.md", text)
        shutil.copy(out / "sweep.png", ROOT / "docs" / f"{stem}.png")
        print(f"wrote docs/{stem}.md (its notes kept) and docs/{stem}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
