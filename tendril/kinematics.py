"""The arm model: tendon pulls to section shapes, frames, backbone and sensor poses.

Piecewise constant curvature with tendon routing and no twist (DESIGN section 1).
Section j (0 = base) has arc length l_j and bend vector
theta_j = (theta_x, theta_y) = l_j kappa_j (cos phi_j, sin phi_j), phi_j being the
direction it bends toward. Its route-k tendon segment (hole offset d_j, route angle
beta_k) is

    seg_jk = l_j - d_j (theta_x cos beta_k + theta_y sin beta_k)                   (K1)

Tendon m = 3 J + k ends at the top of section J and runs along route k through
sections 0..J, so its path is sum_{j<=J} seg_jk; the motor allows at most

    sum_{j<=J} seg_jk <= sum_{j<=J} L_j - pull[J, k]                                (K2)

With every tendon taut, (K2) holds with equality: the shortening of section j's
route-k segment is pull[j, k] - pull[j-1, k] and (K1) inverts in closed form. Tendons
only pull, so in general the arm takes the shape of least spring energy

    E = sum_j 0.5 EI / L_j |theta_j|^2 + 0.5 k_ax (l_j - L_j)^2                     (K3)

subject to (K2) and solid_j <= l_j <= L_j: a strictly convex QP of 9 variables, solved
exactly by a dual active-set method. A taut tendon's tension is its KKT multiplier.

Frames follow Webster & Jones (2010), section 3: a constant-curvature arc bent by theta
in the plane phi, with the no-twist rotation Rz(phi) Ry(theta) Rz(-phi). With
h = |theta| / 2 and sigma_u = sin(u h) / h, the frame at arc fraction u of a section is

    R(u) = I + sigma_u cos(u h) [theta]_x - 0.5 sigma_u^2 [theta]_x^2 ...           (K4)
    p(u) = l (0.5 sigma_u^2 theta_x, 0.5 sigma_u^2 theta_y, sigma_u cos(u h))

(`_arc_frame` spells it out): exact and smooth through theta = 0, with no 1 - cos
cancellation and no division by a vanishing angle.

Everything is vectorised over leading batch dimensions. A single configuration runs
the same formulas on Python floats (`forward` with a (9,) pull), which is many times
faster than numpy on arrays of three.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tendril.config import ROUTES, Robot, Sensors

TENSION_TOL_N = 1e-9
"""A tendon tension above -TENSION_TOL_N is no push: the tendon is taut (zero pulls give
zero tension, physically a preloaded spring holding every tendon just taut)."""
LENGTH_TOL_MM = 1e-9
"""A tendon shorter than its commanded length by more than this is slack; a section
within this of its solid length is clamped."""

_TINY = 1e-150
"""Floor of the half bend angle in sigma = sin(u h) / h: below it sin(u h) / h = u exactly."""
_MAX_QP_STEPS = 500

_MATH = SimpleNamespace(sin=math.sin, cos=math.cos, hypot=math.hypot, maximum=max)
_NUMPY = SimpleNamespace(sin=np.sin, cos=np.cos, hypot=np.hypot, maximum=np.maximum)
"""The formulas below run on floats (`_MATH`) or on arrays (`_NUMPY`)."""

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class Shape:
    """The arm's shape: one entry per section (base to tip) and per tendon (motor order)."""

    length_mm: FloatArray
    """(..., S) arc length l_j."""
    curvature_per_mm: FloatArray
    """(..., S) curvature kappa_j >= 0."""
    plane_rad: FloatArray
    """(..., S) bending-plane angle phi_j, the direction the section bends toward."""
    slack: BoolArray
    """(..., 9) tendon shorter than its commanded length (it would have to push)."""
    clamped: BoolArray
    """(..., S) section pressed to its solid length."""
    tension_n: FloatArray
    """(..., 9) tendon tension: the KKT multiplier of its length constraint (K2)."""

    @property
    def bend_rad(self) -> FloatArray:
        """(..., S) bending angle of each section, kappa_j l_j."""
        return self.curvature_per_mm * self.length_mm


class Forward(NamedTuple):
    """Everything `forward` computes for one pull vector or a batch of them."""

    shape: Shape
    backbone_mm: FloatArray
    """(..., S * points_per_section + 1, 3) base point, then each section's points."""
    tip_mm: FloatArray
    """(..., 3)"""
    sensor_origin_mm: FloatArray
    """(..., n, 3)"""
    sensor_axis: FloatArray
    """(..., n, 3) unit optical axes."""


# ---------------------------------------------------------------- per-robot constants


class _Model:
    """Constants of one `Robot`, computed once."""

    def __init__(self, robot: Robot) -> None:
        s = self.sections = robot.sections
        self.rest = (robot.section_length_mm,) * s
        self.offset = tuple(float(d) for d in robot.tendon_offset_mm)
        self.cos_b = tuple(math.cos(b) for b in robot.route_angle_rad)
        self.sin_b = tuple(math.sin(b) for b in robot.route_angle_rad)
        if len(self.offset) != s or len(self.cos_b) != ROUTES:
            raise ValueError("tendon_offset_mm needs one value per section, 3 route angles")
        # (K1) for one section: seg = A (l, tx, ty), A = A0 diag(1, d, d).
        a0 = np.array([[1.0, -c, -sn] for c, sn in zip(self.cos_b, self.sin_b, strict=True)])
        if abs(np.linalg.det(a0)) < 1e-9:
            raise ValueError("route angles must span the cross-section")
        a0_inv = np.linalg.inv(a0)
        self.weights = a0_inv[0].copy()
        """l = w . seg: the arc length from the three segments (1/3 each at 120 degrees)."""
        if np.any(self.weights <= 0.0):
            raise ValueError("the routes must surround the backbone")
        self.ainv = tuple(
            tuple(float(v) for v in (np.diag([1.0, 1.0 / d, 1.0 / d]) @ a0_inv).ravel())
            for d in self.offset
        )
        """Per section, row-major A^-1: (l - L, tx, ty) = -A^-1 (segment shortenings)."""
        self.k_axial = float(robot.axial_stiffness_n_per_mm)
        self.k_bend = tuple(robot.bending_stiffness_nmm2 / length for length in self.rest)
        self.solid = tuple(robot.solid_length_ratio * length for length in self.rest)
        self.kappa_max = np.asarray(robot.kappa_max_per_mm, float)
        # The QP (K3) in y = (l_j - L_j, tx_j, ty_j)_j, scaled to z = sqrt(H) y:
        # min 0.5 |z|^2 s.t. N z <= b. Rows: 9 tendons (K2), S solid, S rest bounds.
        n = 3 * s
        hess = np.array([[self.k_axial, kb, kb] for kb in self.k_bend]).ravel()
        self.qp_unscale = 1.0 / np.sqrt(hess)
        g = np.zeros((n + 2 * s, n))
        for j in range(s):
            d = self.offset[j]
            for k in range(ROUTES):
                for tendon_section in range(j, s):
                    g[3 * tendon_section + k, 3 * j : 3 * j + 3] = (
                        1.0, -d * self.cos_b[k], -d * self.sin_b[k])
            g[n + j, 3 * j] = -1.0
            g[n + s + j, 3 * j] = 1.0
        self.qp_rows = g * self.qp_unscale
        self.qp_bound = np.array([r - sd for r, sd in zip(self.rest, self.solid, strict=True)]
                                 + [0.0] * s)
        cap = np.cumsum(self.qp_bound[:s])
        self.capacity = cap - 1e-9 * (1.0 + cap)
        """Largest w-weighted pull of a section's three tendons the solid springs allow."""
        # Routing: cumulative sums over sections, per route.
        self.route_paths = np.cumsum(np.array(self.rest)[:, None] * np.ones(ROUTES), axis=0)


_LAST_MODEL: tuple[Robot | None, _Model | None] = (None, None)


@functools.lru_cache(maxsize=32)
def _build_model(robot: Robot) -> _Model:
    return _Model(robot)


def _model(robot: Robot) -> _Model:
    global _LAST_MODEL
    last = _LAST_MODEL
    if last[0] is robot:
        return last[1]  # type: ignore[return-value]
    model = _build_model(robot)
    _LAST_MODEL = (robot, model)
    return model


