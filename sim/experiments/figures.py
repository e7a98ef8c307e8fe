"""The figures of an experiment's report (matplotlib, PNG).

- `strategies.png`: each trial's best distance in the reaching, per strategy, reachable
  and not reachable targets apart as in Table I (those no sensor sees left out); a
  trial's strategies joined by a line (the pairs the differences are taken over).
- `placements.png`: the targets seen from above, a panel per scenario and strategy, each
  placement coloured by its mean best distance, a dot where every trial reached it, a cross where
  not; the arm's base at the centre.
"""

from __future__ import annotations

from pathlib import Path

from sim.experiments.stats import GROUPS, STRATEGIES, Grouping, pairing, values
from sim.scenarios import load_scenario

FIGURES = ("strategies", "placements")


def draw(rows: list[dict], group_of: Grouping, folder: Path) -> list[Path]:
    """The figures of `rows` in `folder`; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if not r["failure"]]
    strategies = [s for s in STRATEGIES if any(r["strategy"] == s for r in done)]
    paths = [folder / f"{name}.png" for name in FIGURES]

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, group_name in zip(axes, reversed(GROUPS), strict=True):
        group = [r for r in done if group_of(r["scenario"], r["placement"]) == group_name]
        trials: dict[tuple, dict[str, float]] = {}
        for r in group:
            if r["best_distance_mm"] is not None:
                trials.setdefault(pairing(r), {})[r["strategy"]] = r["best_distance_mm"]
        for by_strategy in trials.values():
            xs = [i for i, s in enumerate(strategies) if s in by_strategy]
            ax.plot(xs, [by_strategy[strategies[i]] for i in xs], color="0.8", lw=0.6,
                    zorder=1)
        for i, s in enumerate(strategies):
            mine = values([r for r in group if r["strategy"] == s], "best_distance_mm")
            ax.scatter([i] * len(mine), mine, s=14, zorder=2)
            if mine:
                ax.hlines(sum(mine) / len(mine), i - 0.25, i + 0.25, color="k", zorder=3)
        ax.set_xticks(range(len(strategies)), strategies)
        ax.set_title(f"{group_name} targets ({len(trials)} trials)", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("best distance in the reaching, mm")
    fig.suptitle("Each trial's best distance; grey lines join one trial's strategies, "
                 "black bars are means", fontsize=9)
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    scenarios = sorted({r["scenario"] for r in done})
    fig, axes = plt.subplots(len(scenarios), len(strategies),
                             figsize=(4.2 * len(strategies) + 1, 4.0 * len(scenarios) + 0.6),
                             squeeze=False)
    norm = matplotlib.colors.Normalize(0.0, 20.0)
    for row, scenario in zip(axes, scenarios, strict=True):
        placements = load_scenario(scenario).placements
        for ax, s in zip(row, strategies, strict=True):
            for index in sorted({r["placement"] for r in done if r["scenario"] == scenario}):
                mine = [r for r in done if (r["scenario"], r["placement"], r["strategy"]) ==
                        (scenario, index, s)]
                best = values(mine, "best_distance_mm")
                for target in placements[index].targets:
                    x, y, _ = target.center_mm
                    if not best:
                        ax.scatter(x, y, s=30, c="0.75", marker="s")
                        continue
                    colour = plt.cm.viridis_r(norm(min(sum(best) / len(best), 20.0)))
                    ax.scatter(x, y, s=70, color=colour, edgecolors="k", linewidths=0.5,
                               marker="o" if all(r["reached"] for r in mine) else "X")
            ax.scatter(0, 0, s=40, c="r", marker="+")
            ax.set_aspect("equal")
            ax.set_title(f"{scenario}, {s}", fontsize=10)
            ax.set_xlabel("x, mm")
            ax.grid(alpha=0.3)
        row[0].set_ylabel("y, mm")
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="viridis_r"), ax=axes.ravel().tolist(),
                 label="mean best distance, mm")
    fig.suptitle("Targets from above (the arm's base +). Dot: every trial reached; cross: "
                 "not every; grey: nothing sensed", fontsize=9)
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths
