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

    E = sum_j 0.5 EI / L_j |theta_j|^2 + 0.5 k_ax (l_j - L_j)^2                     (K3)

subject to (K2) and solid_j <= l_j <= L_j: a strictly convex QP in 9 variables, solved
exactly by a dual active-set method (`_qp`). A taut tendon's tension is the KKT
multiplier of its (K2); the all-taut closed form is the QP's solution exactly when
those tensions are >= 0 and the springs are within solid..rest, which is checked first.

Frames are the constant-curvature arcs of Webster & Jones (2010, section 3) without
twist: rotation Rz(phi) Ry(theta) Rz(-phi). Written with h = |theta| / 2,
sigma = sin(u h) / h and c = cos(u h), the frame at arc fraction u of a section is

    R(u) = I + sigma c [n]_x - 0.5 sigma^2 (|theta|^2 I - theta theta^T) ...        (K4)
    p(u) = l (0.5 sigma^2 theta_x, 0.5 sigma^2 theta_y, sigma c)

(in full in `_arc_frame`), with n = (-theta_y, theta_x, 0) the bending axis times
|theta|: exact and smooth through theta = 0, with neither a 1 - cos cancellation
nor a division by a vanishing angle (below 1e-150 rad, sin(u h) / h = u exactly).

Everything is vectorised over leading batch dimensions. The formulas are written once
on components and run on Python floats for a single configuration (`forward` with one
pull vector, many times faster than numpy on arrays of three) or on numpy arrays.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from operator import mul
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tendril.config import ROUTES, Robot, Sensors

TENSION_TOL_N = 1e-9
"""A tendon tension above -TENSION_TOL_N is no push: the tendon is taut. (Zero pulls give
zero tensions: the preloaded spring holds every tendon just taut.)"""
LENGTH_TOL_MM = 1e-9
"""A tendon shorter than its commanded path by more than this is slack; a section within
this of its solid length is clamped."""

_TINY = 1e-150
"""Floor of the half bend angle h in sin(u h) / h; its square is still a normal float."""
_MAX_QP_STEPS = 200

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
    """(..., 9) tendon tension, the KKT multiplier of its (K2); 0 when slack."""

    @property
    def bend_rad(self) -> FloatArray:
        """(..., S) each section's bending angle kappa_j l_j."""
        return self.curvature_per_mm * self.length_mm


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
        self.k_axial = float(robot.axial_stiffness_n_per_mm)
        self.k_bend = tuple(robot.bending_stiffness_nmm2 / length for length in self.rest)
        self.solid = tuple(robot.solid_length_ratio * length for length in self.rest)
        self.dl_min = tuple(sd - r - LENGTH_TOL_MM for sd, r in zip(self.solid, self.rest,
                                                                      strict=True))
        self.kappa_max = np.asarray(robot.kappa_max_per_mm, float)
        self.route_dc = tuple(tuple(d * c for c in self.cos_b) for d in self.offset)
        self.route_ds = tuple(tuple(d * sn for sn in self.sin_b) for d in self.offset)
        self.paths = np.repeat(np.cumsum(self.rest), ROUTES)
        """(9,) the path of each tendon at rest."""
        # The QP (K3) in y = (l_j - L_j, tx_j, ty_j)_j, scaled to z = sqrt(H) y:
        # min 0.5 |z|^2 s.t. N z <= b; rows: 9 tendons (K2), S solid, S rest bounds.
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
        self.qp_rows = tuple(tuple(r) for r in rows.tolist())
        self.qp_gram = tuple(tuple(r) for r in (rows @ rows.T).tolist())
        self.qp_travel = tuple(r - sd for r, sd in zip(self.rest, self.solid, strict=True))
        cap = np.cumsum(self.qp_travel)
        self.capacity = tuple((cap - 1e-9 * (1.0 + cap)).tolist())
        """Largest w-weighted pull of section J's tendons that the solid springs of
        sections 0..J allow (less a hair, so that the QP stays feasible)."""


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
def _sensor_model(robot: Robot, sensors: Sensors) -> _SensorModel:
    return _SensorModel(robot, sensors)


