"""The figures of an experiment's report, and of one traced cell after the paper's figures of
a trial (matplotlib, PNG; docs/experiments.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.experiments.stats import (
    CLAIMS,
    GROUPS,
    METRICS,
    PAPER_TABLE_I,
    STRATEGIES,
    Grouping,
    Labels,
    claims_at_placements,
    pairing,
    sweep_points,
    values,
)
from sim.experiments.trace import Trace
from sim.scenarios import load_scenario

FIGURES = ("strategies", "placements")
"""A report's figures, and with more than one sweep point or variant `sensitivity` (`draw`)."""
TRACE_FIGURES = ("exploration", "sections", "reaching", "observation")
"""One traced cell's figures (sim.experiments.trace, `draw_trace`)."""
STYLES = ("-", "--", ":")
"""One line style per section, proximal first."""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw(rows: list[dict], group_of: Grouping, folder: Path, named: Labels | None = None
         ) -> list[Path]:
    """The figures of `rows` in `folder` (`named`: the sweep points' names); their
    paths.

    - `strategies.png`: each trial's best distance in the reaching, per strategy, reachable
      and not reachable targets apart as in Table I (those no sensor sees left out); a
      trial's strategies joined by a line (the pairs the differences are taken over).
    - `placements.png`: the targets seen from above, a panel per scenario and strategy,
      each placement coloured by its mean best distance, a dot where every trial reached
      it, a cross where not, grey where no sensor can see it; the arm's base at the centre.
    - `sensitivity.png`, with more than one sweep point or variant: each of the paper's
      conclusions (stats.CLAIMS) as the paired difference on reachable targets, with its
      95% interval, setting by setting; the paper's value dashed.
    """
    import matplotlib

    plt = _pyplot()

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
                    if not best or group_of(scenario, index) is None:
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
                 "not every; grey: no sensor can see it", fontsize=9)
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    if len(sweep_points(done)) > 1:
        paths.append(_draw_sensitivity(plt, done, group_of, folder / "sensitivity.png", named))
    return paths


