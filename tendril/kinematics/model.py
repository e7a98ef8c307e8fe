"""The arm's shape and the constants of one robot, for the rest of the arm model."""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tendril.config import ROUTES, Robot

TENSION_TOL_N = 1e-9
"""A tendon tension above -TENSION_TOL_N is no push: the tendon is taut. (At zero pulls
the proximal tendons are taut with zero tension: the preload is on the tip tendons.)"""
LENGTH_TOL_MM = 1e-9
"""A tendon shorter than its commanded path by more than this is slack; a section within
this of its solid length is clamped."""

_MATH = SimpleNamespace(sin=math.sin, cos=math.cos, hypot=math.hypot, maximum=max)
_NUMPY = SimpleNamespace(sin=np.sin, cos=np.cos, hypot=np.hypot, maximum=np.maximum)
"""The component formulas run on floats (`_MATH`) or on arrays (`_NUMPY`)."""

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class Shape:
    """The arm's shape: per section (base to tip) and per tendon (motor order). What the
    model computes of a configuration (tendril.kinematics.statics), and what its frames are
    taken from (tendril.kinematics.arcs)."""

    length_mm: FloatArray
    """(..., S) arc length l_j."""
    curvature_per_mm: FloatArray
    """(..., S) curvature kappa_j >= 0."""
    plane_rad: FloatArray
    """(..., S) bending-plane angle phi_j: the direction the section bends toward."""
    slack: BoolArray
    """(..., 9) tendon shorter than its commanded path (it would have had to push)."""
    clamped: BoolArray
    """(..., S) section pressed to its solid length."""
    tension_n: FloatArray
    """(..., 9) tendon tension, the KKT multiplier of its (K2); 0 when slack. Unique
    unless a spring is at a stop (solid or rest length) with taut tendons through it:
    then the stop and the tendons share the load in any proportion, and this is one."""
    # Treat the arrays as read-only: a single configuration's may share memory.

    @property
    def bend_rad(self) -> FloatArray:
        """(..., S) each section's bending angle kappa_j l_j."""
        return self.curvature_per_mm * self.length_mm


_SHAPE_FIELDS = tuple(f.name for f in dataclasses.fields(Shape))


def _new_shape(*values: np.ndarray) -> Shape:
    """Shape(*values) without the frozen dataclass's per-field object.__setattr__."""
    shape = object.__new__(Shape)
    object.__setattr__(shape, "__dict__", dict(zip(_SHAPE_FIELDS, values, strict=True)))
    return shape


def _bend_vectors(shape: Shape) -> tuple[FloatArray, FloatArray, FloatArray]:
    arc = np.asarray(shape.length_mm, float)
    theta = np.asarray(shape.curvature_per_mm, float) * arc
    phi = np.asarray(shape.plane_rad, float)
    return arc, theta * np.cos(phi), theta * np.sin(phi)


