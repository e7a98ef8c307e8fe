"""The statistics of an experiment's trials, and its report beside the paper's Table I: per
cell and group of targets, between strategies paired over trials, and at the placement, the
independent unit (docs/experiments.md, Table I at the placement)."""

from __future__ import annotations

import datetime
import math
import statistics
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as scipy_stats
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestPower
from statsmodels.stats.weightstats import ttost_paired

from tendril import software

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
PUSHED = {
    "settling_s": "settling after the push (s)",
    "disturbed_rms_mm": "tip RMS from its end after the push (mm)",
}
"""Stability apart from reaching, where the trials' tips were pushed (`mujoco.impulse_tick`)."""


def measures(rows: list[dict]) -> tuple[dict[str, str], tuple[str, ...]]:
    """(METRICS, STABILITY), with PUSHED in both where a trial of `rows` was pushed."""
    if any(r.get(m) is not None for r in rows for m in PUSHED):
        return {**METRICS, **PUSHED}, (*STABILITY, *PUSHED)
    return METRICS, STABILITY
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
    """`second` minus `first`, paired in order, with the paired t-test's p-value (SciPy's
    `ttest_rel`, two-sided). Between strategies, as Table I compares them, "A vs B" is B's
    value minus A's (negative: B comes closer), paired over trials (`pairing`)."""
    differences = [b - a for a, b in zip(first, second, strict=True)]
    s = summary(differences)
    if s is None:
        return None
    p = math.nan
    if len(differences) > 1 and any(differences):
        p = float(scipy_stats.ttest_rel(second, first).pvalue)
    return Paired(s, p)


Shares = dict[tuple[str, ...], tuple[tuple[str, ...], tuple[str, ...]]]
"""A point's settings -> (the settings of the point it takes trials from, of which
strategies): sim.experiments.protocol.Protocol.shares."""


def shared(rows: list[dict], shares: Shares) -> list[dict]:
    """`rows` with, at each sweep point of `shares` (a variant's `strategies`: its settings
    reach only those it runs), the trials of the strategies it does not run taken from the
    point `shares` names, marked `shared_from` with that point's settings."""
    more = []
    for point, (source, strategies) in shares.items():
        more += [{**r, "settings": list(point), "shared_from": r["settings"]}
                 for r in rows if tuple(r["settings"]) == source and r["strategy"] in strategies]
    return rows + more


def pairing(row: dict) -> tuple:
    """What pairs two strategies' trials: the sweep point, scenario, placement and seed."""
    return (tuple(row["settings"]), row["scenario"], row["placement"], row["seed"])


def paired_trials(rows: Iterable[dict], metric: str, a: str, b: str
                  ) -> dict[tuple, tuple[float, float]]:
    """`metric` of strategies `a` and `b` on the same trials (`pairing`), by trial, in
    order: the trials both ran without failure and measured."""
    of = {s: {pairing(r): r[metric] for r in rows if r["strategy"] == s and not r["failure"]
              and r.get(metric) is not None} for s in (a, b)}
    return {k: (of[a][k], of[b][k]) for k in sorted(of[a].keys() & of[b].keys())}


def pairs_of(rows: Iterable[dict], metric: str, a: str, b: str) -> tuple[list[float], list[float]]:
    """The values of `metric` of strategies `a` and `b` on the same trials, in order."""
    both = paired_trials(rows, metric, a, b).values()
    return [x for x, _ in both], [y for _, y in both]


@dataclass(frozen=True)
class AtPlacements:
    """B minus A with the placement as the unit: one mean paired difference per placement.

    The trials of one placement differ by sensor noise and jitter alone, so the independent
    unit is the placement: over the placements' mean paired differences, their mean with a
    t interval, d_z and the Wilcoxon signed-rank test (SciPy); the report corrects the
    p-values by Holm's method across it (`holm`, statsmodels) and tests equivalence within
    the protocol's margin (`equivalence_p`: the paper says the strategies come out "the
    same" on targets not reachable). The paper's ± is of unstated kind (SD or SE), so its
    values are set beside, not tested against."""

    n: int
    mean: float
    ci: tuple[float, float]
    dz: float
    """The mean over the SD of the placements' differences; nan when they do not vary."""
    p: float
    """Wilcoxon signed-rank, two-sided, on the placements' differences; nan with fewer than
    two placements, or none differing."""

    def __str__(self) -> str:
        low, high = self.ci
        return (f"{self.mean:+.2f} [{low:+.2f}, {high:+.2f}], d_z {self.dz:+.2f}, "
                f"p {self.p:.2g} (n {self.n})")


