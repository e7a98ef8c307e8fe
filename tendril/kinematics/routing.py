"""Tendon routing (K1 at `_segments`, K2 at `commanded_paths`) and the paper's curvature
equation (1): pulls to segment lengths and back, tendon paths, and the
proportional-resistance gain alpha (docs/protocol.md, Conventions)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from tendril.config import ROUTES, Robot
from tendril.kinematics.model import FloatArray, Shape, _bend_vectors, _Model, _model


def _segments(arc: FloatArray, tx: FloatArray, ty: FloatArray, m: _Model) -> FloatArray:
    """(K1): (..., S, 3) segment lengths. Section j (0 = base) has arc length l_j and bend
    vector theta_j = (theta_x, theta_y) = l_j kappa_j (cos phi_j, sin phi_j), phi_j being
    the direction it bends toward. Its route-k tendon segment (hole offset d_j, route angle
    beta_k) is

        seg_jk = l_j - d_j (theta_x cos beta_k + theta_y sin beta_k)                   (K1)
    """
    dc, ds = np.asarray(m.route_dc), np.asarray(m.route_ds)
    return arc[..., None] - dc * tx[..., None] - ds * ty[..., None]


def shape_segment_lengths(shape: Shape, robot: Robot) -> FloatArray:
    """(..., S, 3) the tendon segment lengths of a shape (K1)."""
    return _segments(*_bend_vectors(shape), _model(robot))


def tendon_paths(shape: Shape, robot: Robot) -> FloatArray:
    """(..., 9) each tendon's path through its sections: the left side of (K2)."""
    seg = np.cumsum(shape_segment_lengths(shape, robot), axis=-2)
    return seg.reshape((*seg.shape[:-2], -1))


def commanded_paths(pull_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) the longest path each tendon allows: the right side of (K2). Tendon
    m = 3 J + k ends at the top of section J and runs along route k through sections
    0..J, so its path is sum_{j<=J} seg_jk, which the motor bounds by

        sum_{j<=J} seg_jk <= sum_{j<=J} L_j - pull[J, k].                               (K2)

    With every tendon taut (K2 holds with equality) section j's route-k segment is
    shortened by pull[j, k] - pull[j-1, k] (`segment_lengths`)."""
    return _model(robot).paths - np.asarray(pull_mm, float)


def pulls_for_shape(length_mm: ArrayLike, curvature_per_mm: ArrayLike, plane_rad: ArrayLike,
                    robot: Robot) -> FloatArray:
    """(..., 9) pulls that give this shape with every tendon taut: (K1), then the routing
    cumsum. The inverse of `shape_from_pulls` on its all-taut path; for a shape whose
    tensions would be negative, `shape_from_pulls` of the result has slack tendons."""
    arc = np.asarray(length_mm, float)
    theta = np.asarray(curvature_per_mm, float) * arc
    phi = np.asarray(plane_rad, float)
    seg = _segments(arc, theta * np.cos(phi), theta * np.sin(phi), _model(robot))
    return pulls_for_segments(seg, robot)


def curvature_from_lengths(lengths_mm: ArrayLike, offset_mm: ArrayLike) -> FloatArray:
    """Paper eq. (1) with d the tendons' radial offset (docs/protocol.md, Conventions),
    routes 120 deg apart:

        kappa = 2 sqrt(l1^2 + l2^2 + l3^2 - l1 l2 - l1 l3 - l2 l3) / (d (l1 + l2 + l3)),

    with the root's argument written ((l1-l2)^2 + (l2-l3)^2 + (l3-l1)^2) / 2, which
    cannot cancel below zero. lengths_mm (..., 3); offset_mm broadcasts against (...).
    """
    lengths = np.asarray(lengths_mm, float)
    l1, l2, l3 = lengths[..., 0], lengths[..., 1], lengths[..., 2]
    spread = (l1 - l2) ** 2 + (l2 - l3) ** 2 + (l3 - l1) ** 2
    return np.sqrt(2.0 * spread) / (np.asarray(offset_mm, float) * (l1 + l2 + l3))


def segment_lengths(pull_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., S, 3) commanded segment lengths with every tendon taut: along route k the
    segment of section j is shortened by pull[j, k] - pull[j-1, k] (docs/protocol.md,
    Conventions)."""
    pull = np.asarray(pull_mm, float)
    p = pull.reshape((*pull.shape[:-1], robot.sections, ROUTES))
    return robot.section_length_mm - np.diff(p, axis=-2, prepend=0.0)


def pulls_for_segments(segment_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) pulls commanding segment lengths (..., S, 3): inverse of `segment_lengths`."""
    seg = np.asarray(segment_mm, float)
    pull = np.cumsum(robot.section_length_mm - seg, axis=-2)
    return pull.reshape((*seg.shape[:-2], -1))


def alpha(pull_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., S) proportional-resistance gain clip(kappa_j / kappa_max_j, 0, 1)
    (docs/protocol.md, Conventions), kappa_j from eq. (1) on section j's commanded segment
    lengths."""
    m = _model(robot)
    kappa = curvature_from_lengths(segment_lengths(pull_mm, robot), np.asarray(m.offset))
    return np.clip(kappa / m.kappa_max, 0.0, 1.0)
