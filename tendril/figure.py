"""The figure of one episode, `episode.png` beside its summary.json, for a user who will not
open a viewer: drawn from the knowledge base, so that it is the same on the simulator and on
the real arm (`python -m tendril.figure FOLDER [--arm ARM]`)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from tendril import config, kinematics
from tendril.config import Config
from tendril.files import DiskError
from tendril.knowledge_store import knowledge_path, load
from tendril.messages import KnowledgeRecord, Target

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FIGURE = "episode.png"


def episode_figure(cfg: Config, records: Sequence[KnowledgeRecord],
                   targets: Sequence[Target], summary: dict) -> Figure:
    """The figure of an episode's `records` (`folder_figure`), open; ValueError when there
    is none.

    - the tip's path seen from above and from the side: the arm model's tip
      (tendril.kinematics) at the motors' pulls of each record, which is the simulator's
      own under the kinematic physics and on the real arm the model's estimate; the targets
      where the scenario puts them, in the simulator;
    - the distance sensed over the episode, the reaching shaded, the least marked; the final
      true distance of the summary, in the simulator, and why the sensed one stays above it.
    """
    if not records:
        raise ValueError("the knowledge base holds no record")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pulls = np.array([r.motor_pull_mm for r in records], float)
    tip = kinematics.tip_position(kinematics.shape_from_pulls(pulls, cfg.robot), cfg.robot)
    t_s = np.array([r.t for r in records], float)
    t_s -= t_s[0]
    sensed = np.array([np.nan if r.sensed_mm is None else r.sensed_mm for r in records])
    reaching = np.array([r.phase == "reach" for r in records])

    fig = plt.figure(figsize=(11, 4.6))
    above, side, distance = (fig.add_subplot(1, 3, i) for i in (1, 2, 3))
    for ax, (u, v), names in ((above, (0, 1), ("x", "y")), (side, (0, 2), ("x", "z"))):
        ax.plot(tip[~reaching, u], tip[~reaching, v], lw=0.8, color="tab:blue",
                label="exploring")
        ax.plot(tip[reaching, u], tip[reaching, v], lw=1.4, color="tab:orange",
                label="reaching")
        ax.scatter(tip[-1, u], tip[-1, v], s=25, color="tab:orange", zorder=3,
                   label="the tip at the end")
        for i, target in enumerate(targets):
            ax.add_patch(plt.Circle((target.center_mm[u], target.center_mm[v]),
                                    target.radius_mm, fill=False, color="tab:red",
                                    label="target" if i == 0 else None))
        ax.scatter(0, 0, s=40, c="k", marker="+")
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_xlabel(f"{names[0]}, mm")
        ax.set_ylabel(f"{names[1]}, mm")
        ax.grid(alpha=0.3)
    above.set_title("tip, from above", fontsize=9)
    side.set_title("tip, from the side", fontsize=9)
    above.legend(fontsize=8, loc="lower left")

    distance.plot(t_s, sensed, lw=0.8, color="tab:blue")
    if reaching.any():
        distance.axvspan(t_s[reaching][0], t_s[-1], color="tab:orange", alpha=0.15,
                         label="reaching")
    if np.isfinite(sensed).any():
        best = int(np.nanargmin(sensed))
        distance.scatter(t_s[best], sensed[best], s=25, color="tab:green", zorder=3,
                         label=f"least sensed {sensed[best]:.1f} mm")
    if (final := summary.get("final_distance_mm")) is not None:
        distance.axhline(final, color="tab:red", lw=0.8, ls="--",
                         label=f"final, true {final:.1f} mm (arm to target)")
        distance.annotate("a sensor ranges down its axis: where the body touches,\nthe "
                          "sensed range stays above the true gap", (0.5, -0.2),
                          xycoords="axes fraction", ha="center", va="top", fontsize=7,
                          color="0.35")
    distance.set_xlabel("time, s")
    distance.set_ylabel("distance sensed, mm")
    distance.grid(alpha=0.3)
    distance.legend(fontsize=8, loc="upper right")
    distance.set_title("distance sensed (gaps: no target in range)", fontsize=9)

    where = f", {summary['scenario']} {summary['placement']}, seed {summary['seed']}" \
        if "scenario" in summary else ""
    outcome = summary.get("failure") or ("reached" if summary.get("reached") else "not reached")
    fig.suptitle(f"episode {summary.get('episode', 0)}: {summary.get('strategy')}{where}, "
                 f"{summary.get('backend')}: {outcome}", fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.985, bottom=0.2, top=0.86, wspace=0.3)
    return fig


def folder_figure(folder: Path, arm: str) -> Figure:
    """The figure of the episode in `folder` (its config.toml, knowledge base and
    summary.json, whose `targets` are where the simulator put them), open; ValueError,
    OSError or DiskError naming what is missing or wrong."""
    summary = json.loads((folder / "summary.json").read_text())
    targets = msgspec.convert(summary.get("targets", []), tuple[Target, ...])
    records = load(knowledge_path(folder, arm), logging.getLogger("figure"))
    return episode_figure(config.load(folder / "config.toml"), records, targets, summary)


def draw_folder(folder: Path, arm: str) -> Path:
    """`folder/episode.png` of the episode in `folder` (`folder_figure`); its path."""
    import matplotlib.pyplot as plt

    fig = folder_figure(folder, arm)
    path = folder / FIGURE
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """The launcher runs this as a process of its own for each episode, so that
    matplotlib's memory is not the launcher's across many episodes."""
    p = argparse.ArgumentParser(prog="python -m tendril.figure",
                                description="Draw an episode's figure, <FOLDER>/episode.png, "
                                            "from its config.toml, knowledge base and "
                                            "summary.json.")
    p.add_argument("folder", type=Path, help="the episode's folder")
    p.add_argument("--arm", default="arm0", help="whose knowledge base (default: arm0)")
    args = p.parse_args(argv)
    try:
        print(draw_folder(args.folder, args.arm))
    except (OSError, ValueError, DiskError, config.ConfigError, msgspec.ValidationError) as e:
        print(f"no figure of {args.folder}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