def by_placement(rows: Iterable[dict], metric: str, a: str, b: str) -> list[float]:
    """B's `metric` minus A's, one per placement (sweep point, scenario, placement): the
    mean over the seeds both ran there, in order."""
    placements: dict[tuple, list[float]] = {}
    for key, (first, second) in paired_trials(rows, metric, a, b).items():
        placements.setdefault(key[:3], []).append(second - first)
    return [statistics.fmean(d) for d in placements.values()]


def at_placements(differences: Sequence[float]) -> AtPlacements | None:
    """The placements' differences summarised and signed-rank tested; None without any."""
    s = summary(differences)
    if s is None:
        return None
    dz = s.mean / s.sd if s.sd > 0 else math.nan
    p = math.nan
    if len(differences) > 1 and any(differences):
        p = float(scipy_stats.wilcoxon(differences).pvalue)
    return AtPlacements(s.n, s.mean, s.ci, dz, p)


def holm(ps: Sequence[float]) -> list[float]:
    """`ps` corrected by Holm's step-down method as one family; a nan stays nan and is not
    counted in the family."""
    tested = [i for i, p in enumerate(ps) if not math.isnan(p)]
    corrected = [math.nan] * len(ps)
    if tested:
        for i, p in zip(tested, multipletests([ps[i] for i in tested], method="holm")[1],
                        strict=True):
            corrected[i] = float(p)
    return corrected


def equivalence_p(differences: Sequence[float], margin_mm: float) -> float:
    """The larger p of the two one-sided paired t-tests that the placements' mean
    difference lies within +-`margin_mm` (TOST, statsmodels' `ttost_paired`): below 0.05,
    equivalent at that margin; nan with fewer than two placements."""
    if len(differences) < 2:
        return math.nan
    d = np.asarray(differences, float)
    if np.ptp(d) == 0.0:  # no spread: inside the margin or not, surely
        return 0.0 if abs(d[0]) < margin_mm else 1.0
    return float(ttost_paired(d, np.zeros_like(d), -margin_mm, margin_mm)[0])


def detectable_mm(placements: int, sd_mm: float, alpha: float = SIGNIFICANT,
                  power: float = 0.8) -> float:
    """The smallest mean difference over `placements` whose placement-level SD is `sd_mm`
    that a two-sided paired t-test at `alpha` finds with `power` (the signed-rank test
    needs about 5% more placements for the same)."""
    dz = TTestPower().solve_power(nobs=placements, alpha=alpha, power=power,
                                  alternative="two-sided")
    return float(dz) * sd_mm


def values(rows: Iterable[dict], metric: str) -> list[float]:
    return [r[metric] for r in rows if not r["failure"] and r.get(metric) is not None]


GROUPS = ("not reachable", "reachable")
"""As Table I clusters the targets, among those a sensor can see: with none seen the arm
never reaches, whatever its strategy."""
Grouping = Callable[[str, int], str | None]
"""A placement's group of GROUPS by (scenario, placement index); None: not observable."""


def sweep_points(rows: Iterable[dict]) -> list[tuple[str, ...]]:
    """The settings of the rows' sweep points, in the protocol's order (a row `shared`
    from another point is not of its order)."""
    first: dict[tuple[str, ...], int] = {}
    for r in rows:
        if "shared_from" in r:
            continue
        point = tuple(r["settings"])
        first[point] = min(first.get(point, r["index"]), r["index"])
    return sorted(first, key=first.__getitem__)


Labels = dict[tuple[str, ...], str]
"""Names of sweep points by their settings (the protocol's variants' labels)."""


def point_labels(points: Sequence[tuple[str, ...]], named: Labels | None = None) -> list[str]:
    """Each point by its name in `named`, else by the settings not common to all
    ("defaults" where none)."""
    common = set.intersection(*(set(p) for p in points)) if points else set()
    return [(named or {}).get(p) or ", ".join(s for s in p if s not in common) or "defaults"
            for p in points]


def claim_differences(rows: list[dict], group_of: Grouping, named: Labels | None = None
                      ) -> dict[str, dict[Claim, Paired | None]]:
    """Each claim's paired difference on reachable targets, by sweep point's label, in the
    protocol's order."""
    points = sweep_points(rows)
    reachable = [r for r in rows if group_of(r["scenario"], r["placement"]) == "reachable"]
    return {label: {c: paired(*pairs_of([r for r in reachable if tuple(r["settings"]) == point],
                                        c.metric, c.a, c.b)) for c in CLAIMS}
            for point, label in zip(points, point_labels(points, named), strict=True)}


