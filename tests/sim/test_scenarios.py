"""Scenario files: they load, they are strict, and their tags follow from the workspace."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim import scenarios as sc
from sim.workspace import sample
from sim.world import Scene, calibration_error_mm, placed_targets, placement_of
from tendril import config
from tendril.config import Config, Sensors
from tendril.kinematics import body_radius_mm
from tendril.messages import Target

CFG = Config()
SENSORS = Sensors()
HALF_ANGLE = math.radians(SENSORS.cone_deg) / 2


def test_the_workspace_is_the_arm_of_the_paper() -> None:
    """Bent to its largest explored amplitude the arm leans about 60 degrees (paper IV.A)."""
    ws = sample(CFG)
    tips = ws.body_points[:, -1]
    lean = np.degrees(np.arctan2(np.hypot(tips[:, 0], tips[:, 1]), tips[:, 2]))
    assert tips[0] == pytest.approx([0.0, 0.0, 252.0])
    assert 25.0 < lean.max() < 60.0  # the tip's direction from the base, not the bend angle
    assert ws.sensor_origins.shape == (len(tips), 3, 3)


def test_every_scenario_loads() -> None:
    names = sc.available_scenarios()
    assert {"default", "paper_100", "paper_160", "unobservable"} <= set(names)
    for name in names:
        scenario = sc.load_scenario(name)
        assert scenario.name == name and scenario.description
        assert scenario.path == sc.SCENARIO_DIR / f"{name}.toml"


@pytest.mark.parametrize("name", sc.available_scenarios())
def test_tags_follow_from_the_workspace(name: str) -> None:
    """Re-derive every tag from the model's workspace (`python -m sim.workspace --retag`)."""
    for placement in sc.load_scenario(name).placements:
        derived = sample(CFG).tags(placement.targets, CFG)
        assert derived == (placement.reachable, placement.observable), placement.name


def test_default_holds_one_observable_reachable_100mm_target() -> None:
    (placement,) = sc.load_scenario("default").placements
    (target,) = placement.targets
    assert target.radius_mm == 50.0
    assert placement.reachable and placement.observable


def test_unobservable_is_unobservable() -> None:
    for placement in sc.load_scenario("unobservable").placements:
        assert not placement.observable and not placement.reachable


@pytest.mark.parametrize(("name", "count", "radius"), [("paper_100", 13, 50.0),
                                                       ("paper_160", 5, 80.0)])
def test_paper_placements_cover_the_workspace(name: str, count: int, radius: float) -> None:
    placements = sc.load_scenario(name).placements
    assert len(placements) == count
    centres = np.array([t.center_mm for p in placements for t in p.targets])
    assert {t.radius_mm for p in placements for t in p.targets} == {radius}
    kinds = {(p.reachable, p.observable) for p in placements}
    assert {(True, True), (False, True), (False, False)} <= kinds
    quadrants = {int(np.degrees(np.arctan2(y, x)) % 360 // 90) for x, y, _ in centres
                 if math.hypot(x, y) > 1.0}
    assert quadrants == {0, 1, 2, 3}  # azimuths all around
    assert np.ptp(centres[:, 2]) > 200.0  # heights
    assert np.ptp(np.hypot(centres[:, 0], centres[:, 1])) > 200.0  # distances from the axis


def test_tag_placement_reach_and_sight() -> None:
    # one straight arm: a thin tube of radius 2 mm up the z axis to the tip at 252 mm,
    # one sensor on the tip looking straight up
    body = np.array([[[0.0, 0.0, z] for z in (0.0, 126.0, 252.0)]])
    radius = np.full(3, 2.0)
    origins, axes = np.array([[[0.0, 0.0, 252.0]]]), np.array([[[0.0, 0.0, 1.0]]])

    def tags(targets, **kw):
        return sc.tag_placement(targets, body, radius, origins, axes, HALF_ANGLE, **kw)

    touching = [Target((0.0, 0.0, 252.0 + 2.0 + 50.0 + 4.0), 50.0)]  # 4 mm above the tube
    assert tags(touching) == (True, True)
    assert tags(touching, contact_mm=3.0) == (False, True)
    beside = [Target((2.0 + 50.0 + 1.0, 0.0, 126.0), 50.0)]  # 1 mm beside the tube, unseen
    assert tags(beside) == (True, False)
    behind = [Target((0.0, 0.0, -500.0), 50.0)]
    assert tags(behind) == (False, False)
    far = [Target((0.0, 0.0, 252.0 + 3000.0), 1500.0)]  # 1500 mm up the axis
    assert tags(far).observable
    assert not tags(far, max_range_mm=1000.0).observable


def test_surface_gap_is_between_the_tube_and_the_sphere() -> None:
    body = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 100.0]])
    gap = sc.surface_gap_mm(body, np.array([10.0, 5.0]), np.array([[0.0, 80.0, 100.0]]),
                            np.array([50.0]))
    assert gap == pytest.approx(80.0 - 50.0 - 5.0)
    inside = sc.surface_gap_mm(body, np.array([10.0, 5.0]), np.array([[0.0, 0.0, 50.0]]),
                               np.array([60.0]))
    assert inside == 0.0
    assert body_radius_mm(CFG.robot).tolist() == [25.0] * 11 + [22.5] * 10 + [20.0] * 10


