"""Scenario files: they load, they are strict, and their tags follow from the workspace."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim import scenarios as sc
from tendril.config import Robot, Sensors
from tendril.messages import Target

ROBOT, SENSORS = Robot(), Sensors()
HALF_ANGLE = math.radians(SENSORS.cone_deg) / 2


def standin_workspace(
    robot: Robot = ROBOT, sensors: Sensors = SENSORS, bends: int = 61, azimuths: int = 180
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tip points (N, 3), sensor origins and axes (N, 3, 3) of the whole arm bent uniformly.

    A stand-in for the arm's kinematics: one constant-curvature arc of the full length,
    bend angle theta in [0, max_bend], bending toward any azimuth phi, the tip frame
    Rz(phi) Ry(theta) Rz(-phi), the sensor ring at the tip."""
    length = robot.section_length_mm * robot.sections
    theta, phi = (g.ravel() for g in np.meshgrid(
        np.radians(np.linspace(0.0, robot.max_bend_deg, bends)),
        np.radians(np.arange(azimuths) * 360.0 / azimuths),
    ))
    arc = length / np.where(theta > 0, theta, 1.0)
    radial = np.where(theta > 0, arc * (1 - np.cos(theta)), 0.0)
    height = np.where(theta > 0, arc * np.sin(theta), length)
    tips = np.stack([radial * np.cos(phi), radial * np.sin(phi), height], -1)
    c, s, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    frames = np.stack([
        np.stack([c * c * ct + s * s, c * s * (ct - 1), c * st], -1),
        np.stack([c * s * (ct - 1), s * s * ct + c * c, s * st], -1),
        np.stack([-c * st, -s * st, ct], -1),
    ], -2)
    az, tilt = np.radians(sensors.azimuth_deg), np.radians(sensors.tilt_deg)
    mounts = sensors.mount_radius_mm * np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], -1)
    looks = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
    origins = tips[:, None, :] + np.einsum("nij,kj->nki", frames, mounts)
    axes = np.einsum("nij,kj->nki", frames, looks)
    return tips, origins, axes


WORKSPACE = standin_workspace()


def test_standin_workspace_matches_the_arm_geometry() -> None:
    tips, origins, axes = standin_workspace(bends=3, azimuths=4)  # theta 0, 30, 60 deg
    np.testing.assert_allclose(tips[0], [0, 0, 252])
    full, half = tips[2], tips[1]
    assert math.hypot(full[0], full[1]) == pytest.approx(120.3, abs=0.1)
    assert full[2] == pytest.approx(208.4, abs=0.1)
    assert math.hypot(half[0], half[1]) == pytest.approx(64.5, abs=0.1)
    assert half[2] == pytest.approx(240.7, abs=0.1)
    np.testing.assert_allclose(np.linalg.norm(axes, axis=-1), 1.0)
    tip_axis = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.degrees(np.arccos(axes[0] @ tip_axis)), 30.0)
    np.testing.assert_allclose(np.linalg.norm(origins[0] - tips[0], axis=-1), 20.0)


def test_every_scenario_loads() -> None:
    names = sc.available_scenarios()
    assert {"default", "paper_100", "paper_160", "unobservable"} <= set(names)
    for name in names:
        scenario = sc.load_scenario(name)
        assert scenario.name == name and scenario.description
        assert scenario.path == sc.SCENARIO_DIR / f"{name}.toml"


@pytest.mark.parametrize("name", sc.available_scenarios())
def test_tags_follow_from_the_workspace(name: str) -> None:
    """Re-derive every tag; swap `standin_workspace` for the arm's kinematics to retag."""
    for placement in sc.load_scenario(name).placements:
        derived = sc.tag_placement(placement.targets, *WORKSPACE, HALF_ANGLE)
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
    tips, origins, axes = standin_workspace(bends=2, azimuths=1)  # straight, and 60 deg to +x
    touching = [Target((0.0, 0.0, 252.0 + 50.0 + 4.0), 50.0)]  # 4 mm above the straight tip
    assert sc.tag_placement(touching, tips, origins, axes, HALF_ANGLE) == (True, True)
    assert sc.tag_placement(touching, tips, origins, axes, HALF_ANGLE, contact_mm=3.0) == (
        False, True)
    behind = [Target((0.0, 0.0, -500.0), 50.0)]
    assert sc.tag_placement(behind, tips, origins, axes, HALF_ANGLE) == (False, False)
    far = [Target((0.0, 0.0, 252.0 + 3000.0), 1500.0)]  # 1661 mm along a cone edge
    assert sc.tag_placement(far, tips, origins, axes, HALF_ANGLE).observable
    assert not sc.tag_placement(far, tips, origins, axes, HALF_ANGLE, max_range_mm=1000.0)[1]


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
