"""Table I with the placement as the unit (sim/experiments/stats.py), on rows whose answers
are known by hand: the signed-rank test's exact p, Holm's step-down, the two one-sided
tests of equivalence, the smallest difference a design detects."""

from __future__ import annotations

import math

import pytest
from scipy import stats as scipy_stats

from sim.experiments.stats import (
    at_placements,
    at_the_placement,
    by_placement,
    detectable_mm,
    equivalence_p,
    holm,
    paired,
    pairs_of,
)


def row(strategy: str, placement: int, seed: int, best: float, scenario: str = "s") -> dict:
    return {"strategy": strategy, "seed": seed, "best_distance_mm": best,
            "placement": placement, "scenario": scenario, "settings": [], "failure": "",
            "index": 0}


def near_duplicates(placements: int, seeds: int) -> list[dict]:
    """Proportional 0.5 mm closer than none at every placement but the last, 1.0 mm
    farther there; a placement's seeds differ by 0.01 mm of sensor noise."""
    rows = []
    for p in range(placements):
        shift = -0.5 if p < placements - 1 else 1.0
        for k in range(seeds):
            base = 10.0 + p + 0.01 * k
            rows += [row("off", p, k, base), row("proportional", p, k, base + shift)]
    return rows


def test_each_placement_is_one_difference_the_mean_over_its_seeds():
    rows = [row("off", 0, 0, 4.0), row("proportional", 0, 0, 3.0),
            row("off", 0, 1, 6.0), row("proportional", 0, 1, 4.0),
            row("off", 1, 0, 2.0), row("proportional", 1, 0, 2.5),
            row("off", 1, 1, 2.0), row("proportional", 2, 1, 9.0)]  # no pair
    assert by_placement(rows, "best_distance_mm", "off", "proportional") == [-1.5, 0.5]


def test_the_signed_rank_p_is_the_exact_one_and_the_interval_students():
    found = at_placements([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert found.p == pytest.approx(2 / 64)  # all six of one sign: 2 of the 2^6 signings
    half = scipy_stats.t.ppf(0.975, 5) * math.sqrt(3.5) / math.sqrt(6)
    assert found.ci == pytest.approx((3.5 - half, 3.5 + half))
    assert found.dz == pytest.approx(3.5 / math.sqrt(3.5))
    assert math.isnan(at_placements([0.0, 0.0]).p) and at_placements([]) is None


def test_near_duplicate_trials_do_not_count_as_evidence():
    """Ten seeds of seven placements: over trials the paired t-test finds the 0.29 mm
    difference at p < 1e-4; over the placements, where one of seven goes the other way, the
    signed-rank test does not."""
    rows = near_duplicates(7, 10)
    trials = paired(*pairs_of(rows, "best_distance_mm", "off", "proportional"))
    placements = at_placements(by_placement(rows, "best_distance_mm", "off", "proportional"))
    assert trials.p < 1e-4 and trials.difference.n == 70
    assert placements.n == 7 and placements.mean == pytest.approx(-1.5 / 7 + 0.0, abs=0.1)
    assert placements.p == pytest.approx(float(scipy_stats.wilcoxon(
        [-0.5] * 6 + [1.0]).pvalue)) and placements.p > 0.05


def test_holm_steps_down_and_leaves_out_what_was_not_tested():
    # sorted 0.01, 0.03, 0.04: x3 = 0.03, x2 = 0.06, x1 = 0.04 raised to 0.06
    assert holm([0.01, 0.04, math.nan, 0.03]) == pytest.approx([0.03, 0.06, math.nan, 0.06],
                                                               nan_ok=True)
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_equivalence_is_the_larger_of_two_one_sided_t_tests():
    d = [0.1, -0.2, 0.05, 0.15, -0.1]
    n, mean, sd = len(d), sum(d) / len(d), float(scipy_stats.tstd(d))
    se = sd / math.sqrt(n)
    lower = scipy_stats.t.sf((mean + 0.5) / se, n - 1)  # mean > -0.5
    upper = scipy_stats.t.cdf((mean - 0.5) / se, n - 1)  # mean < +0.5
    assert equivalence_p(d, 0.5) == pytest.approx(max(lower, upper))
    assert equivalence_p(d, 0.5) < 0.01 < 0.05 < equivalence_p(d, 0.05)
    assert math.isnan(equivalence_p([0.1], 0.5))


def power(dz: float, n: int) -> float:
    """The two-sided paired t-test's power at alpha 0.05, from the noncentral t."""
    critical = scipy_stats.t.ppf(0.975, n - 1)
    nc = dz * math.sqrt(n)
    return float(scipy_stats.nct.sf(critical, n - 1, nc) + scipy_stats.nct.cdf(-critical, n - 1,
                                                                             nc))


def test_the_smallest_detectable_difference_has_power_080():
    """30 placements detect about half an SD (G*Power: 34 pairs for d_z 0.5 at 80%)."""
    for n, sd in ((30, 1.0), (34, 2.0), (7, 1.5)):
        found = detectable_mm(n, sd)
        assert power(found / sd, n) == pytest.approx(0.8, abs=1e-4)
    assert detectable_mm(30, 1.0) == pytest.approx(0.53, abs=0.005)
    assert power(0.5, 34) > 0.8 > power(0.5, 33)


def test_the_table_corrects_every_test_of_the_report_as_one_family():
    """Three pairs of strategies on seven placements: three signed-rank tests and three of
    equivalence within 1 mm, corrected together."""
    rows = near_duplicates(7, 2)
    rows += [row("constant", r["placement"], r["seed"], r["best_distance_mm"] + 2.0)
             for r in near_duplicates(7, 2) if r["strategy"] == "off"]
    lines, tested = at_the_placement(rows, lambda scenario, placement: "reachable", 1.0)
    assert tested == 6
    table = [line for line in lines if line.startswith("| reachable")]
    differences = [[2.0] * 7, [-0.5] * 6 + [1.0], [-2.5] * 6 + [-1.0]]  # off-c, off-p, c-p
    assert at_placements(differences[0]).p == pytest.approx(2 / 2 ** 7)
    corrected = holm([at_placements(d).p for d in differences]
                     + [equivalence_p(d, 1.0) for d in differences])
    for k, line in enumerate(table):
        assert f"| {corrected[k]:.2g} | " in line
        assert f"({corrected[3 + k]:.2g}) |" in line
    assert "across the 6 tests of this table" in "\n".join(lines)
