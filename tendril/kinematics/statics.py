"""The arm's shape under given pulls: the least spring energy (K3, at `shape_from_pulls`)
under the routing's bounds (K2)."""

from __future__ import annotations

import math
from operator import le, mul
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tendril.config import ROUTES, Robot
from tendril.kinematics.model import (
    LENGTH_TOL_MM,
    TENSION_TOL_N,
    FloatArray,
    Shape,
    _Model,
    _model,
)
from tendril.kinematics.routing import _segments, pulls_for_segments

_MAX_QP_STEPS = 200


def _taut(p: Any, m: _Model) -> tuple[list, list, list, list]:
    """Section states and tendon tensions with every tendon taut (K1, K3).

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
    solution (tensions >= 0, solid <= l <= L), else the least-energy QP (K3).

    Tendons only pull, so in general the arm takes the shape of least spring energy

        E = sum_j 0.5 EI / L_j |theta_j|^2 + 0.5 k_ax (l_j - L_j)^2 - F0 (l_j - L_j)    (K3)

    (F0 = robot.spring_preload_n: the spring pushes with F0 at rest length, so the tip
    tendons hold F0 / 3 each at rest and an antagonist keeps its hold while it can)
    subject to (K2) and solid_j <= l_j <= L_j: a strictly convex QP in 9 variables, solved
    exactly by a dual active-set method (`_qp`). A taut tendon's tension is the KKT
    multiplier of its (K2); the all-taut closed form (K2 with equality inverts K1 section
    by section, `_taut`) is the QP's solution exactly when those tensions are >= 0 and the
    springs are within solid..rest, which is checked first."""
    flat, lead = _batch(pull_mm)
    return _as_shape(*_shape_many(flat, _model(robot)), lead)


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
