"""The arm model: tendon pulls to section shapes, frames, backbone and sensor poses.

Piecewise constant curvature with tendon routing and no twist (DESIGN section 1).
Section j (0 = base) has arc length l_j and bend vector
theta_j = (theta_x, theta_y) = l_j kappa_j (cos phi_j, sin phi_j), phi_j being the
direction it bends toward. Its route-k tendon segment (hole offset d_j, route angle
beta_k) is

    seg_jk = l_j - d_j (theta_x cos beta_k + theta_y sin beta_k)                   (K1)

Tendon m = 3 J + k ends at the top of section J and runs along route k through
sections 0..J, so its path is sum_{j<=J} seg_jk, which the motor bounds by

    sum_{j<=J} seg_jk <= sum_{j<=J} L_j - pull[J, k].                               (K2)

With every tendon taut (K2 holds with equality) section j's route-k segment is
shortened by pull[j, k] - pull[j-1, k] and (K1) inverts in closed form. Tendons only
pull, so in general the arm takes the shape of least spring energy

    E = sum_j 0.5 EI / L_j |theta_j|^2 + 0.5 k_ax (l_j - L_j)^2 - F0 (l_j - L_j)    (K3)

(F0 = robot.spring_preload_n: the spring pushes with F0 at rest length, so the tip
tendons hold F0 / 3 each at rest and an antagonist keeps its hold while it can)

subject to (K2) and solid_j <= l_j <= L_j: a strictly convex QP in 9 variables, solved
exactly by a dual active-set method (`_qp`). A taut tendon's tension is the KKT
multiplier of its (K2); the all-taut closed form is the QP's solution exactly when
those tensions are >= 0 and the springs are within solid..rest, which is checked first.

Frames are the constant-curvature arcs of Webster & Jones (2010, section 3) without
twist, rotation Rz(phi) Ry(theta) Rz(-phi). With n = (-theta_y, theta_x, 0) (the
bending axis times |theta|), h = |theta| / 2, sigma = sin(u h) / h and c = cos(u h),
the frame at arc fraction u of a section is, by Rodrigues' formula,

    R(u) = I + sigma c [n]_x + 0.5 sigma^2 [n]_x^2                                  (K4)
    p(u) = l (0.5 sigma^2 theta_x, 0.5 sigma^2 theta_y, sigma c)

(`_arc_frame`): sin(u |theta|) / |theta| = sigma c and (1 - cos(u |theta|)) / |theta|^2
= sigma^2 / 2, exact and smooth through theta = 0, with neither a 1 - cos cancellation
nor a division by a vanishing angle (below h = 1e-150, sin(u h) / h is u exactly).

Everything is vectorised over leading batch dimensions. The formulas are written once
on components and run on Python floats for a single configuration (`forward` with one
pull vector, many times faster than numpy on arrays of three) or on numpy arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from operator import le, mul
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tendril.config import ROUTES, Robot, Sensors

TENSION_TOL_N = 1e-9
"""A tendon tension above -TENSION_TOL_N is no push: the tendon is taut. (At zero pulls
the proximal tendons are taut with zero tension: the preload is on the tip tendons.)"""
LENGTH_TOL_MM = 1e-9
"""A tendon shorter than its commanded path by more than this is slack; a section within
this of its solid length is clamped."""

_TINY = 1e-150
"""Floor of the half bend angle h in sin(u h) / h; its square is still a normal float."""
_MAX_QP_STEPS = 200
_BLOCK = 2048
_CHUNK = 1024
# Batch rows per pass of `forward` and of the backbone (`_points`): temporaries stay small
# enough for malloc to reuse. Large ones go back to the OS when freed, and touching fresh
# pages again costs more than the arithmetic on them.

_MATH = SimpleNamespace(sin=math.sin, cos=math.cos, hypot=math.hypot, maximum=max)
_NUMPY = SimpleNamespace(sin=np.sin, cos=np.cos, hypot=np.hypot, maximum=np.maximum)
"""The component formulas run on floats (`_MATH`) or on arrays (`_NUMPY`)."""

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Frame = tuple[tuple[Any, ...], tuple[Any, ...]]
"""Row-major rotation (9 components) and position (3), floats or arrays."""


@dataclass(frozen=True, eq=False)
class Shape:
    """The arm's shape: per section (base to tip) and per tendon (motor order)."""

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


