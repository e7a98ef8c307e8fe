"""The statistics of an experiment's trials, and its report beside the paper's Table I.

Per cell and per group of targets (reachable or not, as Table I clusters them, among the
targets a sensor can see: with none seen the arm never reaches, whatever its strategy): mean,
standard deviation and a 95% confidence interval (Student's t). Between strategies, as
Table I compares them, "A vs B" is B's value minus A's (negative: B comes closer), paired
over trials: the same sweep point, scenario, placement and seed; with a paired t-test
(SciPy's `ttest_rel`) and its two-sided p-value.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from scipy import stats as scipy_stats

STRATEGIES = ("off", "constant", "proportional")
PAIRS = (("off", "constant"), ("off", "proportional"), ("constant", "proportional"))
PAPER_TABLE_I = {
    ("off", "constant"): {False: (-0.11, 1.37), True: (2.77, 0.57)},
    ("off", "proportional"): {False: (-0.67, 0.81), True: (-0.53, 0.49)},
    ("constant", "proportional"): {False: (-0.56, 0.58), True: (-3.31, 0.32)},
}
"""The paper's Table I: mean ± deviation of the second strategy's best distance minus the
first's, mm, for targets not reachable (False) and reachable (True)."""
METRICS = {
    "best_distance_mm": "best distance in the reaching (mm; the paper's)",
    "final_distance_mm": "final distance (mm)",
    "reach_time_s": "time to contact (s)",
    "tip_sd_mm": "tip RMS about its mean, last 1 s (mm)",
    "distance_sd_mm": "distance SD, last 1 s (mm)",
    "tip_speed_mm_per_s": "tip speed, last 1 s (mm/s)",
}
STABILITY = ("tip_sd_mm", "distance_sd_mm", "tip_speed_mm_per_s")
"""The steadiness the paper credits to proportional pulling, tested pair by pair too."""
CONFIDENCE = 0.95
SIGNIFICANT = 0.05


@dataclass(frozen=True)
class Claim:
    """One of the paper's conclusions on reachable targets: B's `metric` minus A's has
    the sign `sign`."""

    a: str
    b: str
    metric: str
    sign: float
    words: str


CLAIMS = (Claim("off", "constant", "best_distance_mm", +1.0,
                "Constant resistance comes farther than none"),
          Claim("constant", "proportional", "best_distance_mm", -1.0,
                "Proportional resistance comes closer than constant"),
          Claim("off", "proportional", "best_distance_mm", -1.0,
                "Proportional resistance comes closer than none"),
          Claim("off", "proportional", "tip_speed_mm_per_s", -1.0,
                "Proportional resistance holds the tip steadier than none"))
"""Table I's signs (its reachable row), and the steadiness the paper credits to
proportional pulling (IV.D)."""


@dataclass(frozen=True)
class Summary:
    n: int
    mean: float
    sd: float
    ci: tuple[float, float]

    def __str__(self) -> str:
        low, high = self.ci
        return f"{self.mean:.2f} ± {self.sd:.2f} [{low:.2f}, {high:.2f}] (n {self.n})"


@dataclass(frozen=True)
class Paired:
    difference: Summary
    p: float
    """Two-sided p-value of the paired t-test; nan with fewer than two pairs or none
    differing."""

    def __str__(self) -> str:
        return f"{self.difference}, p {self.p:.3g}"


def summary(values: Sequence[float]) -> Summary | None:
    """Mean, SD and the 95% t interval of `values`; None when there are none."""
    n = len(values)
    if n == 0:
        return None
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if n > 1 else 0.0
    half = scipy_stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * sd / math.sqrt(n) if n > 1 \
        else math.nan
    return Summary(n, mean, sd, (mean - half, mean + half))


def paired(first: Sequence[float], second: Sequence[float]) -> Paired | None:
    """`second` minus `first`, paired in order, with the paired t-test's p-value."""
    differences = [b - a for a, b in zip(first, second, strict=True)]
    s = summary(differences)
    if s is None:
        return None
    p = math.nan
    if len(differences) > 1 and any(differences):
        p = float(scipy_stats.ttest_rel(second, first).pvalue)
    return Paired(s, p)


def pairing(row: dict) -> tuple:
    """What pairs two strategies' trials: the sweep point, scenario, placement and seed."""
    return (tuple(row["settings"]), row["scenario"], row["placement"], row["seed"])


