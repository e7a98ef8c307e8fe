"""Where the stimulus was sensed, and the least bend that touches it: a reaching goal from the
whole knowledge base (`controller.reach_goal = "sensed_surface"`), beyond the paper, whose
reaching phase (III.C(ii)) applies the one configuration of least sensed distance
(docs/sweep.md)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from agents.bend import agonist_pulls
from agents.resist import resisted_pulls
from tendril import kinematics
from tendril.config import Config, Robot, Sensors
from tendril.messages import KnowledgeRecord

PLAN_DIRECTIONS = 240
"""Bending directions the goal is chosen among, evenly round (1.5 degrees apart: at the
workspace's edge 6 degrees move the body about 1 mm)."""


class Touch(NamedTuple):
    direction_rad: float
    amplitude_mm: float
    clearance_mm: float
    """From the body's surface to the nearest sensed point; 0 or less where it touches."""


def sensed_points(records: Sequence[KnowledgeRecord], robot: Robot, sensors: Sensors
                  ) -> np.ndarray:
    """(N, 3) the sensed surface: for every valid range of `records`, the point that far
    along its sensor's optical axis, the sensors placed by the arm model at the record's
    motor pulls.

    Every explored reading says more than its distance. A VL53L0X range is that of the
    nearest surface inside the sensor's field of view (`sensors.cone_deg`), so the point
    lies on the target's surface or in front of it, never inside it."""
    if not records:
        return np.empty((0, 3))
    pulls = np.array([r.motor_pull_mm for r in records], float)
    ranges = np.array([[math.inf if r is None else r for r in record.range_mm]
                       for record in records], float)
    arm = kinematics.forward(pulls, robot, sensors)
    axes = arm.sensor_axis / np.linalg.norm(arm.sensor_axis, axis=-1, keepdims=True)
    valid = np.isfinite(ranges)
    return arm.sensor_origin_mm[valid] + ranges[valid][:, None] * axes[valid]


class Bodies(NamedTuple):
    """The bends `touching_bend` chooses among, each held at rest against the resistance:
    their direction, amplitude, and body (the backbone's points, mm)."""

    direction_rad: np.ndarray
    amplitude_mm: np.ndarray
    backbone_mm: np.ndarray


def bodies(cfg: Config) -> Bodies:
    """PLAN_DIRECTIONS directions from the first route's, and amplitudes up to
    `controller.reach_amplitude_max_mm` in steps of `controller.growth_step_mm`, each held
    at rest against `controller.strategy`'s resistance, and the arm model's body there.

    Routes 120 degrees apart make the arm symmetric under their turns and their
    mirrors (every rule, from the bend's pattern to the statics, is written on the
    route angles alone): the bodies of one sixth of the round, from the first route to
    the bisector after it, give all the others turned and mirrored, a sixth of the arm
    model's work (1.3 s of CPU here for the whole round)."""
    c, robot = cfg.controller, cfg.robot
    first = robot.route_angle_rad[0]
    directions = first + 2.0 * math.pi * np.arange(PLAN_DIRECTIONS) / PLAN_DIRECTIONS
    amplitudes = np.arange(0.0, c.reach_amplitude_max_mm + c.growth_step_mm / 2,
                           c.growth_step_mm)
    if evenly_routed(robot):
        sector = _backbones(directions[: PLAN_DIRECTIONS // 6 + 1], amplitudes, cfg)
        third = np.concatenate([sector, _turned(sector[-2:0:-1], _mirror(first + math.pi / 3))])
        backbone = np.concatenate([third, _turned(third, _rotation(2.0 * math.pi / 3)),
                                   _turned(third, _rotation(4.0 * math.pi / 3))])
    else:
        backbone = _backbones(directions, amplitudes, cfg)
    direction, amplitude = (g.ravel() for g in np.meshgrid(directions, amplitudes,
                                                            indexing="ij"))
    return Bodies(direction, amplitude, backbone.reshape(-1, *backbone.shape[2:]))


def evenly_routed(robot: Robot) -> bool:
    """Whether the three routes stand 120 degrees apart."""
    turns = sorted(a % (2.0 * math.pi) for a in robot.route_angle_rad)
    gaps = np.diff([*turns, turns[0] + 2.0 * math.pi])
    return bool(np.allclose(gaps, 2.0 * math.pi / 3, rtol=0.0, atol=1e-9))


def _backbones(directions: np.ndarray, amplitudes: np.ndarray, cfg: Config) -> np.ndarray:
    """(directions, amplitudes, points, 3) the bodies of every direction and amplitude."""
    direction, amplitude = np.meshgrid(directions, amplitudes, indexing="ij")
    return held_backbone(direction, amplitude, cfg)


def held_backbone(direction_rad: np.ndarray | float, amplitude_mm: np.ndarray | float,
                  cfg: Config) -> np.ndarray:
    """(..., points, 3) the arm model's body at rest at the bend against
    `controller.strategy`'s resistance."""
    c, robot = cfg.controller, cfg.robot
    pulls = resisted_pulls(agonist_pulls(np.asarray(direction_rad, float),
                                         np.asarray(amplitude_mm, float), robot),
                           c.strategy, c.restore_mm, robot, cfg.motors.max_pull_mm)
    return kinematics.forward(pulls, robot).backbone_mm


def _rotation(turn_rad: float) -> np.ndarray:
    return np.array([[math.cos(turn_rad), -math.sin(turn_rad)],
                     [math.sin(turn_rad), math.cos(turn_rad)]])


def _mirror(line_rad: float) -> np.ndarray:
    """The reflection of the plane in the line through the axis at `line_rad`."""
    return np.array([[math.cos(2.0 * line_rad), math.sin(2.0 * line_rad)],
                     [math.sin(2.0 * line_rad), -math.cos(2.0 * line_rad)]])


def _turned(points_mm: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """(..., 3) points with their x, y through the 2x2 `plane`, z as it is."""
    return np.concatenate([points_mm[..., :2] @ plane.T, points_mm[..., 2:]], axis=-1)


def touching_bend(points_mm: np.ndarray, cfg: Config, among: Bodies | None = None
                  ) -> Touch | None:
    """The least bend that touches the sensed points: among `bodies` (those of `cfg`
    unless given), the least amplitude whose body reaches a point, the least clearance of
    those; with none that reaches, the least clearance. None without points.

    At the edge of the workspace the record of least sensed distance can stand 5-11 mm
    from the target, and held against the resistance it stands further off, while another
    bend would touch it (docs/sweep.md)."""
    if len(points_mm) == 0:
        return None
    direction, amplitude, body = among if among is not None else bodies(cfg)
    clearance = SensedSurface(points_mm, cfg.robot).clearance_mm(body)
    touching = clearance <= 0.0
    if touching.any():
        least = amplitude[touching].min()
        chosen = np.flatnonzero(touching & (amplitude == least))
        best = chosen[np.argmin(clearance[chosen])]
    else:
        best = int(np.argmin(clearance))
    return Touch(float(direction[best]), float(amplitude[best]), float(clearance[best]))


class SensedSurface:
    """The sensed points, and how far a body stands from them."""

    def __init__(self, points_mm: np.ndarray, robot: Robot) -> None:
        from scipy.spatial import cKDTree  # here: SciPy's import doubles the agent's start

        self._tree = cKDTree(points_mm) if len(points_mm) else None
        self._radius_mm = kinematics.body_radius_mm(robot)

    def clearance_mm(self, backbone_mm: np.ndarray) -> np.ndarray:
        """(...) from the surface of each body (..., points, 3), a tube around its
        backbone, to the nearest sensed point: 0 or less where it touches; inf without
        points."""
        if self._tree is None:
            return np.full(backbone_mm.shape[:-2], np.inf)
        nearest, _ = self._tree.query(backbone_mm.reshape(-1, 3))
        return (nearest.reshape(backbone_mm.shape[:-1]) - self._radius_mm).min(axis=-1)


class Planner:
    """The bodies of `touching_bend`, made on a thread of its own from the agent's start
    (0.4 s of CPU here, SciPy's import 0.45 s with them), so that the plan, in lockstep one
    tick, is only the search (0.3 s): with the whole round made in it, it had outlasted
    `arbiter.lockstep_timeout_s`. Made again, at once, for a config that changes them."""

    def __init__(self, cfg: Config) -> None:
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="surface")
        self._made_for = _changes_bodies(cfg)
        self._bodies = self._pool.submit(_warm, cfg)

    def bodies(self, cfg: Config) -> Bodies:
        if _changes_bodies(cfg) != self._made_for:
            self._made_for, self._bodies = _changes_bodies(cfg), self._pool.submit(bodies, cfg)
        return self._bodies.result()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def _changes_bodies(cfg: Config) -> tuple:
    c = cfg.controller
    return (cfg.robot, c.strategy, c.restore_mm, c.reach_amplitude_max_mm, c.growth_step_mm,
            cfg.motors.max_pull_mm)


def _warm(cfg: Config) -> Bodies:
    import scipy.spatial  # noqa: F401  (its import, off the tick that plans)

    return bodies(cfg)
