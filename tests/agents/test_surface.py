"""The sensed surface and the least bend touching it (agents/surface.py), on the arm model
and the sensors' exact cone ranges (sim/proximity_model.py)."""

import dataclasses
import math

import numpy as np
import pytest

from agents.bend import agonist_pulls
from agents.resist import resisted_pulls
from agents.surface import (
    PLAN_DIRECTIONS,
    _backbones,
    bodies,
    evenly_routed,
    sensed_points,
    touching_bend,
)
from sim.proximity_model import cone_sphere_range
from sim.scenarios import surface_gap_mm
from tendril import config, kinematics
from tendril.messages import KnowledgeRecord

CFG = config.load()
CENTRE = np.array([148.0, 40.0, 230.0])
RADIUS = 50.0


def record(pulls: np.ndarray, ranges: list[float | None]) -> KnowledgeRecord:
    finite = [r for r in ranges if r is not None]
    return KnowledgeRecord(
        t=0.0, tick=0, phase="explore", direction_rad=0.0, amplitude_mm=0.0,
        bend_source="circumnutation", resist_mode="off", restore_mm=0.0, pull_names=(),
        pull_mm=(), motor_pull_mm=tuple(pulls), range_mm=tuple(ranges),
        sensed_mm=min(finite) if finite else None)


def explored(amplitude_mm: float = 10.5, directions: int = 100) -> list[KnowledgeRecord]:
    """A rotation of the circular shift, the ranges exact: what a noiseless sensor reads."""
    pulls = np.array([agonist_pulls(2 * math.pi * i / directions, amplitude_mm, CFG.robot)
                      for i in range(directions)])
    arm = kinematics.forward(pulls, CFG.robot, CFG.sensors)
    ranges = cone_sphere_range(arm.sensor_origin_mm, arm.sensor_axis,
                               math.radians(CFG.sensors.cone_deg) / 2, CENTRE[None], [RADIUS])
    return [record(p, [None if math.isinf(r) else float(r) for r in row])
            for p, row in zip(pulls, ranges, strict=True)]


def test_each_range_is_a_point_along_its_sensors_axis_and_a_sensor_seeing_nothing_none():
    pulls = agonist_pulls(1.0, 6.0, CFG.robot)
    arm = kinematics.forward(pulls, CFG.robot, CFG.sensors)
    points = sensed_points([record(pulls, [30.0, None, 45.0])], CFG.robot, CFG.sensors)
    axes = arm.sensor_axis / np.linalg.norm(arm.sensor_axis, axis=-1, keepdims=True)
    expected = arm.sensor_origin_mm[[0, 2]] + np.array([[30.0], [45.0]]) * axes[[0, 2]]
    assert points == pytest.approx(expected)
    assert sensed_points([], CFG.robot, CFG.sensors).shape == (0, 3)


def test_the_sensed_surface_lies_on_the_target_or_in_front_of_it_never_inside():
    points = sensed_points(explored(), CFG.robot, CFG.sensors)
    assert len(points) > 20
    out_from_surface = np.linalg.norm(points - CENTRE, axis=1) - RADIUS
    assert out_from_surface.min() > -1e-6  # the cone's nearest point: never past the surface
    assert out_from_surface.min() < 1.0  # and where a sensor faces it, on it


def test_the_least_bend_that_touches_touches_and_one_step_less_does_not():
    cfg = CFG
    points = sensed_points(explored(), cfg.robot, cfg.sensors)
    touch = touching_bend(points, cfg)
    assert touch is not None and touch.clearance_mm <= 0.0

    def gap_to_target(amplitude_mm: float) -> float:
        pulls = resisted_pulls(agonist_pulls(touch.direction_rad, amplitude_mm, cfg.robot),
                               cfg.controller.strategy, cfg.controller.restore_mm, cfg.robot,
                               cfg.motors.max_pull_mm)
        body = kinematics.forward(pulls, cfg.robot).backbone_mm
        return float(surface_gap_mm(body, kinematics.body_radius_mm(cfg.robot), CENTRE[None],
                                    np.array([RADIUS])))

    assert gap_to_target(touch.amplitude_mm) <= cfg.controller.contact_mm
    assert gap_to_target(touch.amplitude_mm - cfg.controller.growth_step_mm) > 0.0
    assert math.degrees(math.remainder(touch.direction_rad - math.atan2(CENTRE[1], CENTRE[0]),
                                       2 * math.pi)) == pytest.approx(0.0, abs=10.0)


def test_the_goal_is_held_against_the_strategys_resistance():
    """Proportional resistance straightens the arm, so the bend that touches is larger."""
    points = sensed_points(explored(), CFG.robot, CFG.sensors)
    off = dataclasses.replace(CFG, controller=dataclasses.replace(CFG.controller,
                                                                  strategy="off"))
    resisted, unresisted = touching_bend(points, CFG), touching_bend(points, off)
    assert CFG.controller.strategy == "proportional"
    assert resisted.amplitude_mm > unresisted.amplitude_mm


def test_a_surface_out_of_reach_gives_the_bend_that_comes_closest():
    far = np.array([[400.0, 0.0, 100.0]])
    touch = touching_bend(far, CFG)
    assert touch.clearance_mm > 100.0
    assert touch.amplitude_mm == CFG.controller.reach_amplitude_max_mm
    assert touching_bend(np.empty((0, 3)), CFG) is None


@pytest.mark.parametrize("first_route_deg", [0.0, 37.0])
def test_the_bodies_turned_and_mirrored_are_those_the_arm_model_gives(first_route_deg):
    """Routes 120 degrees apart: a sixth of the round gives the rest (agents/surface.py)."""
    routes = tuple(first_route_deg + a for a in (0.0, 120.0, 240.0))
    cfg = dataclasses.replace(CFG, robot=dataclasses.replace(CFG.robot, route_angle_deg=routes))
    made = bodies(cfg)
    directions = made.direction_rad.reshape(PLAN_DIRECTIONS, -1)[:, 0]
    amplitudes = made.amplitude_mm.reshape(PLAN_DIRECTIONS, -1)[0]
    assert evenly_routed(cfg.robot)
    assert directions[0] == pytest.approx(math.radians(first_route_deg))
    every = _backbones(directions, amplitudes, cfg).reshape(made.backbone_mm.shape)
    assert np.abs(made.backbone_mm - every).max() < 1e-9


def test_routes_not_evenly_spaced_make_every_body():
    uneven = dataclasses.replace(CFG.robot, route_angle_deg=(0.0, 110.0, 240.0))
    assert not evenly_routed(uneven)
    cfg = dataclasses.replace(CFG, robot=uneven)
    made = bodies(cfg)
    directions = made.direction_rad.reshape(PLAN_DIRECTIONS, -1)[:, 0]
    amplitudes = made.amplitude_mm.reshape(PLAN_DIRECTIONS, -1)[0]
    every = _backbones(directions, amplitudes, cfg).reshape(made.backbone_mm.shape)
    assert np.array_equal(made.backbone_mm, every)
