"""`python -m sim.sweep`: its placements, the strategy's workspace that tags them, and the
report and map it draws from its rows (the episodes themselves are `launch.py --sim` runs,
tested in tests/test_episode.py)."""

import csv
import math
import subprocess
import sys

import numpy as np
import pytest

from agents.bend import agonist_pulls, bend_vector
from agents.resist import antagonist_pulls, resisted_pulls
from sim.scenarios import load_scenario
from sim.sweep import FIELDS, SweepPlacement, docs_stem, placements, report
from sim.sweep import main as sweep_main
from sim.workspace import sample
from tendril import config, kinematics
from tests.conftest import ROOT

CFG = config.load()
ROBOT = CFG.robot


def test_placements_go_round_the_arm_at_each_distance_height_and_size():
    sweep = placements(4, [100.0, 160.0], distances_mm=[70.0], heights_mm=[220.0, 260.0])
    assert len(sweep) == 4 * 2 * 2 and len({p.name for p in sweep}) == len(sweep)
    p = next(p for p in sweep if p.diameter_mm == 160.0 and p.azimuth_deg == 90.0)
    assert p.name == "d160-az090.0-s070-z220"
    x, y, z = p.target.center_mm
    assert (x, y, z) == pytest.approx((0.0, 150.0, 220.0), abs=0.05)  # 70 mm + the radius
    assert p.target.radius_mm == 80.0


def test_the_resisted_rest_is_the_fixed_point_and_bends_less():
    """The goal the arm rests at under proportional resistance: agonist plus the antagonists
    that its own pulls call for, within the motors' range; its bend shorter than the
    agonists' alone. Without resistance it is the agonists' pulls."""
    bend = agonist_pulls(math.radians(40), 10.0, ROBOT)
    limit = CFG.motors.max_pull_mm
    assert resisted_pulls(bend, "off", 0.0, ROBOT, limit) == pytest.approx(bend)
    rest = resisted_pulls(bend, "proportional", 0.0, ROBOT, limit)
    again = np.clip(bend + antagonist_pulls(bend, rest, "proportional", 0.0, ROBOT), 0, limit)
    assert rest == pytest.approx(again, abs=1e-9)
    length = ROBOT.section_length_mm
    bent = [np.hypot(*bend_vector(length - kinematics.segment_lengths(p, ROBOT)[0],
                                  ROBOT.route_angle_rad)) for p in (bend, rest)]
    assert bent[1] < bent[0] * 0.95


def test_proportional_resistance_reaches_less_far_than_none():
    """The workspace under proportional resistance lies within the unresisted one: a
    target 130 mm out at 220 mm, between routes, is in reach only without resistance."""
    far = SweepPlacement("far", 100.0, 60.0, 130.0, 220.0).target
    near = SweepPlacement("near", 100.0, 60.0, 70.0, 220.0).target
    free = sample(CFG, directions=36, amplitudes=15)
    resisted = sample(CFG, directions=36, amplitudes=15, strategy="proportional")
    assert free.tags((far,), CFG).reachable and not resisted.tags((far,), CFG).reachable
    assert free.tags((near,), CFG).reachable and resisted.tags((near,), CFG).reachable
    reach_mm = [np.linalg.norm(w.body_points[:, -1, :2], axis=-1).max() for w in (free, resisted)]
    assert reach_mm[1] < reach_mm[0] - 10.0


def test_the_report_and_the_map_are_drawn_from_the_rows(tmp_path):
    """--report-only on a sweep.csv: the fraction is of the placements the strategy can
    reach and observe, each failure among them listed, and the map a PNG."""
    rows = [
        {"name": "a", "reachable": True, "strategy_reachable": True, "reached": True,
         "final_distance_mm": 1.0},
        {"name": "b", "reachable": True, "strategy_reachable": True, "reached": False,
         "final_distance_mm": 7.5},
        {"name": "c", "reachable": True, "strategy_reachable": False, "reached": False,
         "final_distance_mm": 12.0},
        {"name": "d", "reachable": False, "strategy_reachable": False, "reached": None,
         "final_distance_mm": None},
    ]
    with (tmp_path / "sweep.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        for i, row in enumerate(rows):
            writer.writerow({"diameter_mm": 100.0, "azimuth_deg": 90.0 * i,
                             "surface_distance_mm": 100.0, "height_mm": 220.0,
                             "observable": True, "strategy": "proportional",
                             "best_sensed_mm": 9.0 if row["reached"] is not None else "",
                             "ticks": 1900 if row["reached"] is not None else "",
                             **{k: "" if v is None else v for k, v in row.items()}})
    run = subprocess.run([sys.executable, "-m", "sim.sweep", "--report-only", "--out",
                          str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    text = (tmp_path / "sweep.md").read_text()
    assert "Reached 1 of 2 placements reachable with proportional and observable (50%)" in text
    assert "Of the 1 run that only the unresisted arm can reach, 0 reached" in text
    assert "| b | 7.5 mm | 9.0 mm |" in text and "| c |" not in text
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_only_without_a_sweep_is_a_clear_error(tmp_path):
    run = subprocess.run([sys.executable, "-m", "sim.sweep", "--report-only", "--out",
                          str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "give its folder with --out (it holds sweep.csv)" in run.stderr


def test_help():
    run = subprocess.run([sys.executable, "-m", "sim.sweep", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "--reachable-only" in run.stdout


ROWS = [{"name": "a", "diameter_mm": 100.0, "reachable": True, "strategy_reachable": True,
         "observable": True, "strategy": "proportional", "reached": True,
         "final_distance_mm": 1.0, "best_sensed_mm": 9.0}]


def test_a_sweep_with_another_reach_goal_says_so_and_has_its_own_docs():
    surface = ["controller.rotations=6", "controller.reach_goal=sensed_surface"]
    paper = ["controller.reach_goal=best_record"]
    assert docs_stem(paper) == docs_stem(["controller.rotations=6", *paper]) == "sweep"
    assert docs_stem(surface) == docs_stem([]) == "sweep-sensed_surface"  # the default goal
    assert docs_stem([*surface, "sim.physics=mujoco"]) == "sweep-sensed_surface-mujoco"
    assert docs_stem([*paper, "sim.physics=mujoco"]) == "sweep-mujoco"
    assert report(ROWS, [*surface, "sim.physics=mujoco"]).startswith(
        "# Workspace sweep: reach goal sensed_surface, mujoco simulator\n")
    assert report(ROWS, surface).startswith("# Workspace sweep: reach goal sensed_surface\n")
    assert report(ROWS, paper).startswith("# Workspace sweep\n")
    assert report(ROWS, []).startswith("# Workspace sweep: reach goal sensed_surface\n")


def test_the_generated_placements_can_be_written_as_a_scenario_of_their_own(tmp_path):
    """`--scenario-only FILE`: a scenario named by the file, of the placements reachable
    and observable with --reachable-only, which the experiments can load by path."""
    path = tmp_path / "ring.toml"
    assert sweep_main(["--azimuths", "2", "--sizes", "100", "--reachable-only",
                       "--scenario-only", str(path)]) == 0
    scenario = load_scenario(path)
    every = placements(2, [100.0])
    assert scenario.name == "ring" and 0 < len(scenario.placements) < len(every)
    assert all(p.reachable and p.observable for p in scenario.placements)
    assert "--scenario-only" in scenario.description
