"""Tendon units shared by the simulator and the driver: spool turns, ticks, rpm."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tendril import servo
from tendril.config import Motors

MOTORS = Motors()


def test_unit_conversions_follow_the_spool() -> None:
    # 30 rpm and 2000 rev/min^2 on a 10 mm spool
    assert servo.rpm_to_mm_per_s(30.0, 10.0) == pytest.approx(30 / 60 * 2 * math.pi * 10)
    assert servo.rpm2_to_mm_per_s2(2000.0, 10.0) == pytest.approx(2000 / 3600 * 2 * math.pi * 10)


@given(ticks=st.lists(st.integers(-(2**31), 2**31 - 1), min_size=9, max_size=9))
def test_ticks_round_trip_through_millimetres(ticks: list[int]) -> None:
    motors = dataclasses.replace(MOTORS, direction=(1, -1, 1, -1, 1, -1, 1, -1, 1))
    zero = np.arange(9) * 1000 - 4000
    pull = servo.ticks_to_pull_mm(ticks, motors, zero)
    np.testing.assert_array_equal(servo.pull_mm_to_ticks(pull, motors, zero), ticks)


@given(pull=st.lists(st.floats(-500.0, 500.0), min_size=9, max_size=9))
def test_millimetres_round_trip_through_ticks_to_half_a_tick(pull: list[float]) -> None:
    zero = np.full(9, 2048)
    ticks = servo.pull_mm_to_ticks(pull, MOTORS, zero)
    half_tick_mm = math.pi * MOTORS.spool_radius_mm / MOTORS.ticks_per_rev
    back = servo.ticks_to_pull_mm(ticks, MOTORS, zero)
    np.testing.assert_allclose(back, pull, rtol=0, atol=half_tick_mm * (1 + 1e-9))


def test_one_turn_is_one_circumference_and_direction_flips_the_sign() -> None:
    motors = dataclasses.replace(MOTORS, direction=(1, -1, 1, 1, 1, 1, 1, 1, 1))
    turn_mm = 2 * math.pi * MOTORS.spool_radius_mm
    ticks = servo.pull_mm_to_ticks(np.full(9, turn_mm), motors, np.full(9, 100))
    assert ticks[0] == 100 + MOTORS.ticks_per_rev
    assert ticks[1] == 100 - MOTORS.ticks_per_rev
