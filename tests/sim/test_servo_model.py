"""The XM430-W210-R model: trapezoidal tracking within the profile limits, load, ticks."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim import servo_model as sm
from tendril import servo
from tendril.config import Motors

DT = 0.02
MOTORS = Motors()
SPEED = servo.rpm_to_mm_per_s(MOTORS.profile_velocity_rpm, MOTORS.spool_radius_mm)
ACCEL = servo.rpm2_to_mm_per_s2(MOTORS.profile_acceleration_rpm2, MOTORS.spool_radius_mm)
SLACK = 1e-9

goals_mm = st.lists(st.floats(-60.0, 60.0), min_size=9, max_size=9).map(np.array)


def run(bank: sm.ServoBank, goal: np.ndarray, steps: int, dt: float = DT) -> np.ndarray:
    """Present pulls before and after each of `steps` steps, (steps + 1, 9)."""
    return np.array([bank.pull_mm] + [bank.step(goal, dt) for _ in range(steps)])


def assert_within_limits(trajectory: np.ndarray, dt: float = DT) -> None:
    velocity = np.diff(trajectory, axis=0, prepend=trajectory[:1]) / dt  # at rest before
    velocity = np.vstack([velocity, np.zeros((1, velocity.shape[1]))])  # and at rest after
    assert np.all(np.abs(velocity) <= SPEED * (1 + SLACK))
    assert np.all(np.abs(np.diff(velocity, axis=0)) <= ACCEL * dt * (1 + 1e-6))


@settings(deadline=None, max_examples=40)
@given(goal=goals_mm)
def test_reaches_goal_exactly_within_limits_without_overshoot(goal: np.ndarray) -> None:
    bank = sm.ServoBank(MOTORS)
    trajectory = run(bank, goal, 200)
    np.testing.assert_array_equal(trajectory[-1], goal)
    assert_within_limits(trajectory)
    # From rest, each motor moves monotonically toward its goal: no overshoot.
    steps = np.diff(trajectory, axis=0) * np.sign(goal)
    assert np.all(steps >= 0)
    np.testing.assert_array_equal(bank.velocity_mm_s, 0.0)


def test_long_move_is_a_trapezoid_of_near_optimal_duration() -> None:
    distance = 40.0
    bank = sm.ServoBank(MOTORS)
    trajectory = run(bank, np.full(9, distance), 200)
    arrival_s = np.argmax(trajectory[:, 0] == distance) * DT
    optimal_s = distance / SPEED + SPEED / ACCEL  # accelerate, cruise, decelerate
    assert abs(arrival_s - optimal_s) <= 2 * DT
    speeds = np.diff(trajectory[:, 0]) / DT
    assert np.sum(np.isclose(speeds, SPEED)) > 10  # a cruise at the profile velocity


def test_up_and_down_are_mirror_images() -> None:
    goal = np.linspace(1.0, 40.0, 9)
    up = run(sm.ServoBank(MOTORS), goal, 150)
    down = run(sm.ServoBank(MOTORS, initial_pull_mm=goal), np.zeros(9), 150)
    np.testing.assert_allclose(up, goal - down, atol=1e-9)


def test_motors_move_independently() -> None:
    goal = np.array([5.0, -3.0, 20.0, 0.0, 40.0, 12.5, 7.0, 1.0, 30.0])
    together = run(sm.ServoBank(MOTORS), goal, 150)
    for m in range(9):
        alone_goal = np.zeros(9)
        alone_goal[m] = goal[m]
        alone = run(sm.ServoBank(MOTORS), alone_goal, 150)
        np.testing.assert_array_equal(together[:, m], alone[:, m])


@settings(deadline=None, max_examples=30)
@given(first=goals_mm, second=goals_mm, switch=st.integers(1, 60))
def test_a_goal_changed_mid_move_is_still_reached_within_limits(
    first: np.ndarray, second: np.ndarray, switch: int
) -> None:
    bank = sm.ServoBank(MOTORS)
    trajectory = np.vstack([run(bank, first, switch), run(bank, second, 300)[1:]])
    np.testing.assert_array_equal(trajectory[-1], second)
    assert_within_limits(trajectory)


def test_torque_off_holds_position_and_ignores_the_goal() -> None:
    bank = sm.ServoBank(MOTORS)
    run(bank, np.full(9, 20.0), 20)
    held = bank.pull_mm
    bank.torque_off()
    assert not bank.torque_on
    np.testing.assert_array_equal(run(bank, np.zeros(9), 50)[-1], held)
    np.testing.assert_array_equal(bank.current_ma, 0.0)
    bank.torque_enable()
    trajectory = np.vstack([held, run(bank, np.zeros(9), 200)])
    np.testing.assert_array_equal(trajectory[-1], 0.0)
    assert_within_limits(trajectory)  # resumes from rest


def test_current_follows_the_tendon_load_and_the_acceleration() -> None:
    bank = sm.ServoBank(MOTORS)
    tension = np.linspace(0.0, 20.0, 9)
    bank.step(np.zeros(9), DT, tension_n=tension)
    expected = tension * MOTORS.spool_radius_mm / 1000 / sm.TORQUE_CONSTANT_NM_PER_A * 1000
    np.testing.assert_allclose(bank.current_ma, expected)
    bank.step(np.full(9, 10.0), DT, tension_n=tension)  # accelerating: more current
    assert np.all(bank.current_ma > expected)
    bank.step(np.zeros(9), DT, tension_n=np.full(9, 1e4))
    np.testing.assert_array_equal(bank.current_ma, MOTORS.current_limit_ma)


def test_temperature_rises_slowly_from_ambient_with_current() -> None:
    bank = sm.ServoBank(MOTORS)
    np.testing.assert_array_equal(bank.temperature_c, sm.AMBIENT_C)
    for _ in range(500):  # 10 s
        bank.step(np.zeros(9), DT, tension_n=np.linspace(0.0, 50.0, 9))
    rise = bank.temperature_c - sm.AMBIENT_C
    assert rise[0] == 0.0
    assert np.all(np.diff(rise) > 0) and rise[-1] < 1.0


def test_state_reports_no_hardware_error() -> None:
    bank = sm.ServoBank(MOTORS)
    assert bank.hw_error.dtype.kind == "i"
    np.testing.assert_array_equal(bank.hw_error, 0)
    assert bank.torque_on
