"""The nine Dynamixel XM430-W210-R servos winding the tendons on their spools, after the
ROBOTIS XM430-W210-R e-Manual, in the tendon units (tendril.servo) that the hardware driver
uses too."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tendril.config import Motors
from tendril.servo import rpm2_to_mm_per_s2, rpm_to_mm_per_s

STALL_TORQUE_NM = 3.0
"""XM430-W210-R stall torque at 12 V (e-Manual)."""
STALL_CURRENT_A = 2.3
"""XM430-W210-R stall current at 12 V (e-Manual)."""
TORQUE_CONSTANT_NM_PER_A = STALL_TORQUE_NM / STALL_CURRENT_A
"""Output torque per ampere, from the stall figures."""
INERTIA_KG_M2 = 3e-3
"""Rotor and gear train seen at the horn: a rotor of about 0.7 g cm^2 times the
212.6:1 gear ratio squared. An order-of-magnitude estimate; the e-Manual gives none."""
AMBIENT_C = 30.0
HEATING_C_PER_A2 = 20.0
"""Steady temperature rise per ampere squared of current: a slow, small rise."""
THERMAL_TIME_S = 600.0

_ARRIVE_MM = 1e-9
"""A motor this close to its goal after a step is at its goal (float rounding)."""


def profile_speed(error: float, velocity: float, max_accel: float, max_speed: float,
                  dt_s: float) -> float:
    """The next step's velocity of a trapezoidal profile (e-Manual, Profile Velocity(112)
    and Profile Acceleration(108)): toward the goal `error` away, as fast as `max_speed`
    and `max_accel` allow from `velocity`, in any one unit of length.

    From speed k*a*dt, decelerating by a*dt per step covers h*(m+1)*(k - m/2) including
    the present step, h = a*dt^2, m = floor(k). Its inverse for the remaining error e
    is the braking speed: m = floor((sqrt(1 + 8 e/h) - 1) / 2), k = e/(h (m+1)) + m/2.
    On floats: nine motors' worth of numpy costs many times the arithmetic.
    """
    dv = max_accel * dt_s
    steps_to_go = abs(error) / (dv * dt_s)
    m = float(math.floor((math.sqrt(1.0 + 8.0 * steps_to_go) - 1.0) / 2.0))
    braking = (steps_to_go / (m + 1.0) + m / 2.0) * dv
    sign = 1.0 if error > 0.0 else -1.0 if error < 0.0 else 0.0
    wanted = sign * min(braking, max_speed)
    return min(max(wanted, velocity - dv), velocity + dv)


class ServoBank:
    """The servos of the arm, each tracking its goal pull with a trapezoidal profile, as in
    extended position mode (e-Manual), bounded by the Profile Velocity (rpm) and the Profile
    Acceleration (rev/min^2); each reports its present position, current, temperature and
    hardware error status.

    Per step of `dt_s`, a motor's velocity (its displacement over `dt_s`) stays within
    the profile velocity, changes by at most the profile acceleration times `dt_s`,
    and follows the largest speed from which the discrete deceleration still stops on
    the goal, so a motor starting at rest lands exactly on a fixed goal, without
    overshoot, and stops. A goal moved closer than the braking distance is overshot
    and then approached again, as on the device.
    """

    def __init__(
        self,
        motors: Motors,
        *,
        initial_pull_mm: ArrayLike | None = None,
        torque_constant_nm_per_a: float = TORQUE_CONSTANT_NM_PER_A,
        inertia_kg_m2: float = INERTIA_KG_M2,
        ambient_c: float = AMBIENT_C,
        heating_c_per_a2: float = HEATING_C_PER_A2,
        thermal_time_s: float = THERMAL_TIME_S,
    ) -> None:
        if motors.profile_velocity_rpm <= 0 or motors.profile_acceleration_rpm2 <= 0:
            raise ValueError("the servo model needs a positive profile velocity and acceleration")
        n = len(motors.ids)
        self.motors = motors
        self.max_speed_mm_s = rpm_to_mm_per_s(motors.profile_velocity_rpm, motors.spool_radius_mm)
        self.max_accel_mm_s2 = rpm2_to_mm_per_s2(
            motors.profile_acceleration_rpm2, motors.spool_radius_mm
        )
        self._torque_constant = torque_constant_nm_per_a
        self._inertia = inertia_kg_m2
        self._ambient_c = ambient_c
        self._heating = heating_c_per_a2
        self._thermal_time_s = thermal_time_s
        start = [0.0] * n if initial_pull_mm is None else np.asarray(initial_pull_mm, float)
        self._pull = [float(p) for p in start]
        self._velocity = [0.0] * n
        self._current_ma = [0.0] * n
        self._temperature = [ambient_c] * n
        self._torque_on = True

    @property
    def pull_mm(self) -> NDArray[np.float64]:
        return np.array(self._pull)

    @property
    def velocity_mm_s(self) -> NDArray[np.float64]:
        """Each motor's tendon speed over the last step."""
        return np.array(self._velocity)

    @property
    def current_ma(self) -> NDArray[np.float64]:
        return np.array(self._current_ma)

    @property
    def temperature_c(self) -> NDArray[np.float64]:
        return np.array(self._temperature)

    @property
    def hw_error(self) -> NDArray[np.int64]:
        """The Hardware Error Status register of each motor: the model never faults."""
        return np.zeros(len(self._pull), np.int64)

    @property
    def torque_on(self) -> bool:
        return self._torque_on

    def torque_off(self) -> None:
        """Disable torque: the motors stop where they are and ignore their goals."""
        self._torque_on = False
        self._velocity = [0.0] * len(self._velocity)

    def torque_enable(self) -> None:
        """Enable torque: the motors follow their goals again, from rest."""
        self._torque_on = True

    def step(
        self, goal_pull_mm: ArrayLike, dt_s: float, tension_n: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Advance `dt_s` toward `goal_pull_mm` and return the present pulls (mm).

        `tension_n` is each tendon's tension (N), a load for the current model:
        current = (tension * r + inertia * spool acceleration) / torque constant,
        clipped to `motors.current_limit_ma`.
        """
        goal = np.asarray(goal_pull_mm, float).tolist()
        previous = self._velocity
        if self._torque_on:
            accel, speed = self.max_accel_mm_s2, self.max_speed_mm_s
            pull = []
            for g, p, v in zip(goal, self._pull, self._velocity, strict=True):
                moved = p + profile_speed(g - p, v, accel, speed, dt_s) * dt_s
                pull.append(g if abs(g - moved) <= _ARRIVE_MM else moved)
            self._velocity = [(p - q) / dt_s for p, q in zip(pull, self._pull, strict=True)]
            self._pull = pull
        self._update_current(previous, dt_s, tension_n)
        self._update_temperature(dt_s)
        return self.pull_mm

    def _update_current(self, previous: list[float], dt_s: float,
                        tension_n: ArrayLike | None) -> None:
        if not self._torque_on:
            self._current_ma = [0.0] * len(self._pull)
            return
        radius_mm = self.motors.spool_radius_mm
        radius_m = radius_mm / 1000.0
        tension = [0.0] * len(self._pull) if tension_n is None else \
            np.asarray(tension_n, float).tolist()
        limit = self.motors.current_limit_ma
        current = []
        for f, v, u in zip(tension, self._velocity, previous, strict=True):
            spool_accel = (v - u) / dt_s / radius_mm  # rad/s^2
            torque = f * radius_m + self._inertia * spool_accel
            current.append(min(max(torque / self._torque_constant * 1000.0, -limit), limit))
        self._current_ma = current

    def _update_temperature(self, dt_s: float) -> None:
        settled = -math.expm1(-dt_s / self._thermal_time_s)  # first-order lag over dt_s
        self._temperature = [
            t + (self._ambient_c + self._heating * (c / 1000.0) ** 2 - t) * settled
            for t, c in zip(self._temperature, self._current_ma, strict=True)]