class _SensorModel:
    """Where each sensor sits in the distal section's local frames."""

    def __init__(self, robot: Robot, sensors: Sensors) -> None:
        self.fraction = sensors.along_section_mm / robot.section_length_mm
        """Arc fraction of the distal section: the ring follows its plate as the spring
        compresses (along_section_mm is measured at rest)."""
        r = sensors.mount_radius_mm
        self.offset = []
        self.axis = []
        for az, tilt in zip(sensors.azimuth_deg, sensors.tilt_deg, strict=True):
            a, t = math.radians(az), math.radians(tilt)
            self.offset.append((r * math.cos(a), r * math.sin(a)))
            self.axis.append((math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)))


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

    p: 9 pulls (floats or arrays). Returns per section l - L, theta_x, theta_y and the 9
    tensions: the multipliers of (K2) from grad E = -sum_m tension_m grad path_m through
    the triangular routing (the route-k segment of section j carries the tensions of
    every tendon J >= j on route k).
    """
    dl, tx, ty, carried = [], [], [], []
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
        g0, g1, g2 = m.k_axial * y0, m.k_bend[j] * y1, m.k_bend[j] * y2
        carried.append((-(a00 * g0 + a10 * g1 + a20 * g2), -(a01 * g0 + a11 * g1 + a21 * g2),
                        -(a02 * g0 + a12 * g1 + a22 * g2)))
        dl.append(y0)
        tx.append(y1)
        ty.append(y2)
    tension = []
    for j in range(m.sections):
        if j + 1 < m.sections:
            tension.extend(c - n for c, n in zip(carried[j], carried[j + 1], strict=True))
        else:
            tension.extend(carried[j])
    return dl, tx, ty, tension


def _arc_frame(l: Any, tx: Any, ty: Any, sig: Any, cu: Any) -> tuple[tuple, tuple]:
    """(K4): frame at arc fraction u of a section in its base frame, row-major R and p.

    sig = sin(u h) / h and cu = cos(u h), h = |theta| / 2. Equal to Webster & Jones'
    Rz(phi) Ry(u theta) Rz(-phi) with p = ((1 - cos)/kappa cos phi, .. sin phi, sin/kappa).
    """
    q = 0.5 * sig * sig
    g = sig * cu
    xy = -tx * ty * q
    return (
        (1.0 - tx * tx * q, xy, tx * g, xy, 1.0 - ty * ty * q, ty * g, -tx * g, -ty * g,
         1.0 - (tx * tx + ty * ty) * q),
        (l * tx * q, l * ty * q, l * g),
    )


def _compose(ra: tuple, pa: tuple, rb: tuple, pb: tuple) -> tuple[tuple, tuple]:
    """Frame (ra, pa) followed by (rb, pb), both row-major."""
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


def _chain(l: Any, tx: Any, ty: Any, xp: Any) -> tuple[list, list, list]:
    """World frame of each section's end, and each section's h and floored h."""
    ends, half, floored = [], [], []
    for j in range(len(l)):
        h = 0.5 * xp.hypot(tx[j], ty[j])
        hs = xp.maximum(h, _TINY)
        frame = _arc_frame(l[j], tx[j], ty[j], xp.sin(hs) / hs, xp.cos(h))
        ends.append(_compose(*ends[-1], *frame) if j else frame)
        half.append(h)
        floored.append(hs)
    return ends, half, floored


def _basis(frame: tuple | None, l: Any, tx: Any, ty: Any) -> tuple:
    """World backbone of a section: p(u) = origin + 0.5 sig^2 E + sig cos(u h) Z (K4).

    frame: the section's base frame (None for the arm's base). Returns E, Z, origin."""
    if frame is None:
        return (l * tx, l * ty, 0.0 * l, 0.0 * l, 0.0 * l, l, 0.0 * l, 0.0 * l, 0.0 * l)
    r, p = frame
    return (
        l * (tx * r[0] + ty * r[1]), l * (tx * r[3] + ty * r[4]), l * (tx * r[6] + ty * r[7]),
        l * r[2], l * r[5], l * r[8], p[0], p[1], p[2],
    )


def _points(half: FloatArray, floored: FloatArray, basis: FloatArray, u: FloatArray) -> FloatArray:
    """(K4) at fractions u: (..., S) halves, (..., S, 3, 3) bases -> (..., S n + 1, 3)."""
    sig = np.sin(floored[..., None] * u) / floored[..., None]
    q = (0.5 * sig * sig)[..., None]
    g = (sig * np.cos(half[..., None] * u))[..., None]
    pts = q * basis[..., None, 0, :] + g * basis[..., None, 1, :] + basis[..., None, 2, :]
    lead = half.shape[:-1]
    out = np.zeros((*lead, pts.shape[-3] * pts.shape[-2] + 1, 3))
    out[..., 1:, :] = pts.reshape((*lead, -1, 3))
    return out


def _sensors(base: tuple, l: Any, tx: Any, ty: Any, h: Any, hs: Any, sm: _SensorModel,
             xp: Any) -> tuple[list, list]:
    """Origins and axes of the sensors on the distal section (base: its base frame)."""
    u = sm.fraction
    r, p = _compose(*base, *_arc_frame(l, tx, ty, xp.sin(u * hs) / hs, xp.cos(u * h)))
    origins = [(p[0] + r[0] * x + r[1] * y, p[1] + r[3] * x + r[4] * y, p[2] + r[6] * x + r[7] * y)
               for x, y in sm.offset]
    axes = [(r[0] * a + r[1] * b + r[2] * c, r[3] * a + r[4] * b + r[5] * c,
             r[6] * a + r[7] * b + r[8] * c) for a, b, c in sm.axis]
    return origins, axes


_IDENTITY = ((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0))


# ---------------------------------------------------------------- eq. (1), routing, alpha


def curvature_from_lengths(lengths_mm: ArrayLike, offset_mm: ArrayLike) -> FloatArray:
    """Paper eq. (1) with d the tendons' radial offset (DESIGN 2), for routes 120 deg apart:

    kappa = 2 sqrt(l1^2 + l2^2 + l3^2 - l1 l2 - l1 l3 - l2 l3) / (d (l1 + l2 + l3)),

    the root written as sqrt(((l1-l2)^2 + (l2-l3)^2 + (l3-l1)^2) / 2) (no cancellation).
    lengths_mm (..., 3); offset_mm broadcasts against (...).
    """
    lengths = np.asarray(lengths_mm, float)
    l1, l2, l3 = lengths[..., 0], lengths[..., 1], lengths[..., 2]
    spread = (l1 - l2) ** 2 + (l2 - l3) ** 2 + (l3 - l1) ** 2
    return np.sqrt(2.0 * spread) / (np.asarray(offset_mm, float) * (l1 + l2 + l3))


def segment_lengths(pull_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., S, 3) commanded segment lengths with all tendons taut: along each route the
    segment of section j is shortened by pull[j, k] - pull[j-1, k] (DESIGN 1)."""
    pull = np.asarray(pull_mm, float)
    p = pull.reshape((*pull.shape[:-1], robot.sections, ROUTES))
    short = np.diff(p, axis=-2, prepend=0.0)
    return robot.section_length_mm - short


