"""An episode's summary: summary.json in its folder, a line of the run's episodes.jsonl,
and its figure, episode.png, drawn by a process of its own (tendril.figure)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import msgspec

from tendril import software
from tendril.files import disk_error, write_atomic
from tendril.messages import EpisodeResult, as_dict

EXIT_EPISODE_FAILED = 3
"""The exit code when an episode could not be carried out (its summary says why)."""
EPISODES = "episodes.jsonl"
"""In the run folder of several episodes, each one's summary as a line of JSON."""


def no_result(result: EpisodeResult, estops: list[dict[str, object]],
              diverged_at: int | None) -> EpisodeResult:
    """An episode an estop stopped, or a replay whose goals left the recording's (its
    truth, and so its final distance, is the recording's), is no result about reaching:
    failed, saying so."""
    if result.failure:
        return result
    if estops:
        first = estops[0]
        return msgspec.structs.replace(
            result, failure=f"estopped at tick {first['tick']}: {first['reason']}")
    if diverged_at is not None:
        return msgspec.structs.replace(
            result, failure=f"replay diverged at tick {diverged_at}: the goals from there are "
                            "not the recording's, whose truth the result is")
    return result


def write_summary(out: Path, result: EpisodeResult, conditions: dict[str, object],
                  extra: dict[str, object], episodes: Path | None) -> Path:
    """summary.json in the episode's folder `out`: the result, what it was a result of, and
    what befell the episode (`extra`, those that happened); with several episodes also a line
    of the run folder's `episodes`. Its path."""
    summary = {**as_dict(result), **conditions, **{k: v for k, v in extra.items()
                                                   if v is not None and v != []}}
    summary["software"] = software.versions()
    write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if episodes is not None:
        try:
            with episodes.open("a") as lines:
                lines.write(json.dumps(summary) + "\n")
        except OSError as e:
            raise disk_error(e, episodes, "write") from None
    return out / "summary.json"


class Figures:
    """The processes drawing episodes' figures, while the run goes on."""

    def __init__(self, say: Callable[[str], None]) -> None:
        self.say = say
        self.drawing: list[subprocess.Popen] = []

    def draw(self, out: Path, arm: str) -> None:
        """episode.png beside the summary in `out`; those drawn already are reaped."""
        self.reap(wait=False)
        self.drawing.append(subprocess.Popen(
            [sys.executable, "-m", "tendril.figure", str(out), "--arm", arm],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))

    def reap(self, wait: bool = True) -> None:
        """The figures' processes ended (`wait`: all of them, else those done); one that
        could not draw its figure is said, and the run goes on."""
        for proc in [p for p in self.drawing if wait or p.poll() is not None]:
            _, said = proc.communicate()
            if proc.returncode != 0:
                self.say(f"tendril: {said.strip() or f'no figure: exit code {proc.returncode}'}")
            self.drawing.remove(proc)


def closing_line(outcomes: list[EpisodeResult], root: Path) -> str:
    """The run's last line, of several episodes."""
    reached = sum(r.reached for r in outcomes)
    failed = sum(bool(r.failure) for r in outcomes)
    n = len(outcomes)
    return (f"tendril: {n} episode{'s' * (n != 1)}, reached {reached}, failed {failed} -> "
            f"{root / EPISODES}")