@functools.lru_cache(maxsize=16)
def _fractions(points_per_section: int) -> FloatArray:
    if points_per_section < 1:
        raise ValueError("points_per_section must be at least 1")
    return np.arange(1, points_per_section + 1) / points_per_section


# ---------------------------------------------------------------- formulas (floats or arrays)


def _taut(p: Any, m: _Model) -> tuple[list, list, list, list]:
    """Section states and tendon tensions with every tendon taut (DESIGN 1, K1, K3).

    p: the 9 pulls (floats, or arrays of one shape). Returns per section l - L, theta_x,
    theta_y and the 9 tensions. The route-k segment of section j carries the tension of
    every tendon J >= j on route k, and at equilibrium grad E = A^T (carried tensions).
    """
    dl, tx, ty, carried = [], [], [], []
    k_axial = m.k_axial
    for j in range(m.sections):
        b = 3 * j
        if j:
            s0, s1, s2 = p[b] - p[b - 3], p[b + 1] - p[b - 2], p[b + 2] - p[b - 1]
        else:
            s0, s1, s2 = p[0], p[1], p[2]
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = m.ainv[j]
        y0 = -(a00 * s0 + a01 * s1 + a02 * s2)
        y1 = -(a10 * s0 + a11 * s1 + a12 * s2)
        y2 = -(a20 * s0 + a21 * s1 + a22 * s2)
        kb = m.k_bend[j]
        g0, g1, g2 = k_axial * y0, kb * y1, kb * y2
        carried.append((-(a00 * g0 + a10 * g1 + a20 * g2), -(a01 * g0 + a11 * g1 + a21 * g2),
                        -(a02 * g0 + a12 * g1 + a22 * g2)))
        dl.append(y0)
        tx.append(y1)
        ty.append(y2)
    tension: list = []
    for j in range(m.sections - 1):
        (c0, c1, c2), (n0, n1, n2) = carried[j], carried[j + 1]
        tension += (c0 - n0, c1 - n1, c2 - n2)
    tension += carried[-1]
    return dl, tx, ty, tension


def _arc_frame(l: Any, tx: Any, ty: Any, sig: Any, cu: Any) -> Frame:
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
        (l * tx * q, l * ty * q, l * g),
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


def _chain(l: Any, tx: Any, ty: Any, xp: Any, count: int) -> tuple[list, list, list]:
    """World frames of the ends of the first `count` sections; each section's h = |theta|/2
    and h floored at _TINY."""
    ends: list[Frame] = []
    half, floored = [], []
    for j in range(len(l)):
        h = 0.5 * xp.hypot(tx[j], ty[j])
        hs = xp.maximum(h, _TINY)
        half.append(h)
        floored.append(hs)
        if j < count:
            frame = _arc_frame(l[j], tx[j], ty[j], xp.sin(hs) / hs, xp.cos(h))
            ends.append(_compose(*ends[-1], *frame) if j else frame)
    return ends, half, floored


def _basis(base: Frame | None, l: Any, tx: Any, ty: Any, hs: Any) -> tuple:
    """A section's backbone in world coordinates is p(u) = O + t^2 E + t c Z with
    t = sin(u hs), c = cos(u h) (K4 with sigma = t / hs). Returns E, Z, O (9 components);
    base is the section's base frame, None for the arm's base."""
    e = 0.5 * l / (hs * hs)
    z = l / hs
    if base is None:
        zero = 0.0 * l
        return (e * tx, e * ty, zero, zero, zero, z, zero, zero, zero)
    r, o = base
    return (e * (tx * r[0] + ty * r[1]), e * (tx * r[3] + ty * r[4]), e * (tx * r[6] + ty * r[7]),
            z * r[2], z * r[5], z * r[8], o[0], o[1], o[2])


def _points(angles: FloatArray, basis: FloatArray, u: FloatArray) -> FloatArray:
    """Backbone (..., S n + 1, 3) from angles (..., 2S) = (hs_j..., h_j...) and bases
    (..., S, 3, 3) of `_basis`, at arc fractions u (n,); the base point first."""
    s = basis.shape[-3]
    ang = angles[..., None] * u
    t = np.sin(ang[..., :s, :])
    w = np.empty((3, *t.shape))
    np.multiply(t, t, out=w[0])
    np.multiply(t, np.cos(ang[..., s:, :]), out=w[1])
    w[2] = 1.0
    lead = angles.shape[:-1]
    out = np.zeros((*lead, s * len(u) + 1, 3))
    np.matmul(w.transpose((*range(1, w.ndim), 0)), basis,
              out=out[..., 1:, :].reshape((*lead, s, len(u), 3)))
    return out


def _sensors(base: Frame | None, l: Any, tx: Any, ty: Any, h: Any, hs: Any, sm: _SensorModel,
             xp: Any) -> tuple[list, list]:
    """Origins and axes of the sensors on the distal section (base: its base frame)."""
    u = sm.fraction
    r, p = _arc_frame(l, tx, ty, xp.sin(u * hs) / hs, xp.cos(u * h))
    if base is not None:
        r, p = _compose(*base, r, p)
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
    origins = [(p[0] + r0 * x + r1 * y, p[1] + r3 * x + r4 * y, p[2] + r6 * x + r7 * y)
               for x, y in sm.offset]
    axes = [(r0 * a + r1 * b + r2 * c, r3 * a + r4 * b + r5 * c, r6 * a + r7 * b + r8 * c)
            for a, b, c in sm.axis]
    return origins, axes


# ---------------------------------------------------------------- the slack QP


def _route_violations(y: list[float], p: list[float], m: _Model) -> list[float]:
    """(K2) and the spring bounds as N z - b, from y = (l_j - L_j, tx_j, ty_j)_j."""
    s = m.sections
    out = [0.0] * (5 * s)
    for k in range(ROUTES):
        path = 0.0
        for j in range(s):
            b = 3 * j
            path += y[b] - m.route_dc[j][k] * y[b + 1] - m.route_ds[j][k] * y[b + 2]
            out[b + k] = path + p[b + k]
    for j in range(s):
        out[3 * s + j] = -y[3 * j] - m.qp_travel[j]
        out[4 * s + j] = y[3 * j]
    return out


def _qp(p: list[float], m: _Model) -> tuple[list[float], list[float], list[bool], list[bool]]:
    """Least-energy shape (K3) under (K2) and solid <= l <= L, for one pull vector.

    Goldfarb & Idnani's dual active-set method (Math. Programming 27, 1983) on the scaled
    problem min 0.5 |z|^2 s.t. N z <= b: start at the unconstrained minimum (the straight
    rest arm); add the most violated constraint, stepping in primal and dual until it
    holds and dropping any active constraint whose multiplier reaches zero on the way.
    Exact in finitely many steps; the inverse Gram matrix of the active normals is kept
    up to date by bordering. Pulls beyond what the solid springs allow (the w-weighted
    pull of section J's tendons above the spring travel of sections 0..J) are first
    reduced to the nearest attainable ones; those tendons stay short of their command.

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
    z = [0.0] * len(unscale)
    active: list[int] = []
    mult: list[float] = []
    inv: list[list[float]] = []
    for _ in range(_MAX_QP_STEPS):
        viol = _route_violations([a * b for a, b in zip(z, unscale, strict=True)], q, m)
        vi = max(viol)
        if vi <= 1e-12:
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
            pivot = inv[drop]
            f = 1.0 / pivot[drop]
            inv = [[v - row[drop] * pv * f for c, (v, pv) in enumerate(zip(row, pivot))
                    if c != drop] for a, row in enumerate(inv) if a != drop]
            del active[drop], mult[drop]
    else:
        raise RuntimeError("tendril.kinematics: tendon QP did not converge")
    y = [a * b for a, b in zip(z, unscale, strict=True)]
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
    if min(tension) >= -TENSION_TOL_N and all(
        lo <= d <= LENGTH_TOL_MM for lo, d in zip(m.dl_min, dl, strict=True)
    ):
        clamped = [d <= lo + 2.0 * LENGTH_TOL_MM for lo, d in zip(m.dl_min, dl, strict=True)]
        slack = [False] * len(p)
    else:
        y, tension, slack, clamped = _qp(p, m)
        dl, tx, ty = y[0::3], y[1::3], y[2::3]
    return [r + d for r, d in zip(m.rest, dl, strict=True)], tx, ty, tension, slack, clamped


def _shape_many(pull: FloatArray, m: _Model) -> tuple[FloatArray, ...]:
    """(B, 9) pulls -> (B, S) lengths, theta_x, theta_y; (B, 9) tensions, slack;
    (B, S) clamped. The closed form for all rows, the QP for the rows that need it."""
    dl, tx, ty, tension = _taut([pull[:, i] for i in range(pull.shape[1])], m)
    dl = np.stack(dl, axis=-1)
    tx, ty = np.stack(tx, axis=-1), np.stack(ty, axis=-1)
    tension = np.stack(tension, axis=-1)
    lo = np.asarray(m.dl_min)
    ok = (tension.min(axis=-1) >= -TENSION_TOL_N) & ((dl >= lo) & (dl <= LENGTH_TOL_MM)).all(-1)
    clamped = dl <= lo + 2.0 * LENGTH_TOL_MM
    slack = np.zeros(pull.shape, bool)
    for b in np.flatnonzero(~ok):
        y, tension[b], slack[b], clamped[b] = _qp(pull[b].tolist(), m)
        dl[b], tx[b], ty[b] = y[0::3], y[1::3], y[2::3]
    return dl + np.asarray(m.rest), tx, ty, tension, slack, clamped


def _as_shape(length: Any, tx: Any, ty: Any, tension: Any, slack: Any, clamped: Any) -> Shape:
    """A Shape from arrays; +0.0 makes the plane of a straight section 0, not -pi."""
    return Shape(length, np.hypot(tx, ty) / length, np.arctan2(ty + 0.0, tx + 0.0), slack,
                 clamped, tension)


def _batch(pull: ArrayLike) -> tuple[FloatArray, tuple[int, ...]]:
    pull = np.asarray(pull, float)
    return pull.reshape(-1, pull.shape[-1]), pull.shape[:-1]


def _unbatch(a: np.ndarray, lead: tuple[int, ...]) -> np.ndarray:
    return a.reshape((*lead, *a.shape[1:]))


def shape_from_pulls(pull_mm: ArrayLike, robot: Robot) -> Shape:
    """The arm's shape under pulls (..., 9): the all-taut closed form where it is the
    solution (tensions >= 0, solid <= l <= L), else the least-energy QP (K3)."""
    flat, lead = _batch(pull_mm)
    parts = _shape_many(flat, _model(robot))
    return _as_shape(*(_unbatch(a, lead) for a in parts))


def _bend_vectors(shape: Shape) -> tuple[FloatArray, FloatArray, FloatArray]:
    l = np.asarray(shape.length_mm, float)
    theta = np.asarray(shape.curvature_per_mm, float) * l
    phi = np.asarray(shape.plane_rad, float)
    return l, theta * np.cos(phi), theta * np.sin(phi)


def _segments(l: FloatArray, tx: FloatArray, ty: FloatArray, m: _Model) -> FloatArray:
    """(K1): (..., S, 3) segment lengths."""
    dc, ds = np.asarray(m.route_dc), np.asarray(m.route_ds)
    return l[..., None] - dc * tx[..., None] - ds * ty[..., None]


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
    l = np.asarray(length_mm, float)
    theta = np.asarray(curvature_per_mm, float) * l
    phi = np.asarray(plane_rad, float)
    seg = _segments(l, theta * np.cos(phi), theta * np.sin(phi), _model(robot))
    return pulls_for_segments(seg, robot)


def pulls_for_tensions(tension_n: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) pulls whose all-taut shape holds tendon tensions (..., 9) in equilibrium,
    the inverse of the tension map: with every tension >= 0 (and the springs above solid)
    `shape_from_pulls` of the result is on its all-taut path with these tensions."""
    m = _model(robot)
    lam = np.asarray(tension_n, float)
    lam = lam.reshape((*lam.shape[:-1], m.sections, ROUTES))
    carried = np.cumsum(lam[..., ::-1, :], axis=-2)[..., ::-1, :]
    kb = np.asarray(m.k_bend)
    length = np.asarray(m.rest) - carried.sum(axis=-1) / m.k_axial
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


def _columns(a: FloatArray) -> list[FloatArray]:
    return [a[..., j] for j in range(a.shape[-1])]


def _geometry(l: FloatArray, tx: FloatArray, ty: FloatArray, count: int
              ) -> tuple[list, list, list, list, list, list]:
    """The numpy chain: per-section components and the world ends of `count` sections."""
    lc, txc, tyc = _columns(l), _columns(tx), _columns(ty)
    ends, half, floored = _chain(lc, txc, tyc, _NUMPY, count)
    return ends, half, floored, lc, txc, tyc


def _backbone(ends: list, half: list, floored: list, lc: list, txc: list, tyc: list,
              u: FloatArray) -> FloatArray:
    s = len(lc)
    basis = [c for j in range(s)
             for c in _basis(ends[j - 1] if j else None, lc[j], txc[j], tyc[j], floored[j])]
    b = np.stack(basis, axis=-1)
    return _points(np.stack([*floored, *half], axis=-1), b.reshape((*b.shape[:-1], s, 3, 3)), u)


def _check(shape: Shape, robot: Robot) -> Shape:
    if np.shape(shape.length_mm)[-1:] != (robot.sections,):
        raise ValueError(f"shape has {np.shape(shape.length_mm)[-1:]} sections, the robot "
                         f"{robot.sections}")
    return shape


def section_frames(shape: Shape, robot: Robot) -> FloatArray:
    """(..., S+1, 4, 4) homogeneous frames: the base, then each section's end (K4)."""
    ends = _geometry(*_bend_vectors(_check(shape, robot)), robot.sections)[0]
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
    geo = _geometry(*_bend_vectors(_check(shape, robot)), robot.sections - 1)
    return _backbone(*geo, _fractions(points_per_section))


def disc_centres(shape: Shape, robot: Robot) -> FloatArray:
    """(..., S * units_per_section + 1, 3) the plate centres, base plate first."""
    return backbone_points(shape, robot, robot.units_per_section)


def tip_position(shape: Shape, robot: Robot) -> FloatArray:
    """(..., 3) centre of the tip plate."""
    ends = _geometry(*_bend_vectors(_check(shape, robot)), robot.sections)[0]
    return np.stack(ends[-1][1], axis=-1)


def sensor_poses(shape: Shape, robot: Robot, sensors: Sensors) -> tuple[FloatArray, FloatArray]:
    """Origins (..., n, 3) and unit optical axes (..., n, 3) of the sensors.

    Sensor i sits on the distal section at arc position along_section_mm (measured at
    rest: it rides on its plate as the spring compresses), at radius mount_radius_mm and
    azimuth azimuth_deg[i] in the local cross-section (measured like the routes); its
    axis is tilted by tilt_deg[i] from the local tangent toward the outward radius.
    """
    ends, half, floored, lc, txc, tyc = _geometry(*_bend_vectors(_check(shape, robot)),
                                                  robot.sections - 1)
    origins, axes = _sensors(ends[-1] if ends else None, lc[-1], txc[-1], tyc[-1], half[-1],
                             floored[-1], _sensor_model(robot, sensors), _NUMPY)
    return _stack_vectors(origins), _stack_vectors(axes)


