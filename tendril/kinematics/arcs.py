"""Frames, backbone points and sensor poses of a shape: the constant-curvature arcs of Webster
& Jones (2010, section 3) without twist (K4, at `_arc_frame`)."""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from tendril.config import Robot, Sensors
from tendril.kinematics.model import _NUMPY, FloatArray, Shape, _bend_vectors

_TINY = 1e-150
"""Floor of the half bend angle h in sin(u h) / h; its square is still a normal float."""
_CHUNK = 1024
"""Batch rows per pass of the backbone (`_points`), small for malloc's reuse as
tendril.kinematics._BLOCK is."""

Frame = tuple[tuple[Any, ...], tuple[Any, ...]]
"""Row-major rotation (9 components) and position (3), floats or arrays."""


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


def _arc_frame(arc: Any, tx: Any, ty: Any, sig: Any, cu: Any) -> Frame:
    """(K4): the frame at arc fraction u of a section in its base frame.

    sig = sin(u h) / h and cu = cos(u h) with h = |theta| / 2. This is Webster & Jones'
    Rz(phi) Ry(u theta) Rz(-phi), p = ((1 - cos)/kappa (cos phi, sin phi), sin/kappa)
    at arc u l, rewritten in theta_x, theta_y with 1 - cos(u theta) = 2 sin^2(u h). With
    n = (-theta_y, theta_x, 0) (the bending axis times |theta|), by Rodrigues' formula,

        R(u) = I + sig cu [n]_x + 0.5 sig^2 [n]_x^2                                  (K4)
        p(u) = l (0.5 sig^2 theta_x, 0.5 sig^2 theta_y, sig cu)

    since sin(u |theta|) / |theta| = sig cu and (1 - cos(u |theta|)) / |theta|^2 =
    sig^2 / 2: exact and smooth through theta = 0, with neither a 1 - cos cancellation nor
    a division by a vanishing angle (below h = _TINY, sin(u h) / h is u exactly).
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