# ---------------------------------------------------------------- per-robot constants


class _Model:
    """Constants of one `Robot`, computed once (Python floats for the scalar path)."""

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


class _SensorModel:
    """The sensors in the local frame of the distal section's ring."""

    def __init__(self, robot: Robot, sensors: Sensors) -> None:
        self.fraction = sensors.along_section_mm / robot.section_length_mm
        """Arc fraction of the distal section: the ring rides on its plate as the spring
        compresses (along_section_mm is measured at rest)."""
        r = sensors.mount_radius_mm
        offset, axis = [], []
        for az, tilt in zip(sensors.azimuth_deg, sensors.tilt_deg, strict=True):
            a, t = math.radians(az), math.radians(tilt)
            offset.append((r * math.cos(a), r * math.sin(a)))
            axis.append((math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)))
        self.offset, self.axis = tuple(offset), tuple(axis)


@functools.lru_cache(maxsize=32)
def _build_sensor_model(robot: Robot, sensors: Sensors) -> _SensorModel:
    return _SensorModel(robot, sensors)


_LAST_SENSORS: tuple[Any, Any, Any] = (None, None, None)
_DEFAULT_SENSORS = Sensors()


def _sensor_model(robot: Robot, sensors: Sensors | None) -> _SensorModel:
    global _LAST_SENSORS
    last = _LAST_SENSORS
    if last[0] is robot and last[1] is sensors:
        return last[2]
    model = _build_sensor_model(robot, _DEFAULT_SENSORS if sensors is None else sensors)
    _LAST_SENSORS = (robot, sensors, model)
    return model


@functools.lru_cache(maxsize=16)
def _fractions(points_per_section: int) -> FloatArray:
    if points_per_section < 1:
        raise ValueError("points_per_section must be at least 1")
    return np.arange(1, points_per_section + 1) / points_per_section


@functools.lru_cache(maxsize=16)
def _tiled(points_per_section: int, sections: int) -> FloatArray:
    return np.tile(_fractions(points_per_section), sections)


# ---------------------------------------------------------------- formulas (floats or arrays)


def _taut(p: Any, m: _Model) -> tuple[list, list, list, list]:
    """Section states and tendon tensions with every tendon taut (DESIGN 1, K1, K3).

    p: the 9 pulls (floats, or arrays of one shape). Returns per section l - L, theta_x,
    theta_y and the 9 tensions. The route-k segment of section j carries the tension of
    every tendon J >= j on route k, and at equilibrium grad E = A^T (carried tensions).
    """
    dl, tx, ty, tension = [], [], [], []
    k_axial, preload = m.k_axial, m.preload
    q0 = q1 = q2 = 0.0  # the previous section's pulls
    c = None  # the previous section's carried tensions
    for b, a00, a01, a02, a10, a11, a12, a20, a21, a22, kb in m.taut_rows:
        p0, p1, p2 = p[b], p[b + 1], p[b + 2]
        s0, s1, s2 = p0 - q0, p1 - q1, p2 - q2
        q0, q1, q2 = p0, p1, p2
        y0 = -(a00 * s0 + a01 * s1 + a02 * s2)
        y1 = -(a10 * s0 + a11 * s1 + a12 * s2)
        y2 = -(a20 * s0 + a21 * s1 + a22 * s2)
        g0, g1, g2 = k_axial * y0 - preload, kb * y1, kb * y2
        c0 = -(a00 * g0 + a10 * g1 + a20 * g2)
        c1 = -(a01 * g0 + a11 * g1 + a21 * g2)
        c2 = -(a02 * g0 + a12 * g1 + a22 * g2)
        if c is not None:
            tension += (c[0] - c0, c[1] - c1, c[2] - c2)
        c = (c0, c1, c2)
        dl.append(y0)
        tx.append(y1)
        ty.append(y2)
    tension += c
    return dl, tx, ty, tension


