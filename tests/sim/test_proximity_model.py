"""The VL53L0X model: the analytic cone range against Monte Carlo rays, noise, rate, codes."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim import proximity_model as pm
from tendril import ranging
from tendril.config import Sensors

HALF_ANGLE = math.radians(Sensors().cone_deg) / 2
RAYS = 400_000
TOLERANCE_MM = 0.5


def rays_in_cone(rng: np.random.Generator, n: int, half_angle: float) -> np.ndarray:
    """Unit directions uniform in solid angle in the cone around +z."""
    cos_polar = rng.uniform(math.cos(half_angle), 1.0, n)
    sin_polar = np.sqrt(1.0 - cos_polar**2)
    azimuth = rng.uniform(0.0, 2.0 * math.pi, n)
    return np.stack([sin_polar * np.cos(azimuth), sin_polar * np.sin(azimuth), cos_polar], -1)


def monte_carlo_range(rays: np.ndarray, centre: np.ndarray, radius: float) -> float:
    """Nearest ray-sphere intersection over `rays` from the origin (0 inside, inf none)."""
    d2 = centre @ centre
    if d2 <= radius**2:
        return 0.0
    b = rays @ centre
    disc = b**2 - (d2 - radius**2)
    hit = (disc >= 0) & (b > 0)
    return float(np.min(b[hit] - np.sqrt(disc[hit]), initial=np.inf))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def placement_in_sensor_frame(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, float]:
    """A sphere (centre, radius) in the frame of a sensor at the origin looking along +z.

    `kind` picks the angle off the axis relative to the cone: fully inside the cone,
    straddling its edge, beside it, or behind the sensor."""
    radius = rng.uniform(10.0, 100.0)
    distance = rng.uniform(radius + 5.0, 600.0)
    inner = math.asin(radius / distance)  # angular radius of the sphere seen from the origin
    off_axis = {
        "inside": lambda: rng.uniform(0.0, max(HALF_ANGLE - inner, 0.0)),
        "edge": lambda: HALF_ANGLE + rng.uniform(-inner, inner),
        "beside": lambda: HALF_ANGLE + inner + rng.uniform(0.0, 0.5),
        "behind": lambda: rng.uniform(math.pi / 2 + HALF_ANGLE, math.pi),
    }[kind]()
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    direction = np.array(
        [math.sin(off_axis) * math.cos(azimuth), math.sin(off_axis) * math.sin(azimuth),
         math.cos(off_axis)]
    )
    return distance * direction, radius


def resolvable(centre: np.ndarray, radius: float) -> bool:
    """False when the sphere grazes the cone's surface: a finite set of rays cannot tell
    a tangent hit from a near miss there, nor place it to 0.5 mm."""
    d = float(np.linalg.norm(centre))
    gamma = max(math.atan2(math.hypot(centre[0], centre[1]), centre[2]) - HALF_ANGLE, 0.0)
    return abs(d * math.sin(gamma) - radius) > 0.15 * radius


@pytest.mark.parametrize("kind", ["inside", "edge", "beside", "behind"])
def test_analytic_range_matches_monte_carlo_rays(kind: str) -> None:
    rng = np.random.default_rng(2024)
    rays = rays_in_cone(rng, RAYS, HALF_ANGLE)
    compared = finite = 0
    for _ in range(40):
        centre, radius = placement_in_sensor_frame(rng, kind)
        rotation, origin = random_rotation(rng), rng.uniform(-300.0, 300.0, 3)
        analytic = float(
            pm.cone_sphere_range(origin, rotation[:, 2], HALF_ANGLE, origin + rotation @ centre,
                                 [radius])
        )
        sampled = monte_carlo_range(rays, centre, radius)
        # Every sampled ray lies in the cone, so no ray may beat the analytic minimum.
        assert analytic <= sampled + 1e-9
        if resolvable(centre, radius):
            compared += 1
            finite += math.isfinite(analytic)
            if math.isfinite(analytic):
                assert sampled - analytic <= TOLERANCE_MM
            else:
                assert sampled == math.inf
    assert compared >= 20
    assert finite == (compared if kind in ("inside", "edge") else 0)


def test_worked_example_on_the_cone_surface() -> None:
    """Axis +z, half-angle 45 deg, sphere of radius 8 at (10, 0, 0): the edge ray
    (1, 0, 1)/sqrt(2) meets it at t^2 - 10 sqrt(2) t + 36 = 0."""
    expected = (10 * math.sqrt(2) - math.sqrt(200 - 144)) / 2
    got = pm.cone_sphere_range([0, 0, 0], [0, 0, 1], math.pi / 4, [[10, 0, 0]], [8.0])
    assert got == pytest.approx(expected)
    miss = pm.cone_sphere_range([0, 0, 0], [0, 0, 1], math.pi / 4, [[10, 0, 0]], [7.0])
    assert miss == math.inf


def test_degenerate_placements() -> None:
    o, z = [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]
    ahead = pm.cone_sphere_range(o, z, HALF_ANGLE, [[0, 0, 300]], [50.0])
    behind = pm.cone_sphere_range(o, z, HALF_ANGLE, [[0, 0, -300]], [50.0])
    around = pm.cone_sphere_range(o, z, HALF_ANGLE, [[0, 10, -5]], [50.0])
    assert (ahead, behind, around) == (250.0, math.inf, 0.0)
    no_targets = pm.cone_sphere_range(o, z, HALF_ANGLE, np.zeros((0, 3)), np.zeros(0))
    assert no_targets == math.inf


def test_vectorised_over_sensors_and_targets_with_any_axis_length() -> None:
    rng = np.random.default_rng(7)
    origins = rng.uniform(-100, 100, (5, 3, 3))
    axes = rng.normal(size=(5, 3, 3))
    centres, radii = rng.uniform(-300, 300, (4, 3)), rng.uniform(20, 120, 4)
    together = pm.cone_sphere_range(origins, axes, 0.6, centres, radii)
    assert together.shape == (5, 3)
    one_by_one = np.array([
        [min(float(pm.cone_sphere_range(o, a / np.linalg.norm(a), 0.6, [c], [r]))
             for c, r in zip(centres, radii, strict=True))
         for o, a in zip(os_, as_, strict=True)]
        for os_, as_ in zip(origins, axes, strict=True)
    ])
    np.testing.assert_allclose(together, one_by_one)
    assert np.isfinite(together).any() and np.isinf(together).any()


def sensor_facing(distance_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Three sensors at the origin looking up at a sphere whose surface is `distance_mm` away."""
    origins, axes = np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1))
    return origins, axes, np.array([[0.0, 0.0, distance_mm + 50.0]]), np.array([50.0])


