"""The arm model: tendon pulls to section shapes, frames, backbone and sensor poses, piecewise
constant curvature with tendon routing and no twist (docs/protocol.md, Conventions). Its
parts, each beside its equations: `routing` (K1, K2, the paper's eq. 1), `statics` (K3),
`arcs` (K4), `model` (`Shape`, and each robot's constants, computed once). This module joins
them in `forward`, and is the one the rest of tendril imports."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from tendril.config import Robot, Sensors
from tendril.kinematics.arcs import (
    _backbone,
    _chain,
    _fractions,
    _geometry,
    _points_one,
    _sensor_model,
    _SensorModel,
    _sensors,
    _stack_vectors,
    _tiled,
    backbone_points,
    bend_angle,
    body_radius_mm,
    disc_centres,
    section_frames,
    sensor_poses,
    tip_position,
)
from tendril.kinematics.model import (
    _MATH,
    _NUMPY,
    LENGTH_TOL_MM,
    TENSION_TOL_N,
    FloatArray,
    Shape,
    _Model,
    _model,
    _new_shape,
)
from tendril.kinematics.routing import (
    alpha,
    commanded_paths,
    curvature_from_lengths,
    pulls_for_segments,
    pulls_for_shape,
    segment_lengths,
    shape_segment_lengths,
    tendon_paths,
)
from tendril.kinematics.statics import (
    _batch,
    _shape_fields,
    _shape_many,
    _shape_one,
    pulls_for_tensions,
    shape_from_pulls,
)

__all__ = [
    "LENGTH_TOL_MM", "TENSION_TOL_N", "Forward", "Shape", "alpha", "backbone_points",
    "bend_angle", "body_radius_mm", "commanded_paths", "curvature_from_lengths",
    "disc_centres", "forward", "pulls_for_segments", "pulls_for_shape", "pulls_for_tensions",
    "section_frames", "segment_lengths", "sensor_poses", "shape_from_pulls",
    "shape_segment_lengths", "tendon_paths", "tip_position",
]

_BLOCK = 2048
"""Batch rows per pass of `forward` (and `_CHUNK` of the backbone's, tendril.kinematics.arcs):
temporaries stay small enough for malloc to reuse. Large ones go back to the OS when
freed, and touching fresh pages again costs more than the arithmetic on them."""


class Forward(NamedTuple):
    """What `forward` computes for one pull vector or a batch of them."""

    shape: Shape
    backbone_mm: FloatArray
    """(..., S * points_per_section + 1, 3): the base, then each section's points."""
    tip_mm: FloatArray
    """(..., 3) centre of the tip plate."""
    sensor_origin_mm: FloatArray
    """(..., n, 3)"""
    sensor_axis: FloatArray
    """(..., n, 3) unit optical axes."""


def forward(pull_mm: ArrayLike, robot: Robot, sensors: Sensors | None = None,
            points_per_section: int = 10) -> Forward:
    """Pulls (9,) or (..., 9) -> shape, backbone, tip and sensor poses, in one pass.

    One pull vector runs the formulas on Python floats; a batch runs them on arrays,
    with the QP only for the rows that need it. Everything is vectorised over leading
    batch dimensions: the formulas are written once on components and run on Python floats
    for a single configuration (many times faster than numpy on arrays of three) or on
    numpy arrays.
    """
    m = _model(robot)
    sm = _sensor_model(robot, sensors)
    u = _fractions(points_per_section)
    pull = np.asarray(pull_mm, float)
    if pull.ndim == 1:
        return _forward_one(pull.tolist(), m, sm, u)
    flat, lead = _batch(pull)
    count, s = len(flat), m.sections
    for a in range(0, max(count, 1), _BLOCK):  # in blocks: temporaries malloc reuses
        length, tx, ty, tension, slack, clamped = _shape_many(flat[a : a + _BLOCK], m)
        ends, half, floored, basis = _geometry(length, tx, ty, s - 1)
        origins, axes = _sensors(ends[-1] if ends else None, length[-1], tx[-1], ty[-1],
                                 half[-1], floored[-1], sm, _NUMPY)
        fields = _shape_fields(length, tx, ty, tension, slack, clamped)
        if not a:
            shape = [np.empty((count, f.shape[0]), f.dtype) for f in fields]
            points = np.empty((count, s * len(u) + 1, 3))
            origin = np.empty((count, len(sm.offset), 3))
            axis = np.empty_like(origin)
        block = slice(a, a + _BLOCK)
        for whole, part in zip(shape, fields, strict=True):
            whole[block] = part.T
        _backbone(floored, basis, u, points[block])
        origin[block] = _stack_vectors(origins)
        axis[block] = _stack_vectors(axes)
    points = points.reshape((*lead, *points.shape[1:]))
    k = len(sm.offset)
    return Forward(Shape(*(f.reshape((*lead, f.shape[-1])) for f in shape)), points,
                   points[..., -1, :], origin.reshape((*lead, k, 3)), axis.reshape((*lead, k, 3)))


def _forward_one(p: list[float], m: _Model, sm: _SensorModel, u: FloatArray) -> Forward:
    """`forward` of one configuration: the same formulas on floats."""
    length, tx, ty, tension, slack, clamped = _shape_one(p, m)
    s = m.sections
    ends, half, floored, basis = _chain(length, tx, ty, _MATH, s - 1)
    origins, axes = _sensors(ends[-1] if ends else None, length[-1], tx[-1], ty[-1], half[-1],
                             floored[-1], sm, _MATH)
    kappa = [2.0 * h / x for h, x in zip(half, length, strict=True)]
    plane = [math.atan2(b + 0.0, a + 0.0) for a, b in zip(tx, ty, strict=True)]
    values = floored + basis + length + kappa + plane + tension + origins + axes
    values = np.fromiter(values, float, len(values))  # (np.array of a list: 3 times slower)
    n = 10 * s
    points = _points_one(values[:s], values[s:n].reshape(s, 3, 3), _tiled(len(u), s), len(u), s)
    fields = values[n : n + 3 * s].reshape(3, s)
    shape = _new_shape(fields[0], fields[1], fields[2],
                       np.array(slack) if True in slack else m.no_slack,
                       np.array(clamped) if True in clamped else m.no_clamp,
                       values[n + 3 * s : n + 6 * s])
    poses = values[n + 6 * s :].reshape(2, -1, 3)
    return Forward(shape, points, points[-1], poses[0], poses[1])
