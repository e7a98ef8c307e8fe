"""The simulated bench with the physical arm (sim.physics = "mujoco"): the servos turning the
spools, the arm in MuJoCo (sim/mujoco_arm.py), the ToF sensors as its rays; the same
interface as the kinematic `sim.world.World`, so that `sim/__main__.py` puts either on the
network behind the same keys and lockstep."""

from __future__ import annotations

import math

import numpy as np

from sim.mujoco_arm import PhysicalArm
from sim.proximity_model import ProximityModel
from sim.servo_model import ServoBank
from sim.world import Reading, bench_reading, calibration_error_mm
from tendril.config import Config
from tendril.messages import SimTruth, Target


class PhysicalWorld:
    """The simulated bench in MuJoCo: modelled servos, the physical arm, its sensors."""

    def __init__(self, cfg: Config, targets: tuple[Target, ...]) -> None:
        self.cfg = cfg
        self.sensors = ProximityModel(cfg.sensors, np.random.default_rng(cfg.sim.seed))
        self.servos = ServoBank(cfg.motors)
        self.tendon_offset_mm = calibration_error_mm(cfg)
        """Tendon length lost (+) or gained (-) since calibration: its error, until a
        disturbance (`sim/disturb`) sets it."""
        self.targets = targets
        self.arm = PhysicalArm(cfg, targets)
        self.t_s = 0.0

    def move_targets(self, targets: tuple[Target, ...]) -> None:
        self.targets = targets
        self.arm.move_targets(targets)

    def step(self, goal_pull_mm: np.ndarray, dt_s: float, tick: int) -> Reading:
        """Advance `dt_s` toward the goal; `dt_s = 0` reads the bench as it is.

        The servos (sim.servo_model) move through the tick toward the goal under the
        tendons' present tensions, MuJoCo follows their pulls (plus a `sim/disturb` tendon
        offset; at `mujoco.impulse_tick` the tip is pushed), and the bench is read:
        `motor/state` (the servos' pulls, and their currents from the actuators' tensions),
        `sensor/proximity` (the rays' nearest target through the device's noise, rate and
        status, sim.proximity_model), `sim/truth` (backbone, tip, gap and contact from
        MuJoCo's geom distances, slack tendons, sections at a stop)."""
        if dt_s > 0:
            pushed = tick >= 0 and tick == self.cfg.mujoco.impulse_tick
            if pushed:
                self.arm.push(np.asarray(self.cfg.mujoco.impulse_n_s) / dt_s)
            pull_mm = self.servos.step(goal_pull_mm, dt_s, self.arm.tension_n())
            self.arm.ramp(pull_mm + self.tendon_offset_mm, dt_s)
            if pushed:
                self.arm.push(np.zeros(3))
            self.t_s += dt_s
        t, arm = self.t_s, self.arm
        ranges, status = self.sensors.sample(arm.ranges_mm, t)
        gap_mm = arm.gap_mm()
        distance_mm = max(gap_mm, 0.0) if math.isfinite(gap_mm) else self.cfg.sensors.max_range_mm
        return bench_reading(self.servos, ranges, status, SimTruth(
            t=t, tick=tick, backbone_mm=arm.backbone_mm(), tip_mm=arm.tip_mm(),
            targets=self.targets, distance_mm=distance_mm, contact=gap_mm <= 0.0,
            slack=arm.slack(), clamped=arm.clamped()))