def _draw_sensitivity(plt, rows: list[dict], group_of: Grouping, path: Path,
                      named: Labels | None) -> Path:
    found = claims_at_placements(rows, group_of, named)
    labels = list(found)
    fig, axes = plt.subplots(1, len(CLAIMS), sharey=True, figsize=(
        3.2 * len(CLAIMS) + 0.07 * max(len(label) for label in labels),
        1.6 + 0.35 * len(labels)))
    for ax, claim in zip(axes, CLAIMS, strict=True):
        for y, label in enumerate(labels):
            if (d := found[label][claim]) is None:
                continue
            (low, high), mean = d.ci, d.mean
            ax.errorbar([mean], [y], xerr=[[mean - low], [high - mean]] if d.n > 1
                        else None, fmt="o", color="k" if y == 0 else "tab:blue", capsize=3)
        ax.axvline(0.0, color="0.5", lw=0.8)
        if claim.metric == "best_distance_mm":
            ax.axvline(PAPER_TABLE_I[(claim.a, claim.b)][True][0], color="tab:red", ls="--",
                       lw=1, label="paper")
            ax.legend(fontsize=7, loc="lower right")
        ax.set_title(f"{claim.a} vs {claim.b}\n{claim.words.lower()}", fontsize=8)
        ax.set_xlabel(f"B minus A: {METRICS[claim.metric]}", fontsize=7)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(labels)), labels, fontsize=7)
    axes[0].invert_yaxis()
    fig.suptitle("The paper's conclusions on reachable targets, setting by setting (mean "
                 "and 95% t interval over the placements of their mean paired difference)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the settings' long labels
    plt.close(fig)
    return path


def draw_trace(traces: list[Trace], folder: Path) -> list[Path]:
    """The figures of one cell's traces (a strategy each) in `folder`; their paths.

    - `exploration.png`: the tip's circumnutation orbit seen from above, and the targets.
    - `sections.png`: each section's bending angle and curvature over the episode.
    - `reaching.png`: the gap to the target, the tip's speed, each section's curvature and
      the arm's bending angle over the reaching, the strategies overlaid.
    - `observation.png`: the closest point each reading implies against the true one.
    """
    plt = _pyplot()
    paths = [folder / f"{name}.png" for name in TRACE_FIGURES]
    first = traces[0]
    spec = first.spec
    cell = f"{spec.scenario} placement {spec.placement}, seed {spec.seed}, {spec.physics}"

    fig, ax = plt.subplots(figsize=(5.6, 5.2))
    explored = first.tip_mm[: first.reach_tick]
    orbit = ax.scatter(explored[:, 0], explored[:, 1], c=first.t_s[: first.reach_tick], s=3,
                       cmap="viridis")
    for target in first.targets:
        x, y, _ = target.center_mm
        ax.add_patch(plt.Circle((x, y), target.radius_mm, fill=False, color="tab:red"))
    ax.scatter(0, 0, s=40, c="k", marker="+")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x, mm")
    ax.set_ylabel("y, mm")
    ax.grid(alpha=0.3)
    fig.colorbar(orbit, ax=ax, label="time, s")
    ax.set_title(f"Circumnutation: the tip from above; targets red\n({cell})", fontsize=9)
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
    angle, curvature = first.sections()
    for j in range(angle.shape[1]):
        top.plot(first.t_s, np.degrees(angle[:, j]), STYLES[j % 3], label=f"section {j + 1}")
        bottom.plot(first.t_s, curvature[:, j] * 1e3, STYLES[j % 3])
    for ax in (top, bottom):
        ax.axvline(first.reach_tick * first.cfg.sim.tick_s, color="0.5", lw=0.8)
        ax.grid(alpha=0.3)
    top.set_ylabel("bending angle, deg")
    bottom.set_ylabel("curvature, 1/m")
    bottom.set_xlabel("time, s (grey: the reaching begins)")
    top.legend(fontsize=8)
    top.set_title(f"Each section's bend, {spec.strategy} ({cell})", fontsize=9)
    fig.tight_layout()
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for colour, trace in zip(("tab:blue", "tab:orange", "tab:green"), traces, strict=False):
        reach = slice(trace.reach_tick, None)
        t = trace.t_s[reach] - trace.reach_tick * trace.cfg.sim.tick_s
        axes[0].plot(t, trace.distance_mm[reach], color=colour, label=trace.spec.strategy)
        axes[1].plot(t, trace.tip_speed_mm_per_s()[reach], color=colour)
        for j, column in enumerate(trace.sections()[1][reach].T):
            axes[2].plot(t, column * 1e3, STYLES[j % 3], color=colour)
        axes[3].plot(t, np.degrees(trace.arm_bend_rad()[reach]), color=colour)
    for ax, label in zip(axes, ("gap to the target, mm", "tip speed, mm/s",
                                "curvature, 1/m (sections\n1-3: solid, dashed, dotted)",
                                "arm bending angle, deg"), strict=True):
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time since the reaching began, s")
    axes[0].set_title(f"The reaching, strategy against strategy ({cell})", fontsize=9)
    fig.tight_layout()
    fig.savefig(paths[2], dpi=110)
    plt.close(fig)

    fig, (ax, ranges) = plt.subplots(1, 2, figsize=(10.5, 5.0))
    origins, sensed, true = first.observations()
    for a, b in zip(sensed, true, strict=True):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="0.8", lw=0.5, zorder=1)
    ax.scatter(sensed[:, 0], sensed[:, 1], s=5, label="sensed (on the axis)", zorder=2)
    ax.scatter(true[:, 0], true[:, 1], s=5, label="true", zorder=3)
    for target in first.targets:
        x, y, _ = target.center_mm
        ax.add_patch(plt.Circle((x, y), target.radius_mm, fill=False, color="tab:red"))
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x, mm")
    ax.set_ylabel("y, mm")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    apart = np.linalg.norm(sensed - true, axis=1)
    ax.set_title(f"Closest point, from above: apart by {np.median(apart):.1f} mm (median)"
                 if len(apart) else "No reading saw a target", fontsize=9)
    sensed_mm = np.linalg.norm(sensed - origins, axis=1)
    true_mm = np.linalg.norm(true - origins, axis=1)
    ranges.scatter(true_mm, sensed_mm, s=5)
    top = max([*sensed_mm, *true_mm, 1.0])
    ranges.plot([0, top], [0, top], color="0.5", lw=0.8)
    ranges.set_xlabel("true distance from the sensor to the target, mm")
    ranges.set_ylabel("range sensed, mm")
    ranges.grid(alpha=0.3)
    ranges.set_title(f"{len(sensed)} readings: sensed range against the true one", fontsize=9)
    fig.suptitle(f"What the readings tell of the target ({cell})", fontsize=9)
    fig.tight_layout()
    fig.savefig(paths[3], dpi=110)
    plt.close(fig)
    return paths