class _Model:
    """Constants of one `Robot`, computed once: the routing's (K1, K2) and the least-energy
    QP's (K3), in Python floats for the scalar path of `forward`."""

    def __init__(self, robot: Robot) -> None:
        s = self.sections = robot.sections
        self.rest = (float(robot.section_length_mm),) * s
        self.offset = tuple(float(d) for d in robot.tendon_offset_mm)
        self.cos_b = tuple(math.cos(b) for b in robot.route_angle_rad)
        self.sin_b = tuple(math.sin(b) for b in robot.route_angle_rad)
        if len(self.offset) != s or len(self.cos_b) != ROUTES:
            raise ValueError("tendon_offset_mm needs one value per section; 3 route angles")
        # (K1) for one section: seg = A (l, tx, ty) with A = A0 diag(1, d, d).
        a0 = np.array([[1.0, -c, -sn] for c, sn in zip(self.cos_b, self.sin_b, strict=True)])
        if abs(np.linalg.det(a0)) < 1e-6:
            raise ValueError("the route angles must span the cross-section")
        a0_inv = np.linalg.inv(a0)
        self.weights = tuple(float(w) for w in a0_inv[0])
        """l = w . seg (1/3 each at 120 degrees): arc length from the segment lengths."""
        if min(self.weights) <= 0.0:
            raise ValueError("the routes must surround the backbone")
        self.ainv = tuple(
            tuple(float(v) for v in (np.diag([1.0, 1.0 / d, 1.0 / d]) @ a0_inv).ravel())
            for d in self.offset
        )
        """Per section, row-major A^-1: (l - L, tx, ty) = -A^-1 (segment shortenings)."""
        self.k_bend = tuple(ei / length for ei, length in
                            zip(robot.bending_stiffness_nmm2, self.rest, strict=True))
        self.taut_rows = tuple((3 * j, *a, kb) for j, (a, kb) in
                               enumerate(zip(self.ainv, self.k_bend, strict=True)))
        """Per section: its first motor, A^-1 and EI / L, for `_taut`."""
        self.k_axial = float(robot.axial_stiffness_n_per_mm)
        self.preload = float(robot.spring_preload_n)
        self.solid = tuple(robot.solid_length_ratio * length for length in self.rest)
        self.dl_min = tuple(sd - r - LENGTH_TOL_MM for sd, r in zip(self.solid, self.rest,
                                                                      strict=True))
        self.kappa_max = np.asarray(robot.kappa_max_per_mm, float)
        self.route_dc = tuple(tuple(d * c for c in self.cos_b) for d in self.offset)
        self.route_ds = tuple(tuple(d * sn for sn in self.sin_b) for d in self.offset)
        self.route_rows = tuple((3 * j, *dc, *ds) for j, (dc, ds) in
                                enumerate(zip(self.route_dc, self.route_ds, strict=True)))
        """Per section: its first motor, d_j cos beta_k and d_j sin beta_k, for the QP."""
        self.no_slack, self.no_clamp = np.zeros(s * ROUTES, bool), np.zeros(s, bool)
        self.no_slack.flags.writeable = self.no_clamp.flags.writeable = False
        """Shared read-only flags of the common case: every tendon taut, no spring solid."""
        self.paths = np.repeat(np.cumsum(self.rest), ROUTES)
        """(9,) the path of each tendon at rest."""
        # The QP (K3) in y = (l_j - L_j, tx_j, ty_j)_j, shifted and scaled to
        # z = sqrt(H) (y - y_free): min 0.5 |z|^2 s.t. N z <= b; rows: 9 tendons (K2),
        # S solid, S rest bounds.
        n = 3 * s
        hess = np.array([[self.k_axial, kb, kb] for kb in self.k_bend]).ravel()
        unscale = 1.0 / np.sqrt(hess)
        g = np.zeros((n + 2 * s, n))
        for j in range(s):
            for k in range(ROUTES):
                for tendon_section in range(j, s):  # every tendon through section j
                    g[3 * tendon_section + k, 3 * j : 3 * j + 3] = (
                        1.0, -self.route_dc[j][k], -self.route_ds[j][k])
            g[n + j, 3 * j] = -1.0
            g[n + s + j, 3 * j] = 1.0
        rows = g * unscale
        self.qp_unscale = tuple(unscale.tolist())
        self.qp_free = (self.preload / self.k_axial, 0.0, 0.0) * s
        """y of the unconstrained minimum of (K3): each spring at its free length."""
        self.qp_taut_inverse = tuple(tuple(r) for r in np.linalg.inv(rows[:n] @ rows[:n].T)
                                     .tolist())
        self.qp_free_path = tuple((j + 1) * self.preload / self.k_axial
                                  for j in range(s) for _ in range(ROUTES))
        """The all-taut active set's inverse Gram matrix, and how much longer than at rest
        each tendon's path is with every spring at its free length."""
        self.qp_rows = tuple(tuple(r) for r in rows.tolist())
        self.qp_gram = tuple(tuple(r) for r in (rows @ rows.T).tolist())

        self.qp_travel = tuple(r - sd for r, sd in zip(self.rest, self.solid, strict=True))
        cap = np.cumsum(self.qp_travel)
        self.capacity = tuple((cap - 0.1 * LENGTH_TOL_MM).tolist())
        """Largest w-weighted pull of section J's tendons that the solid springs of
        sections 0..J allow (less a hair, so that the QP stays strictly feasible)."""


_LAST: tuple[Any, Any] = (None, None)


@functools.lru_cache(maxsize=32)
def _build_model(robot: Robot) -> _Model:
    return _Model(robot)


def _model(robot: Robot) -> _Model:
    global _LAST
    last = _LAST
    if last[0] is robot:
        return last[1]
    model = _build_model(robot)
    _LAST = (robot, model)
    return model