def _arc_frame(arc: Any, tx: Any, ty: Any, sig: Any, cu: Any) -> Frame:
    """(K4): the frame at arc fraction u of a section in its base frame.

    sig = sin(u h) / h and cu = cos(u h) with h = |theta| / 2. This is Webster & Jones'
    Rz(phi) Ry(u theta) Rz(-phi), p = ((1 - cos)/kappa (cos phi, sin phi), sin/kappa)
    at arc u l, rewritten in theta_x, theta_y with 1 - cos(u theta) = 2 sin^2(u h).
    """
    q = 0.5 * sig * sig
    g = sig * cu
    xy = -tx * ty * q
    return (
        (1.0 - tx * tx * q, xy, tx * g, xy, 1.0 - ty * ty * q, ty * g, -tx * g, -ty * g,
         1.0 - (tx * tx + ty * ty) * q),
        (arc * tx * q, arc * ty * q, arc * g),
    )


def _compose(ra: tuple, pa: tuple, rb: tuple, pb: tuple) -> Frame:
    """Frame (ra, pa) followed by (rb, pb)."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = ra
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = rb
    x, y, z = pb
    return (
        (a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
         a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
         a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8),
        (pa[0] + a0 * x + a1 * y + a2 * z, pa[1] + a3 * x + a4 * y + a5 * z,
         pa[2] + a6 * x + a7 * y + a8 * z),
    )


def _chain(arc: Any, tx: Any, ty: Any, xp: Any, count: int) -> tuple[list, list, list, list]:
    """World frames of the ends of the first `count` sections; each section's h = |theta|/2,
    h floored at _TINY, and backbone basis (`_basis`, 9 components per section)."""
    ends: list[Frame] = []
    half, floored, basis = [], [], []
    base = None
    for j in range(len(arc)):
        lj, xj, yj = arc[j], tx[j], ty[j]
        h = 0.5 * xp.hypot(xj, yj)
        hs = xp.maximum(h, _TINY)
        half.append(h)
        floored.append(hs)
        basis += _basis(base, lj, xj, yj, hs)
        if j < count:
            frame = _arc_frame(lj, xj, yj, xp.sin(hs) / hs, xp.cos(h))
            base = frame if base is None else _compose(*base, *frame)
            ends.append(base)
    return ends, half, floored, basis


def _basis(base: Frame | None, arc: Any, tx: Any, ty: Any, hs: Any) -> tuple:
    """A section's backbone in world coordinates is p(u) = O + t^2 E + t c Z with
    t = sin(u hs), c = cos(u h) (K4 with sigma = t / hs). Returns E, Z, O (9 components);
    base is the section's base frame, None for the arm's base."""
    e = 0.5 * arc / (hs * hs)
    z = arc / hs
    if base is None:
        zero = 0.0 * arc
        return (e * tx, e * ty, zero, zero, zero, z, zero, zero, zero)
    r, o = base
    return (e * (tx * r[0] + ty * r[1]), e * (tx * r[3] + ty * r[4]), e * (tx * r[6] + ty * r[7]),
            z * r[2], z * r[5], z * r[8], o[0], o[1], o[2])


def _points(floored: FloatArray, basis: FloatArray, u: FloatArray,
            out: FloatArray | None = None) -> FloatArray:
    """The backbone p(u) = O + t^2 E + t c Z (`_basis`) of every section at fractions u.

    floored (S, *lead): the floored half angles hs; basis (S, 3, 3, *lead): rows E, Z, O.
    Returns (*lead, S n + 1, 3) (into `out`, if given), the base point first. The
    t = sin(u hs) and c = cos(u hs) (which is cos(u h) exactly: they differ only below
    h = 1e-150) of one configuration are evaluated directly; a batch's by angle
    addition, e^{i (k+1) hs/n} = e^{i k hs/n} e^{i hs/n}, with the batch in the last axis
    so that numpy's loops run long.
    """
    n, s, lead = len(u), floored.shape[0], floored.shape[1:]
    if not lead:
        return _points_one(floored, basis, _tiled(n, s), n, s)
    flat_floored = floored.reshape(s, -1)
    flat_basis = basis.reshape(s, 3, 3, -1)
    count = flat_floored.shape[1]
    if out is None:
        out = np.empty((*lead, s * n + 1, 3))
    flat = out.reshape((count, s * n + 1, 3))  # (a view: out comes whole or in row blocks)
    flat[:, 0, :] = 0.0
    for a in range(0, count, _CHUNK):
        hs, b = flat_floored[:, a : a + _CHUNK], flat_basis[..., a : a + _CHUNK]
        z = np.empty((s, n, hs.shape[1]), complex)
        np.exp((1j / n) * hs, out=z[:, 0])
        for k in range(1, n):
            np.multiply(z[:, k - 1], z[:, 0], out=z[:, k])
        t = z.imag
        q, g = t * t, t * z.real
        part, tmp = np.empty_like(q), np.empty_like(q)
        for c in range(3):
            np.multiply(q, b[:, None, 0, c], out=part)
            np.multiply(g, b[:, None, 1, c], out=tmp)
            part += tmp
            part += b[:, None, 2, c]
            flat[a : a + _CHUNK, 1:, c] = part.reshape(s * n, -1).T
    return out


def _points_one(floored: FloatArray, basis: FloatArray, tiled: FloatArray, n: int, s: int
                ) -> FloatArray:
    """`_points` of one configuration, tiled = the fractions repeated for each section.
    (numpy ufuncs get positional outputs: faster on tiny arrays.)"""
    a = floored.repeat(n) * tiled
    w = np.empty((3, s * n))
    t = np.sin(a, w[0])
    c = np.cos(a, w[1])
    np.multiply(c, t, c)
    np.multiply(t, t, t)
    w[2] = 1.0
    out = np.zeros((s * n + 1, 3))
    np.matmul(w.reshape(3, s, n).transpose(1, 2, 0), basis, out[1:].reshape(s, n, 3))
    return out


def _sensors(base: Frame | None, arc: Any, tx: Any, ty: Any, h: Any, hs: Any, sm: _SensorModel,
             xp: Any) -> tuple[list, list]:
    """Origins and axes of the sensors on the distal section (base: its base frame), as
    flat component lists [x0, y0, z0, x1, ...]."""
    u = sm.fraction
    r, p = _arc_frame(arc, tx, ty, xp.sin(u * hs) / hs, xp.cos(u * h))
    if base is not None:
        r, p = _compose(*base, r, p)
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
    px, py, pz = p
    origins, axes = [], []
    for x, y in sm.offset:
        origins += (px + r0 * x + r1 * y, py + r3 * x + r4 * y, pz + r6 * x + r7 * y)
    for a, b, c in sm.axis:
        axes += (r0 * a + r1 * b + r2 * c, r3 * a + r4 * b + r5 * c, r6 * a + r7 * b + r8 * c)
    return origins, axes


# ---------------------------------------------------------------- the slack QP


def _route_violations(y: list[float], p: list[float], m: _Model) -> list[float]:
    """(K2) and the spring bounds as N z - b, from y = (l_j - L_j, tx_j, ty_j)_j: how
    much longer than commanded each tendon is, how far below solid and above rest each
    section is."""
    c0 = c1 = c2 = 0.0  # path changes along each route
    out = []
    for b, d0, d1, d2, e0, e1, e2 in m.route_rows:
        dl, x, z = y[b], y[b + 1], y[b + 2]
        c0 += dl - d0 * x - e0 * z
        c1 += dl - d1 * x - e1 * z
        c2 += dl - d2 * x - e2 * z
        out += (c0 + p[b], c1 + p[b + 1], c2 + p[b + 2])
    dls = y[0::3]
    out += [-dl - t for dl, t in zip(dls, m.qp_travel, strict=True)]
    return out + dls


def _without(inv: list[list[float]], mult: list[float], drop: int) -> list[list[float]]:
    """Deflation: the inverse of a Gram matrix without row and column `drop`, from its
    inverse. `mult` (in place), the multipliers of an equality-constrained minimum with
    that active set, become those without constraint `drop`: u - u_q inv[:, q] / inv[q, q]."""
    pivot = inv.pop(drop)
    f = 1.0 / pivot[drop]
    del pivot[drop]
    out = []
    for row in inv:
        g = row.pop(drop) * f
        out.append([v - g * pv for v, pv in zip(row, pivot, strict=True)])
    if mult:
        g = mult.pop(drop) * f
        mult[:] = [mu - g * pv for mu, pv in zip(mult, pivot, strict=True)]
    return out


def _qp(p: list[float], m: _Model) -> tuple[list[float], list[float], list[bool], list[bool]]:
    """Least-energy shape (K3) under (K2) and solid <= l <= L, for one pull vector.

    Goldfarb & Idnani's dual active-set method (Math. Programming 27, 1983) on the scaled
    problem min 0.5 |z|^2 s.t. N z <= b: start from a dual-feasible active set (the
    tendons that pull when all are taut), add the most violated constraint, stepping in
    primal and dual until it holds and dropping any active constraint whose multiplier
    reaches zero on the way. Exact in finitely many steps; the inverse Gram matrix of the
    active normals is kept up to date by bordering and deflation. Pulls beyond what the
    solid springs allow (the w-weighted pull of section J's tendons above the spring
    travel of sections 0..J) are first reduced to the nearest attainable ones; those
    tendons stay short of their command.

    Returns y = (l_j - L_j, tx_j, ty_j)_j, the 9 tensions, slack and clamped flags.
    """
    s, w = m.sections, m.weights
    ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    q = list(p)
    for j in range(s):
        b = 3 * j
        excess = w[0] * q[b] + w[1] * q[b + 1] + w[2] * q[b + 2] - m.capacity[j]
        if excess > 0.0:
            for k in range(ROUTES):
                q[b + k] -= excess * w[k] / ww
    rows, gram, unscale = m.qp_rows, m.qp_gram, m.qp_unscale
    tol = 1e-12 * (1.0 + max(map(abs, q)))  # mm: (K2) holds to rounding
    # Start from every tendon taut, letting go of the one that pushes most until none
    # does: a dual-feasible active set near the solution (the springs at free length, the
    # unconstrained minimum, would do too, but are far).
    active = list(range(3 * s))
    inv = [list(row) for row in m.qp_taut_inverse]
    held = [a + b for a, b in zip(q, m.qp_free_path, strict=True)]  # b - N z_free
    mult = [sum(map(mul, row, held)) for row in inv]  # the all-taut tensions
    while active:
        drop = min(range(len(mult)), key=mult.__getitem__)
        if mult[drop] >= 0.0:
            break
        inv = _without(inv, mult, drop)
        del active[drop]
    z = [0.0] * len(unscale)
    for a, mu in zip(active, mult, strict=True):
        z = [x - mu * v for x, v in zip(z, rows[a], strict=True)]
    for _ in range(_MAX_QP_STEPS):
        y = [a * b + c for a, b, c in zip(z, unscale, m.qp_free, strict=True)]
        viol = _route_violations(y, q, m)
        vi = max(viol)
        if vi <= tol:
            break
        i = viol.index(vi)
        n, gi = rows[i], gram[i]
        ui = 0.0
        while True:
            g = [gi[a] for a in active]
            r = [sum(map(mul, row, g)) for row in inv]
            dp = list(n)
            for ra, a in zip(r, active, strict=True):
                dp = [x - ra * v for x, v in zip(dp, rows[a], strict=True)]
            dd = sum(map(mul, dp, dp))
            t2 = vi / dd if dd > 1e-13 * gi[i] else math.inf
            t1, drop = math.inf, -1
            for idx, ra in enumerate(r):
                if ra > 1e-12 and mult[idx] < t1 * ra:
                    t1, drop = mult[idx] / ra, idx
            if t2 <= t1:
                if t2 == math.inf:
                    raise RuntimeError("tendril.kinematics: infeasible tendon QP")
                z = [a - t2 * b for a, b in zip(z, dp, strict=True)]
                mult = [mu - t2 * ra for mu, ra in zip(mult, r, strict=True)]
                mult.append(ui + t2)
                f = 1.0 / dd
                inv = [[v + ra * rb * f for v, rb in zip(row, r, strict=True)] + [-ra * f]
                       for row, ra in zip(inv, r, strict=True)]
                inv.append([-ra * f for ra in r] + [f])
                active.append(i)
                break
            z = [a - t1 * b for a, b in zip(z, dp, strict=True)]
            mult = [mu - t1 * ra for mu, ra in zip(mult, r, strict=True)]
            ui += t1
            vi -= t1 * dd
            mult.pop(drop)
            inv = _without(inv, [], drop)
            del active[drop]
    else:
        raise RuntimeError("tendril.kinematics: tendon QP did not converge")
    y = [a * b + c for a, b, c in zip(z, unscale, m.qp_free, strict=True)]
    tension = [0.0] * (3 * s)
    for a, mu in zip(active, mult, strict=True):
        if a < 3 * s:
            tension[a] = mu
    final = _route_violations(y, p, m)
    slack = [v < -LENGTH_TOL_MM for v in final[: 3 * s]]
    clamped = [v > -LENGTH_TOL_MM for v in final[3 * s : 4 * s]]
    return y, tension, slack, clamped


# ---------------------------------------------------------------- shapes


def _shape_one(p: list[float], m: _Model) -> tuple[list, list, list, list, list, list]:
    """One configuration on floats: lengths, theta_x, theta_y, tensions, slack, clamped."""
    dl, tx, ty, tension = _taut(p, m)
    if (min(tension) >= -TENSION_TOL_N and max(dl) <= LENGTH_TOL_MM
            and all(map(le, m.dl_min, dl))):
        clamped = [d <= lo + 2.0 * LENGTH_TOL_MM for d, lo in zip(dl, m.dl_min, strict=True)]
        slack = [False] * len(p)
    else:
        y, tension, slack, clamped = _qp(p, m)
        dl, tx, ty = y[0::3], y[1::3], y[2::3]
    return [r + d for r, d in zip(m.rest, dl, strict=True)], tx, ty, tension, slack, clamped


def _shape_many(pull: FloatArray, m: _Model) -> tuple[FloatArray, ...]:
    """(B, 9) pulls -> batch-last (S, B) lengths, theta_x, theta_y, (9, B) tensions,
    slack, (S, B) clamped: the closed form for every row, the QP for those that need it."""
    dl, tx, ty, tension = (np.stack(c) for c in _taut(pull.T, m))
    lo = np.asarray(m.dl_min)[:, None]
    ok = (tension.min(axis=0) >= -TENSION_TOL_N) & ((dl >= lo) & (dl <= LENGTH_TOL_MM)).all(0)
    clamped = dl <= lo + 2.0 * LENGTH_TOL_MM
    slack = np.zeros(tension.shape, bool)
    for b in np.flatnonzero(~ok):
        y, tension[:, b], slack[:, b], clamped[:, b] = _qp(pull[b].tolist(), m)
        dl[:, b], tx[:, b], ty[:, b] = y[0::3], y[1::3], y[2::3]
    return dl + np.asarray(m.rest)[:, None], tx, ty, tension, slack, clamped


def _shape_fields(length: Any, tx: Any, ty: Any, tension: Any, slack: Any, clamped: Any
                  ) -> list[np.ndarray]:
    """The Shape fields, batch-last; +0.0 makes the plane of a straight section 0, not -pi."""
    return [length, np.hypot(tx, ty) / length, np.arctan2(ty + 0.0, tx + 0.0), slack, clamped,
            tension]


def _as_shape(length: Any, tx: Any, ty: Any, tension: Any, slack: Any, clamped: Any,
              lead: tuple[int, ...]) -> Shape:
    """A Shape of (*lead, k) arrays from batch-last (k, B) ones."""
    return Shape(*(np.ascontiguousarray(a.T).reshape((*lead, a.shape[0]))
                   for a in _shape_fields(length, tx, ty, tension, slack, clamped)))


def _batch(pull: ArrayLike) -> tuple[FloatArray, tuple[int, ...]]:
    pull = np.asarray(pull, float)
    return pull.reshape(-1, pull.shape[-1]), pull.shape[:-1]


def shape_from_pulls(pull_mm: ArrayLike, robot: Robot) -> Shape:
    """The arm's shape under pulls (..., 9): the all-taut closed form where it is the
    solution (tensions >= 0, solid <= l <= L), else the least-energy QP (K3)."""
    flat, lead = _batch(pull_mm)
    return _as_shape(*_shape_many(flat, _model(robot)), lead)


def _bend_vectors(shape: Shape) -> tuple[FloatArray, FloatArray, FloatArray]:
    arc = np.asarray(shape.length_mm, float)
    theta = np.asarray(shape.curvature_per_mm, float) * arc
    phi = np.asarray(shape.plane_rad, float)
    return arc, theta * np.cos(phi), theta * np.sin(phi)


def _segments(arc: FloatArray, tx: FloatArray, ty: FloatArray, m: _Model) -> FloatArray:
    """(K1): (..., S, 3) segment lengths."""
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
    """(..., 9) the longest path each tendon allows: the right side of (K2)."""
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


def pulls_for_tensions(tension_n: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) pulls whose all-taut shape holds tendon tensions (..., 9) in equilibrium,
    the inverse of the tension map: with every tension >= 0 and each section's springs
    between solid and rest length (its carried tensions sum to at least the preload),
    `shape_from_pulls` of the result is on its all-taut path with these tensions."""
    m = _model(robot)
    lam = np.asarray(tension_n, float)
    lam = lam.reshape((*lam.shape[:-1], m.sections, ROUTES))
    carried = np.cumsum(lam[..., ::-1, :], axis=-2)[..., ::-1, :]
    kb = np.asarray(m.k_bend)
    length = np.asarray(m.rest) + (m.preload - carried.sum(axis=-1)) / m.k_axial
    tx = (np.asarray(m.route_dc) * carried).sum(axis=-1) / kb
    ty = (np.asarray(m.route_ds) * carried).sum(axis=-1) / kb
    return pulls_for_segments(_segments(length, tx, ty, m), robot)