def pairs_of(rows: Iterable[dict], metric: str, a: str, b: str) -> tuple[list[float], list[float]]:
    """The values of `metric` of strategies `a` and `b` on the same trials, in order."""
    of = {s: {pairing(r): r[metric] for r in rows if r["strategy"] == s and not r["failure"]}
          for s in (a, b)}
    common = sorted(k for k in of[a].keys() & of[b].keys()
                    if of[a][k] is not None and of[b][k] is not None)
    return [of[a][k] for k in common], [of[b][k] for k in common]


def values(rows: Iterable[dict], metric: str) -> list[float]:
    return [r[metric] for r in rows if not r["failure"] and r[metric] is not None]


GROUPS = ("not reachable", "reachable")
Grouping = Callable[[str, int], str | None]
"""A placement's group of GROUPS by (scenario, placement index); None: not observable."""


def sweep_points(rows: Iterable[dict]) -> list[tuple[str, ...]]:
    """The settings of the rows' sweep points, in the protocol's order."""
    first: dict[tuple[str, ...], int] = {}
    for r in rows:
        point = tuple(r["settings"])
        first[point] = min(first.get(point, r["index"]), r["index"])
    return sorted(first, key=first.__getitem__)


def point_labels(points: Sequence[tuple[str, ...]]) -> list[str]:
    """Each point by the settings not common to all ("defaults" where none)."""
    common = set.intersection(*(set(p) for p in points)) if points else set()
    return [", ".join(s for s in p if s not in common) or "defaults" for p in points]


def claim_differences(rows: list[dict], group_of: Grouping
                      ) -> dict[str, dict[Claim, Paired | None]]:
    """Each claim's paired difference on reachable targets, by sweep point's label, in the
    protocol's order."""
    points = sweep_points(rows)
    reachable = [r for r in rows if group_of(r["scenario"], r["placement"]) == "reachable"]
    return {label: {c: paired(*pairs_of([r for r in reachable if tuple(r["settings"]) == point],
                                        c.metric, c.a, c.b)) for c in CLAIMS}
            for point, label in zip(points, point_labels(points), strict=True)}


def sensitivity(rows: list[dict], group_of: Grouping) -> list[str]:
    """How the paper's conclusions (CLAIMS) move over the sweep points, on reachable
    targets: each difference per point, and at how many points each conclusion holds."""
    found = claim_differences(rows, group_of)
    if len(found) < 2:
        return []
    lines = ["## Sensitivity: the paper's conclusions, setting by setting", "",
             "On reachable targets, \"A vs B\" as in Table I (mean [95% interval], p); the "
             "paper's value beside the heading.", "",
             "| settings | " + " | ".join(
                 f"{c.a} vs {c.b}" + (f" ({PAPER_TABLE_I[(c.a, c.b)][True][0]:+.2f})"
                                      if c.metric == "best_distance_mm"
                                      else f", {METRICS[c.metric]}")
                 for c in CLAIMS) + " |", "|---" * (1 + len(CLAIMS)) + "|"]
    for label, at in found.items():
        lines.append(f"| {label} | " + " | ".join(
            "-" if d is None else f"{d.difference.mean:+.2f} [{d.difference.ci[0]:+.2f}, "
            f"{d.difference.ci[1]:+.2f}], p {d.p:.2g} (n {d.difference.n})"
            for d in at.values()) + " |")
    lines += ["", "Which conclusions survive (the paper's sign; significant: p < "
              f"{SIGNIFICANT}):", ""]
    for claim in CLAIMS:
        tested = {label: at[claim] for label, at in found.items() if at[claim] is not None}
        holds = [label for label, d in tested.items() if d.difference.mean * claim.sign > 0]
        strong = [label for label in holds if tested[label].p < SIGNIFICANT]
        against = [label for label, d in tested.items()
                   if d.difference.mean * claim.sign < 0 and d.p < SIGNIFICANT]
        lines.append(f"- {claim.words}: the paper's sign at {len(holds)} of {len(tested)} "
                     f"settings, significantly at {len(strong)}"
                     + (f" ({'; '.join(strong)})" if strong else "")
                     + (f"; significantly the other way at {'; '.join(against)}"
                        if against else "") + ".")
    return [*lines, ""]