def claims_at_placements(rows: list[dict], group_of: Grouping, named: Labels | None = None
                         ) -> dict[str, dict[Claim, AtPlacements | None]]:
    """Each claim's difference on reachable targets with the placement as the unit, by
    sweep point's label, in the protocol's order."""
    points = sweep_points(rows)
    reachable = [r for r in rows if group_of(r["scenario"], r["placement"]) == "reachable"]
    return {label: {c: at_placements(by_placement(
        [r for r in reachable if tuple(r["settings"]) == point], c.metric, c.a, c.b))
        for c in CLAIMS}
        for point, label in zip(points, point_labels(points, named), strict=True)}


def sensitivity(rows: list[dict], group_of: Grouping, named: Labels | None = None
                ) -> list[str]:
    """How the paper's conclusions (CLAIMS) move over the sweep points, on reachable
    targets: each difference per point, and at how many points each conclusion holds."""
    found = claim_differences(rows, group_of, named)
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


@dataclass(frozen=True)
class Design:
    """What a protocol stated before its run (sim.experiments.protocol), and when."""

    equivalence_mm: float | None = None
    assumed_sd_mm: float | None = None
    predictions: tuple[tuple[str, str], ...] = ()
    placements: dict[str, int] | None = None
    """Placements per group of GROUPS."""
    recorded_at: float | None = None
    """When the run first recorded the protocol (Unix time)."""
    first_result_at: float | None = None
    labels: Labels | None = None
    """The sweep points' names, by their settings."""


def preface(design: Design, tests: int) -> list[str]:
    """The design as stated before the run: its power analysis (for `tests` tests, Holm's
    smallest threshold is 0.05 / tests) and its predictions, with when they were recorded."""
    lines = ["## The design, stated before the run", ""]
    if design.assumed_sd_mm and design.placements:
        sd = design.assumed_sd_mm
        lines.append(f"Power (a paired t-test on the placements' differences, 80%, two-sided; "
                     f"the protocol's assumed SD of a placement's difference, {sd:g} mm): "
                     + "; ".join(f"{n} {g} placements detect {detectable_mm(n, sd):.2f} mm at "
                                 f"alpha 0.05, {detectable_mm(n, sd, SIGNIFICANT / tests):.2f}"
                                 f" mm at 0.05/{tests} (Holm's first step)"
                                 for g, n in design.placements.items() if n > 1) + ".")
        lines.append("")
    if design.predictions:
        when = ", not recorded (a run folder older than the record)"
        if design.recorded_at is not None:
            when = f", recorded {_utc(design.recorded_at)}"
            if design.first_result_at is not None:
                order = "before" if design.recorded_at < design.first_result_at else "AFTER"
                when += f", {order} the first result at {_utc(design.first_result_at)}"
        lines += [f"Predictions, as the protocol wrote them{when}:", ""]
        lines += [f"- {what}: {predicted}" for what, predicted in design.predictions]
        lines.append("")
    return lines if len(lines) > 2 else []