def test_noise_has_the_configured_spread() -> None:
    sensors = Sensors()
    model = pm.ProximityModel(sensors, np.random.default_rng(1))
    geometry = sensor_facing(500.0)
    ranges = np.array([
        model.read(*geometry, t_s=k * sensors.timing_budget_s)[0] for k in range(3000)
    ], float).ravel()
    sd = sensors.noise_mm + sensors.noise_fraction * 500.0
    assert abs(ranges.mean() - 500.0) < 4 * sd / math.sqrt(ranges.size)
    assert ranges.std() == pytest.approx(sd, rel=0.05)


def test_noisy_ranges_clip_at_zero_inside_a_target() -> None:
    sensors = Sensors()
    model = pm.ProximityModel(sensors, np.random.default_rng(2))
    origins, axes = np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1))
    readings = [
        model.read(origins, axes, [[0.0, 0.0, 0.0]], [50.0], k * sensors.timing_budget_s)
        for k in range(200)
    ]
    ranges = np.array([r for rs, _ in readings for r in rs])
    assert ranges.min() == 0.0 and ranges.max() > 0.0
    assert all(s == [ranging.STATUS_VALID] * 3 for _, s in readings)


def test_no_target_and_out_of_range_read_none_with_a_status() -> None:
    sensors = Sensors()
    model = pm.ProximityModel(sensors, np.random.default_rng(3))
    far = sensor_facing(sensors.max_range_mm + 100.0)
    assert model.read(*far, t_s=0.0) == ([None] * 3, [ranging.STATUS_NO_TARGET] * 3)
    origins, axes, centres, radii = sensor_facing(300.0)
    looking_away = model.read(origins, -axes, centres, radii, t_s=1.0)
    assert looking_away == ([None] * 3, [ranging.STATUS_NO_TARGET] * 3)
    assert ranging.STATUS_NO_TARGET == 4


def test_reading_holds_for_a_timing_budget() -> None:
    sensors = Sensors()
    budget = sensors.timing_budget_s
    model = pm.ProximityModel(sensors, np.random.default_rng(4))
    first = model.read(*sensor_facing(400.0), t_s=10.0)
    # The target moves away; the sensor keeps reporting its last measurement until the
    # next one completes, one timing budget after the first.
    assert model.read(*sensor_facing(900.0), t_s=10.0 + 0.99 * budget) == first
    moved, _ = model.read(*sensor_facing(900.0), t_s=10.0 + budget)
    assert all(abs(r - 900.0) < 100.0 for r in moved)


def test_update_rate_matches_the_device_at_the_sim_tick() -> None:
    sensors, tick = Sensors(), 0.02
    model = pm.ProximityModel(sensors, np.random.default_rng(5))
    readings, t = [], 0.0
    for _ in range(500):  # 10 s of simulated time, summed the way the simulator sums it
        readings.append(tuple(model.read(*sensor_facing(400.0), t_s=t)[0]))
        t += tick
    updates = 1 + sum(a != b for a, b in itertools.pairwise(readings))
    assert updates == math.floor(499 * tick / sensors.timing_budget_s) + 1


def test_same_seed_same_readings() -> None:
    runs = []
    for _ in range(2):
        model = pm.ProximityModel(Sensors(), np.random.default_rng(9))
        runs.append([model.read(*sensor_facing(300.0), t_s=k * 0.05) for k in range(20)])
    assert runs[0] == runs[1]


def test_device_no_target_value_becomes_none() -> None:
    sensors = Sensors()
    assert ranging.reading_from_device_mm(8190, ranging.STATUS_VALID, sensors) == (None, 4)
    assert ranging.reading_from_device_mm(1234, ranging.STATUS_VALID, sensors) == (1234.0, 0)
    assert ranging.reading_from_device_mm(2100, ranging.STATUS_VALID, sensors) == (None, 4)
    failed = ranging.reading_from_device_mm(300, ranging.STATUS_SIGNAL_FAIL, sensors)
    assert failed == (None, ranging.STATUS_SIGNAL_FAIL)


@given(raw=st.integers(0, 8191), status=st.integers(0, 5))
def test_device_mapping_has_a_range_exactly_when_valid(raw: int, status: int) -> None:
    sensors = Sensors()
    range_mm, code = ranging.reading_from_device_mm(raw, status, sensors)
    assert (range_mm is None) == (code != ranging.STATUS_VALID)
    assert range_mm is None or range_mm == raw <= sensors.max_range_mm