def report(name: str, rows: list[dict], group_of: Grouping) -> str:
    """The markdown report of an experiment's rows (sim.experiments.runner)."""
    failed = [r for r in rows if r["failure"]]
    points = sweep_points(rows)
    lines = [f"# Experiment `{name}`", "",
             f"{len(rows)} trials, {len(failed)} failed; strategies "
             f"{', '.join(s for s in STRATEGIES if any(r['strategy'] == s for r in rows))}; "
             f"{len({(r['scenario'], r['placement']) for r in rows})} placements; seeds "
             f"{min(r['seed'] for r in rows)}-{max(r['seed'] for r in rows)}; physics "
             f"{', '.join(sorted({r['physics'] for r in rows}))}.", "",
             "Values: mean ± standard deviation [95% confidence interval] (n). \"A vs B\": "
             "B's value minus A's, paired over trials (the same placement and seed), "
             "negative where B comes closer; p: paired t-test, two-sided.", ""]
    lines += sensitivity(rows, group_of)
    for point in points:
        at = [r for r in rows if tuple(r["settings"]) == point]
        if len(points) > 1 or point:
            lines += [f"## Settings: {', '.join(point) or 'defaults'}", ""]
        groups = {g: [r for r in at if group_of(r["scenario"], r["placement"]) == g]
                  for g in GROUPS}
        unseen = {(r["scenario"], r["placement"]) for r in at
                  if group_of(r["scenario"], r["placement"]) is None}
        lines += ["### Table I: best distance in the reaching, strategy against strategy", "",
                  "| target | " + " | ".join(f"{a} vs {b}" for a, b in PAIRS) + " |",
                  "|---" * (1 + len(PAIRS)) + "|"]
        for group_name, group in groups.items():
            cells = [paired(*pairs_of(group, "best_distance_mm", a, b)) for a, b in PAIRS]
            lines.append(f"| {group_name} (here) | "
                         + " | ".join(str(c) if c else "-" for c in cells) + " |")
        for group_name in GROUPS:
            lines.append(f"| {group_name} (paper) | " + " | ".join(
                "{:+.2f} ± {:.2f}".format(*PAPER_TABLE_I[p][group_name == "reachable"])
                for p in PAIRS) + " |")
        if unseen:
            lines += ["", f"Left out: {len(unseen)} placements no sensor sees from any "
                      "configuration (the exploration finds nothing, no strategy is used)."]
        lines += ["", "### Stability, strategy against strategy", "",
                  "| target | measure | " + " | ".join(f"{a} vs {b}" for a, b in PAIRS) + " |",
                  "|---" * (2 + len(PAIRS)) + "|"]
        for group_name, group in groups.items():
            for metric in STABILITY:
                cells = [paired(*pairs_of(group, metric, a, b)) for a, b in PAIRS]
                lines.append(f"| {group_name} | {METRICS[metric]} | "
                             + " | ".join(str(c) if c else "-" for c in cells) + " |")
        lines += ["", "### Each strategy", "",
                  "| target | strategy | reached | " + " | ".join(METRICS.values()) + " |",
                  "|---" * (3 + len(METRICS)) + "|"]
        for group_name, group in groups.items():
            for strategy in STRATEGIES:
                mine = [r for r in group if r["strategy"] == strategy]
                if not mine:
                    continue
                reached = sum(r["reached"] for r in mine if not r["failure"])
                cells = [summary(values(mine, m)) for m in METRICS]
                lines.append(f"| {group_name} | {strategy} | {reached}/{len(mine)} | "
                             + " | ".join(str(c) if c else "-" for c in cells) + " |")
        lines += ["", "### Each cell: best distance in the reaching (mm)", "",
                  "| scenario | placement | target | "
                  + " | ".join(STRATEGIES) + " |", "|---" * (3 + len(STRATEGIES)) + "|"]
        for scenario, placement in sorted({(r["scenario"], r["placement"]) for r in at}):
            cell = [r for r in at if (r["scenario"], r["placement"]) == (scenario, placement)]
            cells = [summary(values([r for r in cell if r["strategy"] == s],
                                    "best_distance_mm")) for s in STRATEGIES]
            lines.append(f"| {scenario} | {placement} | "
                         f"{group_of(scenario, placement) or 'not observable'} | "
                         + " | ".join(f"{c.mean:.2f} ± {c.sd:.2f}" if c else "-"
                                      for c in cells) + " |")
        lines.append("")
    if failed:
        lines += ["## Failed trials", "", "| trial | why |", "|---|---|"]
        lines += [f"| {r['index']} | {r['failure'][:200]} |" for r in failed]
    return "\n".join(lines) + "\n"