# ---------------------------------------------------------------- eq. (1), routing, alpha


def curvature_from_lengths(lengths_mm: ArrayLike, offset_mm: ArrayLike) -> FloatArray:
    """Paper eq. (1) with d the tendons' radial offset (DESIGN 2), routes 120 deg apart:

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
    segment of section j is shortened by pull[j, k] - pull[j-1, k] (DESIGN 1)."""
    pull = np.asarray(pull_mm, float)
    p = pull.reshape((*pull.shape[:-1], robot.sections, ROUTES))
    return robot.section_length_mm - np.diff(p, axis=-2, prepend=0.0)


def pulls_for_segments(segment_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) pulls commanding segment lengths (..., S, 3): inverse of `segment_lengths`."""
    seg = np.asarray(segment_mm, float)
    pull = np.cumsum(robot.section_length_mm - seg, axis=-2)
    return pull.reshape((*seg.shape[:-2], -1))


def alpha(pull_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., S) proportional-resistance gain clip(kappa_j / kappa_max_j, 0, 1) (DESIGN 2),
    kappa_j from eq. (1) on section j's commanded segment lengths."""
    m = _model(robot)
    kappa = curvature_from_lengths(segment_lengths(pull_mm, robot), np.asarray(m.offset))
    return np.clip(kappa / m.kappa_max, 0.0, 1.0)