def pulls_for_segments(segment_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) pulls that command segment lengths (..., S, 3): inverse of `segment_lengths`."""
    seg = np.asarray(segment_mm, float)
    pull = np.cumsum(robot.section_length_mm - seg, axis=-2)
    return pull.reshape((*seg.shape[:-2], robot.sections * ROUTES))


def alpha(pull_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., S) proportional-resistance gain clip(kappa_j / kappa_max_j, 0, 1) (DESIGN 2),
    kappa_j from eq. (1) of section j's commanded segment lengths."""
    kappa = curvature_from_lengths(segment_lengths(pull_mm, robot),
                                   np.asarray(robot.tendon_offset_mm, float))
    return np.clip(kappa / _model(robot).kappa_max, 0.0, 1.0)


# ---------------------------------------------------------------- shapes


def _bend_vectors(shape: Shape) -> tuple[FloatArray, FloatArray, FloatArray]:
    l = np.asarray(shape.length_mm, float)
    theta = np.asarray(shape.curvature_per_mm, float) * l
    phi = np.asarray(shape.plane_rad, float)
    return l, theta * np.cos(phi), theta * np.sin(phi)


def shape_segment_lengths(shape: Shape, robot: Robot) -> FloatArray:
    """(..., S, 3) the segment lengths of a shape, (K1)."""
    l, tx, ty = _bend_vectors(shape)
    d = np.asarray(robot.tendon_offset_mm, float)
    cb = np.cos(robot.route_angle_rad)
    sb = np.sin(robot.route_angle_rad)
    return l[..., None] - d[:, None] * (tx[..., None] * cb + ty[..., None] * sb)