def test_load_by_path_and_find_a_placement(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(VALID)
    scenario = sc.load_scenario(path)
    assert scenario == sc.load_scenario(str(path))
    placement = scenario.placement("p")
    assert placement.targets == (Target((1.0, 2.0, 3.0), 4.0),)
    assert isinstance(placement.targets[0].center_mm, tuple)
    with pytest.raises(sc.ScenarioError, match=r"no placement 'q' .*placements: p"):
        scenario.placement("q")


VALID = """
name = "mine"
description = "a test"

[[placements]]
name = "p"
targets = [{center_mm = [1, 2, 3.0], radius_mm = 4}]
reachable = false
observable = true
"""


@pytest.mark.parametrize(("old", "new", "message"), [
    ('description = "a test"', 'description = "a test"\ncolour = "red"',
     "unknown key 'colour' .*known: description, name, placements"),
    ("reachable = false", "reachable = false\nsize = 1",
     r"unknown key 'placements\[0\].size'"),
    ("radius_mm = 4}", "radius_mm = 4, mass_g = 3}",
     r"unknown key 'placements\[0\].targets\[0\].mass_g'"),
    ("radius_mm = 4", 'radius_mm = "4"',
     r"'placements\[0\].targets\[0\].radius_mm' must be a positive number"),
    ("radius_mm = 4", "radius_mm = -4", "must be a positive number"),
    ("[1, 2, 3.0]", "[1, 2]", r"'placements\[0\].targets\[0\].center_mm' must be 3 finite"),
    ("[1, 2, 3.0]", "[1, 2, nan]", "must be 3 finite numbers"),
    ("[1, 2, 3.0]", "[1, true, 3]", "must be 3 finite numbers"),
    ("reachable = false", 'reachable = "no"', r"'placements\[0\].reachable' must be true or"),
    ("observable = true\n", "", r"missing key 'placements\[0\].observable'"),
    ('name = "mine"', "", "missing key 'name'"),
    ('name = "p"', "name = 3", r"'placements\[0\].name' must be a string"),
    ("targets = [{center_mm = [1, 2, 3.0], radius_mm = 4}]", "targets = []",
     r"'placements\[0\].targets' is empty"),
    ("targets = [{center_mm = [1, 2, 3.0], radius_mm = 4}]", "targets = [3]",
     r"'placements\[0\].targets\[0\]' must be a table"),
    ('description = "a test"', 'description = "a test"\nplacements = []',
     "not valid TOML"),
    ("observable = true", "observable = true\n" + VALID.split("\n\n", 1)[1],
     "placement names repeat: p"),
])
def test_bad_files_name_the_file_and_the_key(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    assert old in VALID
    path = tmp_path / "bad.toml"
    path.write_text(VALID.replace(old, new, 1))
    with pytest.raises(sc.ScenarioError, match=message) as error:
        sc.load_scenario(path)
    assert str(path) in str(error.value)


def test_empty_placements_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "empty.toml"
    path.write_text('name = "e"\ndescription = ""\nplacements = []\n')
    with pytest.raises(sc.ScenarioError, match="'placements' is empty"):
        sc.load_scenario(path)
    with pytest.raises(sc.ScenarioError, match=r"no scenario 'nosuch'.*nosuch.toml does not "
                       r"exist.*available: .*default.*paper_100"):
        sc.load_scenario("nosuch")
    with pytest.raises(sc.ScenarioError, match=r"gone\.toml does not exist"):
        sc.load_scenario(tmp_path / "gone.toml")


def test_targets_are_jittered_by_the_seed_alone_and_only_when_asked():
    """sim.target_jitter_mm moves each target by a draw of the seed's own stream: the same
    seed the same world, another seed another, 0 the scenario's."""
    placement = placement_of(config.load())
    nominal = placement.targets
    assert placed_targets(config.load(), placement) == nominal
    jittered = {seed: placed_targets(config.override(
        config.load(), {"sim.target_jitter_mm": 2.0, "sim.seed": seed}), placement)
        for seed in (1, 2)}
    again = placed_targets(config.override(config.load(), {"sim.target_jitter_mm": 2.0,
                                                           "sim.seed": 1}), placement)
    assert again == jittered[1] != jittered[2]
    for targets in jittered.values():
        moved = [np.subtract(t.center_mm, n.center_mm) for t, n in zip(targets, nominal,
                                                                      strict=True)]
        assert all(0 < np.linalg.norm(m) < 12.0 for m in moved), moved
        assert [t.radius_mm for t in targets] == [n.radius_mm for n in nominal]
    with pytest.raises(config.ConfigError, match=r"'sim\.target_jitter_mm' must not be negative"):
        config.override(config.load(), {"sim.target_jitter_mm": -1.0})


def test_tendons_are_off_their_zero_by_the_seed_alone_and_only_when_asked():
    """sim.tendon_jitter_mm: each tendon's calibration error, a draw of the seed's own
    stream (the sensors' noise and the targets' jitter keep theirs); the arm at rest is
    then bent a little, the same for the same seed."""
    def jittered(seed: int, jitter_mm: float = 0.3) -> config.Config:
        return config.override(config.load(), {"sim.tendon_jitter_mm": jitter_mm,
                                               "sim.seed": seed})

    assert not calibration_error_mm(config.load()).any()
    errors = {seed: calibration_error_mm(jittered(seed)) for seed in (1, 2)}
    assert np.array_equal(calibration_error_mm(jittered(1)), errors[1])
    assert not np.array_equal(errors[1], errors[2])
    assert 0.0 < np.abs(errors[1]).max() < 0.3 * 5
    placement = placement_of(config.load())
    moved = {"sim.target_jitter_mm": 2.0, "sim.seed": 1}
    assert placed_targets(config.override(jittered(1), moved), placement) == \
        placed_targets(config.override(config.load(), moved), placement)
    targets = placement_of(config.load()).targets
    straight = Scene(config.load(), targets).arm(np.zeros(9)).tip_mm
    at_rest = {seed: Scene(jittered(seed), targets).arm(np.zeros(9)).tip_mm for seed in (1, 2)}
    assert np.array_equal(Scene(jittered(1), targets).arm(np.zeros(9)).tip_mm, at_rest[1])
    assert 0.0 < np.linalg.norm(np.subtract(at_rest[1], straight)) < 20.0
    assert not np.array_equal(at_rest[1], at_rest[2])
    with pytest.raises(config.ConfigError, match=r"'sim\.tendon_jitter_mm' must not be negative"):
        config.override(config.load(), {"sim.tendon_jitter_mm": -0.1})
