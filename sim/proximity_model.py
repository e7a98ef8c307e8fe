"""The VL53L0X time-of-flight ranging sensor, as the simulator sees it, after the ST VL53L0X
datasheet (DS11555); the targets are spheres (paper, section IV.B)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tendril.config import Sensors
from tendril.ranging import STATUS_VALID, reading_from_device_mm

_CLOCK_SLACK = 1e-9
"""Fraction of a timing budget by which a read may come early and still see its update
(simulated time is a sum of float ticks)."""


def cone_sphere_range(
    origins: ArrayLike,
    axes: ArrayLike,
    half_angle_rad: float,
    centres: ArrayLike,
    radii: ArrayLike,
) -> NDArray[np.float64]:
    """Distance from each sensor origin to the nearest point of any sphere inside its cone.

    `origins` and `axes` are (..., 3) and broadcast together; an axis need not be of
    unit length. `centres` is (T, 3), `radii` (T,). The cone of a sensor is the set
    {p : angle(p - o, axis) <= half_angle_rad}, half_angle_rad < pi/2. The result is
    (...,): 0 where the origin is inside a sphere, inf where no sphere meets the cone.

    With v = c - o, d = |v|, and gamma = max(angle(v, axis) - half_angle, 0) the angle
    from the centre direction to the cone: if gamma = 0 the nearest point of the ball
    lies along v at d - r. Otherwise the (convex) distance has its minimum over the
    convex set cone-and-ball on the cone's surface, on the generatrix nearest to v (in
    the plane of the axis and v), which makes the angle gamma with v; along that ray
    the ball starts at t = d cos(gamma) - sqrt(r^2 - d^2 sin^2(gamma)), and the ray
    misses the ball when d sin(gamma) > r or gamma >= pi/2. Both cases are that one
    formula. A centre on the axis, in front or behind, needs no special case: the
    angle comes from atan2 of the cross and dot products.
    """
    origins, axes = np.broadcast_arrays(np.asarray(origins, float), np.asarray(axes, float))
    centres = np.asarray(centres, float).reshape(-1, 3)
    radii = np.asarray(radii, float).reshape(-1)
    v = centres - origins[..., None, :]  # (..., T, 3)
    a = axes[..., None, :]
    d = np.linalg.norm(v, axis=-1)
    beta = np.arctan2(np.linalg.norm(np.cross(v, a), axis=-1), np.sum(v * a, axis=-1))
    gamma = np.maximum(beta - half_angle_rad, 0.0)
    across = d * np.sin(gamma)
    hits = (across <= radii) & (gamma < math.pi / 2)
    along = d * np.cos(gamma) - np.sqrt(np.maximum(radii**2 - across**2, 0.0))
    ranges = np.where(hits, along, np.inf)
    ranges = np.where(d <= radii, 0.0, ranges)
    return np.min(ranges, axis=-1, initial=np.inf)


class ProximityModel:
    """The three VL53L0X sensors of the arm: exact cone ranges plus noise, at the device rate.

    After DS11555: the emitter and the collector share a field of view of about 25 degrees
    (full cone), the sensor reports the distance of the nearest surface it sees up to about
    2 m, with one new measurement per timing budget, and with a RangeStatus code; when it
    sees nothing it reads 8190 mm with status 4 (phase / out-of-range fail). On the network
    a reading is a range in millimetres, or None with a nonzero status (docs/protocol.md,
    Keys: `sensor/proximity`); `tendril.ranging.reading_from_device_mm` is that mapping,
    shared with the hardware driver.

    A measurement completes every `sensors.timing_budget_s` (the device's update
    period), counted from the first `read`; between completions `read` returns the
    last reading, as the device register would.
    """

    def __init__(self, sensors: Sensors, rng: np.random.Generator) -> None:
        self.sensors = sensors
        self.rng = rng
        self.half_angle_rad = math.radians(sensors.cone_deg) / 2
        self._epoch_s: float | None = None
        self._measurement = -1
        self._last: tuple[list[float | None], list[int]] = ([], [])

    def read(
        self,
        origins: ArrayLike,
        axes: ArrayLike,
        centres: ArrayLike,
        radii: ArrayLike,
        t_s: float,
    ) -> tuple[list[float | None], list[int]]:
        """Ranges (mm, or None) and RangeStatus codes of the sensors posed at (n, 3)
        `origins` looking along `axes`, with spheres `centres` (T, 3), `radii` (T,), at time
        `t_s`."""
        return self.sample(lambda: cone_sphere_range(origins, axes, self.half_angle_rad,
                                                     centres, radii), t_s)

    def sample(self, exact_mm: Callable[[], ArrayLike], t_s: float
               ) -> tuple[list[float | None], list[int]]:
        """`read` with the exact ranges (mm, inf for nothing) of another model of the cone
        (the MuJoCo arm's rays, sim/mujoco_arm.py); `exact_mm` is called only when a
        measurement completes."""
        if self._epoch_s is None:
            self._epoch_s = t_s
        budgets = (t_s - self._epoch_s) / self.sensors.timing_budget_s
        measurement = math.floor(budgets + _CLOCK_SLACK)
        if measurement > self._measurement:
            self._measurement = measurement
            readings = [reading_from_device_mm(raw, STATUS_VALID, self.sensors)
                        for raw in self.report(exact_mm())]
            self._last = ([r for r, _ in readings], [s for _, s in readings])
        return list(self._last[0]), list(self._last[1])

    def measure(
        self, origins: ArrayLike, axes: ArrayLike, centres: ArrayLike, radii: ArrayLike
    ) -> list[float]:
        """One measurement of every sensor now, as the devices report it: a range in mm,
        noise included, or `sensors.no_target_mm` (8190) for nothing in range; not held to
        the device rate (the digital twin, sim/twin.py, hands these to emulated devices)."""
        return self.report(cone_sphere_range(origins, axes, self.half_angle_rad, centres,
                                             radii))

    def report(self, exact_mm: ArrayLike) -> list[float]:
        """What the devices report for surfaces at `exact_mm` (inf: none), noise included."""
        return [self._raw_mm(r) for r in np.asarray(exact_mm, float)]

    def _raw_mm(self, exact_mm: float) -> float:
        """What the device would report for a surface at `exact_mm` (inf: none)."""
        if exact_mm > self.sensors.max_range_mm:
            return self.sensors.no_target_mm
        sd = self.sensors.noise_mm + self.sensors.noise_fraction * exact_mm
        return max(exact_mm + sd * self.rng.standard_normal(), 0.0)