# ---------------------------------------------------------------- frames and points


def _geometry(arc: FloatArray, tx: FloatArray, ty: FloatArray, count: int
              ) -> tuple[list, list, list, list]:
    """`_chain` on batch-last (S, ...) arrays."""
    return _chain(arc, tx, ty, _NUMPY, count)


def _shape_states(shape: Shape) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Batch-last (S, ...) l, theta_x, theta_y of a Shape."""
    arc, tx, ty = _bend_vectors(shape)
    return (np.ascontiguousarray(np.moveaxis(arc, -1, 0)),
            np.ascontiguousarray(np.moveaxis(tx, -1, 0)),
            np.ascontiguousarray(np.moveaxis(ty, -1, 0)))


def _backbone(floored: list, basis: list, u: FloatArray, out: FloatArray | None = None
              ) -> FloatArray:
    b = np.stack(basis)
    return _points(np.stack(floored), b.reshape((len(floored), 3, 3, *b.shape[1:])), u, out)


def _check(shape: Shape, robot: Robot) -> Shape:
    if np.shape(shape.length_mm)[-1:] != (robot.sections,):
        raise ValueError(f"shape has {np.shape(shape.length_mm)[-1:]} sections, the robot "
                         f"{robot.sections}")
    return shape


def section_frames(shape: Shape, robot: Robot) -> FloatArray:
    """(..., S+1, 4, 4) homogeneous frames: the base, then each section's end (K4)."""
    ends = _geometry(*_shape_states(_check(shape, robot)), robot.sections)[0]
    lead = np.shape(shape.length_mm)[:-1]
    out = np.zeros((*lead, len(ends) + 1, 4, 4))
    out[..., 3, 3] = 1.0
    out[..., 0, :3, :3] = np.eye(3)
    for j, (r, p) in enumerate(ends, start=1):
        out[..., j, :3, :3] = np.stack(r, axis=-1).reshape((*lead, 3, 3))
        out[..., j, :3, 3] = np.stack(p, axis=-1)
    return out


