"""The simulated bench: servos turning spools, the arm's shape, the ToF sensors, the targets.

One `step` advances the servos toward the goal, solves the arm's shape from the
present pulls (`tendril.kinematics`), and reads the sensors against the targets.
It knows nothing of Zenoh; `sim/__main__.py` puts it on the network.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.proximity_model import ProximityModel
from sim.scenarios import (
    Placement,
    ScenarioError,
    load_scenario,
    surface_gap_mm,
    target_arrays,
)
from sim.servo_model import ServoBank
from sim.workspace import POINTS_PER_SECTION, body_radius_mm
from tendril import kinematics
from tendril.config import Config
from tendril.messages import MOTORS, MotorState, Proximity, SimTruth, Target


@dataclass(frozen=True)
class Reading:
    """What the bench shows after a step, as the messages that carry it."""

    state: MotorState
    proximity: Proximity
    truth: SimTruth


def placement_of(cfg: Config) -> Placement:
    """The placement of the config's scenario that this episode uses."""
    scenario = load_scenario(cfg.sim.scenario)
    if not 0 <= cfg.sim.placement < len(scenario.placements):
        raise ScenarioError(f"{scenario.path}: sim.placement = {cfg.sim.placement}, but the "
                            f"scenario has {len(scenario.placements)} placements")
    return scenario.placements[cfg.sim.placement]


class World:
    def __init__(self, cfg: Config, targets: tuple[Target, ...]) -> None:
        self.cfg = cfg
        self.servos = ServoBank(cfg.motors)
        self.sensors = ProximityModel(cfg.sensors, np.random.default_rng(cfg.sim.seed))
        self.tendon_offset_mm = np.zeros(MOTORS)
        """A disturbance: tendon length lost (+) or gained (-) since calibration."""
        self.t_s = 0.0
        self._body_radius_mm = body_radius_mm(cfg.robot)
        self.move_targets(targets)

    def move_targets(self, targets: tuple[Target, ...]) -> None:
        self.targets = targets
        self._centres, self._radii = target_arrays(targets)

    def step(self, goal_pull_mm: np.ndarray, dt_s: float, tick: int) -> Reading:
        """Advance `dt_s` toward the goal; `dt_s = 0` reads the bench as it is."""
        robot = self.cfg.robot
        effective = self.servos.pull_mm + self.tendon_offset_mm
        arm = kinematics.forward(np.maximum(effective, 0.0), robot, self.cfg.sensors,
                                 POINTS_PER_SECTION)
        if dt_s > 0:
            self.servos.step(goal_pull_mm, dt_s, arm.shape.tension_n)
            self.t_s += dt_s
            effective = self.servos.pull_mm + self.tendon_offset_mm
            arm = kinematics.forward(np.maximum(effective, 0.0), robot, self.cfg.sensors,
                                     POINTS_PER_SECTION)
        t, s = self.t_s, self.servos
        ranges, status = self.sensors.read(arm.sensor_origin_mm, arm.sensor_axis, self._centres,
                                           self._radii, t)
        distance = self.distance_mm(arm.backbone_mm)
        return Reading(
            state=MotorState(t=t, tick=tick, pull_mm=s.pull_mm, current_ma=s.current_ma,
                             temperature_c=s.temperature_c, hw_error=s.hw_error,
                             torque_on=s.torque_on),
            proximity=Proximity(t=t, tick=tick, range_mm=tuple(ranges), status=tuple(status)),
            truth=SimTruth(t=t, tick=tick, backbone_mm=arm.backbone_mm, tip_mm=arm.tip_mm,
                           targets=self.targets, distance_mm=distance, contact=distance <= 0.0,
                           slack=arm.shape.slack, clamped=arm.shape.clamped),
        )

    def distance_mm(self, backbone_mm: np.ndarray) -> float:
        """Gap between the arm's surface and the nearest target's; 0 in contact. With no
        targets, the sensors' maximum range stands for 'far'."""
        if not len(self._radii):
            return self.cfg.sensors.max_range_mm
        return float(surface_gap_mm(backbone_mm, self._body_radius_mm, self._centres,
                                    self._radii))