def _stack_vectors(vectors: list) -> FloatArray:
    """[(x, y, z) arrays (...,)] -> (..., n, 3)."""
    return np.stack([np.stack(v, axis=-1) for v in vectors], axis=-2)


def bend_angle(shape: Shape) -> tuple[FloatArray, FloatArray]:
    """The whole arm's bending angle, between the base z and tip z axes (...,), and each
    section's bending angle kappa_j l_j (..., S)."""
    l, tx, ty = _bend_vectors(shape)
    r = _geometry(l, tx, ty, l.shape[-1])[0][-1][0]
    return np.arctan2(np.hypot(r[2], r[5]), r[8]), shape.bend_rad


# ---------------------------------------------------------------- the forward call


def forward(pull_mm: ArrayLike, robot: Robot, sensors: Sensors | None = None,
            points_per_section: int = 10) -> Forward:
    """Pulls (9,) or (..., 9) -> shape, backbone, tip and sensor poses, in one pass.

    One pull vector runs the formulas on Python floats; a batch runs them on arrays,
    with the QP only for the rows that need it.
    """
    m = _model(robot)
    sm = _sensor_model(robot, sensors if sensors is not None else Sensors())
    u = _fractions(points_per_section)
    pull = np.asarray(pull_mm, float)
    if pull.ndim == 1:
        return _forward_one(pull.tolist(), m, sm, u)
    flat, lead = _batch(pull)
    length, tx, ty, tension, slack, clamped = _shape_many(flat, m)
    ends, half, floored, lc, txc, tyc = _geometry(length, tx, ty, m.sections - 1)
    points = _backbone(ends, half, floored, lc, txc, tyc, u)
    origins, axes = _sensors(ends[-1] if ends else None, lc[-1], txc[-1], tyc[-1], half[-1],
                             floored[-1], sm, _NUMPY)
    shape = _as_shape(*(_unbatch(a, lead) for a in (length, tx, ty, tension, slack, clamped)))
    return Forward(shape, _unbatch(points, lead), _unbatch(points[:, -1], lead),
                   _unbatch(_stack_vectors(origins), lead), _unbatch(_stack_vectors(axes), lead))


def _forward_one(p: list[float], m: _Model, sm: _SensorModel, u: FloatArray) -> Forward:
    """`forward` of one configuration: the same formulas on floats."""
    length, tx, ty, tension, slack, clamped = _shape_one(p, m)
    s = m.sections
    ends, half, floored = _chain(length, tx, ty, _MATH, s - 1)
    basis = [c for j in range(s)
             for c in _basis(ends[j - 1] if j else None, length[j], tx[j], ty[j], floored[j])]
    points = _points(np.array(floored + half), np.array(basis).reshape(s, 3, 3), u)
    origins, axes = _sensors(ends[-1] if ends else None, length[-1], tx[-1], ty[-1], half[-1],
                             floored[-1], sm, _MATH)
    values = np.array([*length, *(2.0 * h / x for h, x in zip(half, length, strict=True)),
                       *(math.atan2(b + 0.0, a + 0.0) for a, b in zip(tx, ty, strict=True)),
                       *tension])
    flags = np.array(slack + clamped)
    poses = np.array([origins, axes])
    shape = Shape(values[:s], values[s : 2 * s], values[2 * s : 3 * s], flags[: 3 * s],
                  flags[3 * s :], values[3 * s :])
    return Forward(shape, points, points[-1], poses[0], poses[1])