def backbone_points(shape: Shape, robot: Robot, points_per_section: int = 10) -> FloatArray:
    """(..., S * points_per_section + 1, 3) the backbone: the base, then the points at
    arc fractions 1/n, 2/n .. 1 of each section (K4)."""
    _, _, floored, basis = _geometry(*_shape_states(_check(shape, robot)), robot.sections - 1)
    return _backbone(floored, basis, _fractions(points_per_section))


def body_radius_mm(robot: Robot, points_per_section: int = 10) -> FloatArray:
    """(S * points_per_section + 1,) the arm's outer radius at each backbone point: the arm
    as a tube around `backbone_points`."""
    radius = np.repeat(np.asarray(robot.outer_diameter_mm) / 2.0, points_per_section)
    return np.concatenate([radius[:1], radius])


def disc_centres(shape: Shape, robot: Robot) -> FloatArray:
    """(..., S * units_per_section + 1, 3) the plate centres, base plate first."""
    return backbone_points(shape, robot, robot.units_per_section)


def tip_position(shape: Shape, robot: Robot) -> FloatArray:
    """(..., 3) centre of the tip plate."""
    ends = _geometry(*_shape_states(_check(shape, robot)), robot.sections)[0]
    return np.stack(ends[-1][1], axis=-1)


def sensor_poses(shape: Shape, robot: Robot, sensors: Sensors) -> tuple[FloatArray, FloatArray]:
    """Origins (..., n, 3) and unit optical axes (..., n, 3) of the sensors.

    Sensor i sits on the distal section at arc position along_section_mm (measured at
    rest: it rides on its plate as the spring compresses), at radius mount_radius_mm and
    azimuth azimuth_deg[i] in the local cross-section (measured like the routes); its
    axis is tilted by tilt_deg[i] from the local tangent toward the outward radius.
    """
    arc, tx, ty = _shape_states(_check(shape, robot))
    ends, half, floored, _ = _geometry(arc, tx, ty, robot.sections - 1)
    origins, axes = _sensors(ends[-1] if ends else None, arc[-1], tx[-1], ty[-1], half[-1],
                             floored[-1], _sensor_model(robot, sensors), _NUMPY)
    return _stack_vectors(origins), _stack_vectors(axes)


def _stack_vectors(components: list) -> FloatArray:
    """[x0, y0, z0, x1, ...] arrays (...,) -> (..., n, 3)."""
    out = np.stack(components, axis=-1)
    return out.reshape((*out.shape[:-1], len(components) // 3, 3))


def bend_angle(shape: Shape) -> tuple[FloatArray, FloatArray]:
    """The whole arm's bending angle, between the base z and tip z axes (...,), and each
    section's bending angle kappa_j l_j (..., S)."""
    arc, tx, ty = _shape_states(shape)
    r = _geometry(arc, tx, ty, len(arc))[0][-1][0]
    return np.arctan2(np.hypot(r[2], r[5]), r[8]), shape.bend_rad


# ---------------------------------------------------------------- the forward call


def forward(pull_mm: ArrayLike, robot: Robot, sensors: Sensors | None = None,
            points_per_section: int = 10) -> Forward:
    """Pulls (9,) or (..., 9) -> shape, backbone, tip and sensor poses, in one pass.

    One pull vector runs the formulas on Python floats; a batch runs them on arrays,
    with the QP only for the rows that need it.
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