def _utc(t: float) -> str:
    return datetime.datetime.fromtimestamp(t, datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def at_the_placement(rows: list[dict], group_of: Grouping, equivalence_mm: float | None,
                     named: Labels | None = None) -> tuple[list[str], int]:
    """Table I with the placement as the unit: every pair of strategies in every group at
    every sweep point, signed-rank tested, and tested for equivalence within
    +-`equivalence_mm` (the paper finds the strategies the same on targets not reachable;
    a literal alpha would make none and proportional the same everywhere); every p of the
    section corrected by Holm's method as one family. Its lines, and the count of tests in
    the family."""
    points = sweep_points(rows)
    tests = []
    for point, label in zip(points, point_labels(points, named), strict=True):
        at = [r for r in rows if tuple(r["settings"]) == point]
        for group in GROUPS:
            mine = [r for r in at if group_of(r["scenario"], r["placement"]) == group]
            for a, b in PAIRS:
                d = by_placement(mine, "best_distance_mm", a, b)
                same = equivalence_p(d, equivalence_mm) if equivalence_mm else math.nan
                tests.append((label, group, a, b, at_placements(d), same))
    family = [t[4].p if t[4] else math.nan for t in tests] + [t[5] for t in tests]
    corrected = holm(family)
    tested = sum(not math.isnan(p) for p in family)
    equivalence = (f"Equivalence (two one-sided paired t-tests on the placements' differences) "
                   f"within +-{equivalence_mm:g} mm, the protocol's `equivalence_mm`: below "
                   "0.05, the two strategies are the same at that margin." if equivalence_mm
                   else "No equivalence margin stated (the protocol's `equivalence_mm`): no "
                   "equivalence tests.")
    lines = ["## Table I at the placement", "",
             "The independent unit is the placement: its trials differ by sensor noise and "
             "jitter alone. Per placement, the mean of B minus A over its paired trials; "
             "over the placements, their mean [95% t interval], d_z (mean over SD), the "
             "Wilcoxon signed-rank p, two-sided, and Holm's correction across the "
             f"{tested} tests of this table. {equivalence} The paper's ± is of unstated "
             "kind.", "",
             "| " + ("settings | " if len(points) > 1 else "") + "target | A vs B | "
             "B - A at the placement (mm) | p (Holm) | equivalent: p (Holm) | paper |",
             "|---" * (6 + (len(points) > 1)) + "|"]
    for k, (label, group, a, b, found, same) in enumerate(tests):
        if found is None:
            continue
        paper = "{:+.2f} ± {:.2f}".format(*PAPER_TABLE_I[(a, b)][group == "reachable"])
        lines.append("| " + (f"{label} | " if len(points) > 1 else "") + f"{group} | "
                     f"{a} vs {b} | {found} | "
                     + ("-" if math.isnan(found.p) else
                        f"{corrected[k]:.2g}") + " | "
                     + ("-" if math.isnan(same) else
                        f"{same:.2g} ({corrected[len(tests) + k]:.2g})") + f" | {paper} |")
    return [*lines, ""], tested


def report(name: str, rows: list[dict], group_of: Grouping, design: Design = Design()) -> str:
    """The markdown report of an experiment's rows (sim.experiments.runner), with what its
    protocol stated before the run (`design`)."""
    failed = [r for r in rows if r["failure"] and "shared_from" not in r]
    points = sweep_points(rows)
    shown, stability = measures(rows)
    borrowed = sum("shared_from" in r for r in rows)
    lines = [f"# Experiment `{name}`", "",
             f"{len(rows) - borrowed} trials, {len(failed)} failed"
             + (f" ({borrowed} rows more shared: a variant running only some strategies "
                "takes the others' trials from another, its `others_from`)" if borrowed else "")
             + "; strategies "
             f"{', '.join(s for s in STRATEGIES if any(r['strategy'] == s for r in rows))}; "
             f"{len({(r['scenario'], r['placement']) for r in rows})} placements; seeds "
             f"{min(r['seed'] for r in rows)}-{max(r['seed'] for r in rows)}; physics "
             f"{', '.join(sorted({r['physics'] for r in rows}))}.", "",
             "Values: mean ± standard deviation [95% confidence interval] (n). \"A vs B\": "
             "B's value minus A's, paired over trials (the same placement and seed), "
             "negative where B comes closer; p: paired t-test, two-sided.", "",
             f"Software of the machine that wrote this report: {software.line()} (each "
             "trial's summary.json, in its worker's folder, names its own).", ""]
    placement_table, tested = at_the_placement(rows, group_of, design.equivalence_mm,
                                               design.labels)
    lines += preface(design, tested)
    lines += placement_table if tested else []  # one strategy: no pair to test
    lines += sensitivity(rows, group_of, design.labels)
    for point in points:
        at = [r for r in rows if tuple(r["settings"]) == point]
        if len(points) > 1 or point:
            named = (design.labels or {}).get(point)
            lines += [f"## Settings: {named + ' (' if named else ''}"
                      f"{', '.join(point) or 'defaults'}{')' if named else ''}", ""]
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
            for metric in stability:
                cells = [paired(*pairs_of(group, metric, a, b)) for a, b in PAIRS]
                lines.append(f"| {group_name} | {shown[metric]} | "
                             + " | ".join(str(c) if c else "-" for c in cells) + " |")
        lines += ["", "### Each strategy", "",
                  "| target | strategy | reached | " + " | ".join(shown.values()) + " |",
                  "|---" * (3 + len(shown)) + "|"]
        for group_name, group in groups.items():
            for strategy in STRATEGIES:
                mine = [r for r in group if r["strategy"] == strategy]
                if not mine:
                    continue
                reached = sum(r["reached"] for r in mine if not r["failure"])
                cells = [summary(values(mine, m)) for m in shown]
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