def tendon_paths(shape: Shape, robot: Robot) -> FloatArray:
    """(..., 9) each tendon's path through its sections (left side of K2)."""
    seg = np.cumsum(shape_segment_lengths(shape, robot), axis=-2)
    return seg.reshape((*seg.shape[:-2], robot.sections * ROUTES))


def commanded_paths(pull_mm: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) the longest path each tendon allows (right side of K2)."""
    return pulls_to_paths(pull_mm, _model(robot))


def pulls_to_paths(pull_mm: ArrayLike, m: _Model) -> FloatArray:
    pull = np.asarray(pull_mm, float)
    return m.route_paths.ravel() - pull


def _qp(pull: FloatArray, m: _Model) -> tuple[FloatArray, FloatArray]:
    """Least-energy shape (K3) under (K2) and the spring bounds, for one pull vector.

    Goldfarb & Idnani's dual active-set method (Math. Programming 27, 1983) on the
    scaled problem min 0.5 |z|^2 s.t. N z <= b: start at the unconstrained minimum (the
    straight rest arm), add the most violated constraint, and step in primal and dual
    until it holds, dropping an active constraint whose multiplier reaches zero. Exact
    in finitely many steps. Pulls beyond what the solid springs allow (the w-weighted
    pull of a section's tendons above the spring travel of the sections below) are
    first reduced to the nearest attainable ones: the motors would stall there.

    Returns y = (l_j - L_j, tx_j, ty_j) (9,) and the 9 tendon tensions.
    """
    s = m.sections
    p = pull.reshape(s, ROUTES).copy()
    excess = p @ m.weights - m.capacity
    over = excess > 0.0
    if over.any():
        p[over] -= np.outer(excess[over], m.weights / (m.weights @ m.weights))
    rows = m.qp_rows
    bound = np.concatenate((-p.ravel(), m.qp_bound))
    z = np.zeros(rows.shape[1])
    active: list[int] = []
    mult = np.zeros(0)
    for _ in range(_MAX_QP_STEPS):
        viol = rows @ z - bound
        i = int(viol.argmax())
        vi = float(viol[i])
        if vi <= 1e-12:
            break
        ui = 0.0
        n = rows[i]
        while True:
            if active:
                na = rows[active]
                r = np.linalg.solve(na @ na.T, na @ n)
                dp = n - r @ na
            else:
                r = mult
                dp = n
            dd = float(dp @ dp)
            t2 = vi / dd if dd > 1e-13 * float(n @ n) else math.inf
            t1, drop = math.inf, -1
            if active:
                ratio = np.where(r > 1e-13, mult / np.where(r > 1e-13, r, 1.0), math.inf)
                drop = int(ratio.argmin())
                t1 = float(ratio[drop])
            if t2 <= t1:
                if t2 == math.inf:
                    raise RuntimeError("tendril.kinematics: infeasible tendon QP")
                z -= t2 * dp
                mult = np.append(mult - t2 * r, ui + t2)
                active.append(i)
                break
            z -= t1 * dp
            mult = np.delete(mult - t1 * r, drop)
            del active[drop]
            ui += t1
            vi -= t1 * dd
    else:
        raise RuntimeError("tendril.kinematics: tendon QP did not converge")
    tension = np.zeros(s * ROUTES)
    for i, u in zip(active, mult, strict=True):
        if i < s * ROUTES:
            tension[i] = u
    return z * m.qp_unscale, tension


def _flags(pull: FloatArray, length: FloatArray, tx: FloatArray, ty: FloatArray, m: _Model
           ) -> tuple[BoolArray, BoolArray]:
    """Slack tendons (path shorter than commanded) and clamped (solid) sections."""
    d = np.asarray(m.offset)
    seg = length[..., None] - d[:, None] * (tx[..., None] * np.asarray(m.cos_b)
                                            + ty[..., None] * np.asarray(m.sin_b))
    path = np.cumsum(seg, axis=-2).reshape((*length.shape[:-1], -1))
    slack = path < pulls_to_paths(pull, m) - LENGTH_TOL_MM
    return slack, length <= np.asarray(m.solid) + LENGTH_TOL_MM


def _taut_ok(dl: list, tension: list, m: _Model) -> Any:
    """The all-taut solution is the QP's: no push, spring within solid..rest (floats/arrays)."""
    ok = None
    for t in tension:
        c = t >= -TENSION_TOL_N
        ok = c if ok is None else ok & c
    for j in range(m.sections):
        ok = ok & (dl[j] >= m.solid[j] - m.rest[j] - LENGTH_TOL_MM) & (dl[j] <= LENGTH_TOL_MM)
    return ok


def _shape_one(p: list[float], m: _Model) -> tuple[list, list, list, list, list, list]:
    """One configuration on floats: lengths, bend vectors, tensions, slack, clamped."""
    dl, tx, ty, tension = _taut(p, m)
    if _taut_ok(dl, tension, m):
        length = [r + y for r, y in zip(m.rest, dl, strict=True)]
        clamped = [x <= sd + LENGTH_TOL_MM for x, sd in zip(length, m.solid, strict=True)]
        return length, tx, ty, tension, [False] * len(p), clamped
    pull = np.array(p, float)
    y, tens = _qp(pull, m)
    y = y.reshape(m.sections, 3)
    length = y[:, 0] + m.rest
    slack, clamped = _flags(pull, length, y[:, 1], y[:, 2], m)
    return (length.tolist(), y[:, 1].tolist(), y[:, 2].tolist(), tens.tolist(), slack.tolist(),
            clamped.tolist())


def _shape_many(pull: FloatArray, m: _Model) -> tuple[FloatArray, ...]:
    """(B, 9) pulls -> (B, S) lengths, bend vectors; (B, 9) tensions, slack; (B, S) clamped."""
    cols = [pull[:, i] for i in range(pull.shape[1])]
    dl, tx, ty, tension = _taut(cols, m)
    ok = _taut_ok(dl, tension, m)
    length = np.stack(dl, axis=-1) + np.asarray(m.rest)
    tx, ty = np.stack(tx, axis=-1), np.stack(ty, axis=-1)
    tension = np.stack(tension, axis=-1)
    for b in np.flatnonzero(~ok):
        y, tension[b] = _qp(pull[b], m)
        y = y.reshape(m.sections, 3)
        length[b], tx[b], ty[b] = y[:, 0] + m.rest, y[:, 1], y[:, 2]
    slack, clamped = _flags(pull, length, tx, ty, m)
    slack[ok] = False
    return length, tx, ty, tension, slack, clamped


def _as_shape(length: FloatArray, tx: FloatArray, ty: FloatArray, tension: FloatArray,
              slack: BoolArray, clamped: BoolArray) -> Shape:
    theta = np.hypot(tx, ty)
    return Shape(length, theta / length, np.arctan2(ty, tx), slack, clamped, tension)


def shape_from_pulls(pull_mm: ArrayLike, robot: Robot) -> Shape:
    """The arm's shape under pulls (..., 9): the all-taut closed form where it is feasible
    (tensions >= 0, solid <= l <= L), else the least-energy QP (K3) with slack tendons."""
    pull = np.asarray(pull_mm, float)
    m = _model(robot)
    lead = pull.shape[:-1]
    parts = _shape_many(pull.reshape(-1, pull.shape[-1]), m)
    length, tx, ty, tension, slack, clamped = (a.reshape((*lead, a.shape[-1])) for a in parts)
    return _as_shape(length, tx, ty, tension, slack, clamped)


def pulls_for_shape(length_mm: ArrayLike, curvature_per_mm: ArrayLike, plane_rad: ArrayLike,
                    robot: Robot) -> FloatArray:
    """(..., 9) pulls that give this shape with every tendon taut: (K1) then the routing
    cumsum. The inverse of `shape_from_pulls` where that is on its all-taut path; a shape
    whose tensions would be negative gives pulls that make some tendons slack instead."""
    shape = Shape(np.asarray(length_mm, float), np.asarray(curvature_per_mm, float),
                  np.asarray(plane_rad, float), np.zeros(0, bool), np.zeros(0, bool),
                  np.zeros(0))
    return pulls_for_segments(shape_segment_lengths(shape, robot), robot)


def pulls_for_tensions(tension_n: ArrayLike, robot: Robot) -> FloatArray:
    """(..., 9) pulls whose all-taut shape holds these tendon tensions (..., 9) in
    equilibrium: the inverse of the tension map of `shape_from_pulls`. Every tension >= 0
    (and a shape above solid length) puts the result on the all-taut path."""
    m = _model(robot)
    lam = np.asarray(tension_n, float)
    lam = lam.reshape((*lam.shape[:-1], m.sections, ROUTES))
    carried = np.cumsum(lam[..., ::-1, :], axis=-2)[..., ::-1, :]
    d = np.asarray(m.offset)[:, None]
    dl = -carried.sum(axis=-1) / m.k_axial
    kb = np.asarray(m.k_bend)
    tx = (d * carried * np.asarray(m.cos_b)).sum(axis=-1) / kb
    ty = (d * carried * np.asarray(m.sin_b)).sum(axis=-1) / kb
    length = dl + np.asarray(m.rest)
    theta = np.hypot(tx, ty)
    return pulls_for_shape(length, theta / length, np.arctan2(ty, tx), robot)


# ---------------------------------------------------------------- frames and points


def _frames_of(shape: Shape) -> tuple[list, list, list, FloatArray, FloatArray, FloatArray]:
    l, tx, ty = _bend_vectors(shape)
    lc = [l[..., j] for j in range(l.shape[-1])]
    txc = [tx[..., j] for j in range(l.shape[-1])]
    tyc = [ty[..., j] for j in range(l.shape[-1])]
    ends, half, floored = _chain(lc, txc, tyc, _NUMPY)
    return ends, half, floored, lc, txc, tyc


def section_frames(shape: Shape, robot: Robot | None = None) -> FloatArray:
    """(..., S+1, 4, 4) homogeneous frames: the base, then each section's end (K4)."""
    ends = _frames_of(shape)[0]
    lead = np.shape(shape.length_mm)[:-1]
    out = np.zeros((*lead, len(ends) + 1, 4, 4))
    out[..., :, 3, 3] = 1.0
    out[..., 0, :3, :3] = np.eye(3)
    for j, (r, p) in enumerate(ends, start=1):
        out[..., j, :3, :3] = np.stack(np.broadcast_arrays(*r), axis=-1).reshape((*lead, 3, 3))
        out[..., j, :3, 3] = np.stack(np.broadcast_arrays(*p), axis=-1)
    return out


def _stack(parts: list, lead: tuple) -> FloatArray:
    """Components (floats or arrays) -> (*lead, len(parts))."""
    return np.stack(np.broadcast_arrays(*parts, np.zeros(lead)), axis=-1)[..., :-1]


def backbone_points(shape: Shape, robot: Robot | None = None, points_per_section: int = 10
                    ) -> FloatArray:
    """(..., S * points_per_section + 1, 3) backbone: the base, then points at equal arc
    fractions 1/n .. 1 of each section (K4)."""
    ends, half, floored, l, tx, ty = _frames_of(shape)
    lead = np.shape(shape.length_mm)[:-1]
    basis = [_basis(ends[j - 1] if j else None, l[j], tx[j], ty[j]) for j in range(len(l))]
    b = np.stack([_stack(list(c), lead) for c in basis], axis=-2).reshape((*lead, len(l), 3, 3))
    return _points(_stack(half, lead), _stack(floored, lead), b, _fractions(points_per_section))


def disc_centres(shape: Shape, robot: Robot) -> FloatArray:
    """(..., S * units_per_section + 1, 3) centres of the plates, base plate first."""
    return backbone_points(shape, robot, robot.units_per_section)


def tip_position(shape: Shape, robot: Robot | None = None) -> FloatArray:
    """(..., 3) centre of the tip plate."""
    p = _frames_of(shape)[0][-1][1]
    return _stack(list(p), np.shape(shape.length_mm)[:-1])


def sensor_poses(shape: Shape, robot: Robot, sensors: Sensors) -> tuple[FloatArray, FloatArray]:
    """Origins (..., n, 3) and unit optical axes (..., n, 3) of the sensors.

    Sensor i sits on the distal section at arc position along_section_mm (at rest; it
    moves with its plate as the spring compresses), at radius mount_radius_mm and
    azimuth azimuth_deg[i] in the plate frame (measured like the routes); its axis is
    tilted by tilt_deg[i] from the local tangent toward the outward radial direction.
    """
    ends, half, floored, l, tx, ty = _frames_of(shape)
    lead = np.shape(shape.length_mm)[:-1]
    base = ends[-2] if len(ends) > 1 else _IDENTITY
    origins, axes = _sensors(base, l[-1], tx[-1], ty[-1], half[-1], floored[-1],
                             _sensor_model(robot, sensors), _NUMPY)
    return (np.stack([_stack(list(o), lead) for o in origins], axis=-2),
            np.stack([_stack(list(a), lead) for a in axes], axis=-2))


def bend_angle(shape: Shape) -> tuple[FloatArray, FloatArray]:
    """Whole-arm bending angle between the base z and tip z axes (...,), and each
    section's bending angle kappa_j l_j (..., S)."""
    r = _frames_of(shape)[0][-1][0]
    total = np.arctan2(np.hypot(r[2], r[5]), r[8])
    return np.asarray(total, float), shape.bend_rad


# ---------------------------------------------------------------- the forward call


def forward(pull_mm: ArrayLike, robot: Robot, sensors: Sensors | None = None,
            points_per_section: int = 10) -> Forward:
    """Pulls (9,) or (..., 9) -> shape, backbone, tip and sensor poses in one pass.

    A single (9,) pull runs the formulas on Python floats (the fast single call); a
    batch runs them on arrays, with the QP only for the rows that need it.
    """
    m = _model(robot)
    sm = _sensor_model(robot, sensors if sensors is not None else Sensors())
    u = _fractions(points_per_section)
    pull = np.asarray(pull_mm, float)
    if pull.ndim == 1:
        return _forward_one(pull.tolist(), m, sm, u)
    lead = pull.shape[:-1]
    flat = pull.reshape(-1, pull.shape[-1])
    length, tx, ty, tension, slack, clamped = _shape_many(flat, m)
    s = m.sections
    lc = [length[:, j] for j in range(s)]
    txc = [tx[:, j] for j in range(s)]
    tyc = [ty[:, j] for j in range(s)]
    ends, half, floored = _chain(lc, txc, tyc, _NUMPY)
    n = len(flat)
    cols = []
    for j in range(s):
        cols.extend(_basis(ends[j - 1] if j else None, lc[j], txc[j], tyc[j]))
    basis = _stack(cols, (n,)).reshape(n, s, 3, 3)
    points = _points(np.stack(half, axis=-1), np.stack(floored, axis=-1), basis, u)
    base = ends[-2] if s > 1 else _IDENTITY
    origins, axes = _sensors(base, lc[-1], txc[-1], tyc[-1], half[-1], floored[-1], sm, _NUMPY)
    k = len(origins)
    origin = _stack([c for o in origins for c in o], (n,)).reshape(n, k, 3)
    axis = _stack([c for a in axes for c in a], (n,)).reshape(n, k, 3)
    shape = _as_shape(length, tx, ty, tension, slack, clamped)
    shape = Shape(*(np.reshape(a, (*lead, a.shape[-1])) for a in (
        shape.length_mm, shape.curvature_per_mm, shape.plane_rad, shape.slack, shape.clamped,
        shape.tension_n)))
    return Forward(shape, points.reshape((*lead, *points.shape[1:])),
                   points[:, -1].reshape((*lead, 3)), origin.reshape((*lead, k, 3)),
                   axis.reshape((*lead, k, 3)))


def _forward_one(p: list[float], m: _Model, sm: _SensorModel, u: FloatArray) -> Forward:
    length, tx, ty, tension, slack, clamped = _shape_one(p, m)
    s = m.sections
    ends, half, floored = _chain(length, tx, ty, _MATH)
    rows = []
    for j in range(s):
        rows.append((half[j], floored[j],
                     *_basis(ends[j - 1] if j else None, length[j], tx[j], ty[j])))
    arr = np.array(rows)
    points = _points(arr[:, 0], arr[:, 1], arr[:, 2:].reshape(s, 3, 3), u)
    base = ends[-2] if s > 1 else _IDENTITY
    origins, axes = _sensors(base, length[-1], tx[-1], ty[-1], half[-1], floored[-1], sm, _MATH)
    theta = [math.hypot(a, b) for a, b in zip(tx, ty, strict=True)]
    values = np.array([*length, *(t / x for t, x in zip(theta, length, strict=True)),
                       *(math.atan2(b, a) for a, b in zip(tx, ty, strict=True)), *tension])
    flags = np.array([*slack, *clamped])
    shape = Shape(values[:s], values[s:2 * s], values[2 * s:3 * s], flags[:3 * s],
                  flags[3 * s:], values[3 * s:])
    sensor = np.array([origins, axes])
    return Forward(shape, points, points[-1], sensor[0], sensor[1])
