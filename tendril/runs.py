"""The run folders the launcher leaves under runs/: list them, and clean old ones away.

    python -m tendril.runs                        each run: when, mode, episodes, outcome, size
    python -m tendril.runs clean --keep 10        remove all but the newest 10 runs
    python -m tendril.runs clean --older-than 7   remove the runs of more than 7 days ago

`clean` says what it would remove and asks first (`--yes` does not ask, `--dry-run` only
says)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

RUNS = Path("runs")
DAY_S = 86400.0


@dataclass(frozen=True)
class Run:
    """One run folder and what its files say of it."""

    path: Path
    modified: float
    """The newest file's time: when the run last wrote."""
    size_bytes: int
    summaries: tuple[dict, ...]
    """The summary of each episode done."""
    episodes: int
    """Episodes begun."""

    def outcome(self) -> str:
        if not self.summaries:
            return "no result (stopped, or still running)"
        reached = sum(bool(s.get("reached")) for s in self.summaries)
        failed = sum(bool(s.get("failure")) for s in self.summaries)
        modes = sorted({str(s.get("backend", s.get("mode", "?"))) for s in self.summaries})
        return (f"{len(self.summaries)} of {self.episodes} done, reached {reached}"
                + f", failed {failed}" * bool(failed) + f" ({', '.join(modes)})")


def find_runs(folder: Path) -> list[Run]:
    """The run folders directly in `folder`, oldest first: those the launcher wrote, which
    hold config.toml, or episode-NNN folders that do. Nothing else under `folder` is
    touched."""
    if not folder.is_dir():
        return []
    runs = []
    for path in folder.iterdir():
        episodes = sorted(path.glob("episode-*/config.toml")) or sorted(path.glob("config.toml"))
        if not path.is_dir() or not episodes:
            continue
        files = [f for f in path.rglob("*") if f.is_file()]
        summaries = tuple(json.loads(s.read_text()) for e in episodes
                          if (s := e.with_name("summary.json")).exists())
        runs.append(Run(path, max(f.stat().st_mtime for f in files),
                        sum(f.stat().st_size for f in files), summaries, len(episodes)))
    return sorted(runs, key=lambda r: (r.modified, r.path.name))


def megabytes(size_bytes: int) -> str:
    return f"{size_bytes / 1e6:,.1f} MB"


def show(runs: Sequence[Run]) -> None:
    for run in runs:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(run.modified))
        print(f"{run.path}  {when}  {megabytes(run.size_bytes):>10}  {run.outcome()}")


def to_clean(runs: Sequence[Run], keep: int | None, older_than_days: float | None) -> list[Run]:
    """The runs beyond the newest `keep`, and those last written more than `older_than_days`
    ago."""
    chosen = list(runs[:max(len(runs) - keep, 0)]) if keep is not None else []
    if older_than_days is not None:
        before = time.time() - older_than_days * DAY_S
        chosen += [r for r in runs if r.modified < before and r not in chosen]
    return chosen


def main(argv: Sequence[str] | None = None) -> int:
    """List the runs, or `clean`: say what it would remove and ask first; `--yes` removes
    without asking, `--dry-run` only says."""
    p = argparse.ArgumentParser(prog="python -m tendril.runs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", type=Path, default=RUNS,
                   help="the folder of the run folders (default: %(default)s)")
    sub = p.add_subparsers(dest="command")
    c = sub.add_parser("clean", help="remove old run folders")
    c.add_argument("--keep", type=int, metavar="N", help="keep the newest N runs")
    c.add_argument("--older-than", type=float, metavar="DAYS",
                   help="remove the runs last written more than DAYS days ago")
    c.add_argument("--yes", action="store_true", help="remove without asking")
    c.add_argument("--dry-run", action="store_true", help="only say what would be removed")
    args = p.parse_args(argv)
    runs = find_runs(args.dir)
    if args.command is None:
        show(runs)
        if not runs:
            print(f"no run folders in {args.dir}")
        return 0
    if args.keep is None and args.older_than is None:
        p.error("clean: say which runs go: --keep N, --older-than DAYS, or both")
    if args.keep is not None and args.keep < 0:
        p.error(f"clean: --keep {args.keep}: give 0 or more")
    chosen = to_clean(runs, args.keep, args.older_than)
    if not chosen:
        print(f"nothing to remove in {args.dir} ({len(runs)} runs)")
        return 0
    show(chosen)
    total = megabytes(sum(r.size_bytes for r in chosen))
    if args.dry_run:
        print(f"would remove {len(chosen)} of {len(runs)} runs, {total}")
        return 0
    if not args.yes:
        if not sys.stdin.isatty():
            print("tendril: not a terminal to ask on; pass --yes to remove, or --dry-run",
                  file=sys.stderr)
            return 1
        if input(f"remove these {len(chosen)} runs, {total}? [y/N] ").strip().lower() != "y":
            print("nothing removed")
            return 0
    for run in chosen:
        shutil.rmtree(run.path)
    print(f"removed {len(chosen)} of {len(runs)} runs, {total}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
