"""The simulated bench: servos turning spools, the arm's shape, the ToF sensors, the targets.
It knows nothing of Zenoh; `sim/__main__.py` puts it on the network."""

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
from sim.workspace import POINTS_PER_SECTION
from tendril import kinematics
from tendril.config import Config
from tendril.messages import MOTORS, MotorState, Proximity, SimTruth, Target

TARGET_JITTER_STREAM = 1
"""The targets' jitter draws from the seed's stream 1 (the sensors' noise from its own)."""
TENDON_JITTER_STREAM = 2
"""The tendons' jitter draws from the seed's stream 2."""


@dataclass(frozen=True)
class Reading:
    """What the bench shows after a step, as the messages that carry it."""

    state: MotorState
    proximity: Proximity
    truth: SimTruth


def bench_reading(servos: ServoBank, range_mm: list[float | None], status: list[int],
                  truth: SimTruth) -> Reading:
    """The messages of the bench at `truth`'s time and tick: the servos' state, the
    sensors' readings, the truth (the kinematic and the physical bench alike)."""
    t, tick, s = truth.t, truth.tick, servos
    return Reading(
        state=MotorState(t=t, tick=tick, pull_mm=s.pull_mm, current_ma=s.current_ma,
                         temperature_c=s.temperature_c, hw_error=s.hw_error,
                         torque_on=s.torque_on),
        proximity=Proximity(t=t, tick=tick, range_mm=tuple(range_mm), status=tuple(status)),
        truth=truth,
    )


def placement_of(cfg: Config) -> Placement:
    """The placement of the config's scenario that this episode uses."""
    scenario = load_scenario(cfg.sim.scenario)
    if not 0 <= cfg.sim.placement < len(scenario.placements):
        names = ", ".join(f"{i} {p.name}" for i, p in enumerate(scenario.placements))
        raise ScenarioError(f"{scenario.path}: no placement {cfg.sim.placement} (placements: "
                            f"{names})")
    return scenario.placements[cfg.sim.placement]


def placed_targets(cfg: Config, placement: Placement) -> tuple[Target, ...]:
    """The episode's targets: its `placement`'s, each jittered by sim.target_jitter_mm (a
    normal draw per axis from the seed's own stream, apart from the sensors' noise)."""
    targets = placement.targets
    if not cfg.sim.target_jitter_mm:
        return targets
    rng = np.random.default_rng([cfg.sim.seed, TARGET_JITTER_STREAM])
    return tuple(Target(center_mm=tuple(float(c) for c in np.add(t.center_mm, rng.normal(
        0.0, cfg.sim.target_jitter_mm, 3))), radius_mm=t.radius_mm) for t in targets)


def calibration_error_mm(cfg: Config) -> np.ndarray:
    """Each tendon's length lost (+) or gained (-) at calibration: a normal draw of
    sim.tendon_jitter_mm from the seed's own stream, zeros without jitter."""
    if not cfg.sim.tendon_jitter_mm:
        return np.zeros(MOTORS)
    rng = np.random.default_rng([cfg.sim.seed, TENDON_JITTER_STREAM])
    return rng.normal(0.0, cfg.sim.tendon_jitter_mm, MOTORS)


class Scene:
    """The bench without its servos: the arm's shape from the tendon pulls, what its
    sensors see of the targets, and the truth of it. The simulator's `World` drives it with
    modelled servos; the digital twin (sim/twin.py) with emulated ones."""

    def __init__(self, cfg: Config, targets: tuple[Target, ...]) -> None:
        self.cfg = cfg
        self.sensors = ProximityModel(cfg.sensors, np.random.default_rng(cfg.sim.seed))
        self.tendon_offset_mm = calibration_error_mm(cfg)
        """Tendon length lost (+) or gained (-) since calibration: its error, until a
        disturbance (`sim/disturb`) sets it."""
        self._body_radius_mm = kinematics.body_radius_mm(cfg.robot, POINTS_PER_SECTION)
        self._solved: tuple[np.ndarray, kinematics.Forward] | None = None
        """The newest pulls solved (the disturbance added), and the shape solved."""
        self.move_targets(targets)

    def move_targets(self, targets: tuple[Target, ...]) -> None:
        self.targets = targets
        self._centres, self._radii = target_arrays(targets)

    def arm(self, pull_mm: np.ndarray) -> kinematics.Forward:
        """The arm's shape with the servos at `pull_mm` (the disturbance added); solved
        once per pulls: a step starts from the shape the step before ended with."""
        effective = np.maximum(np.asarray(pull_mm) + self.tendon_offset_mm, 0.0)
        if self._solved is not None and np.array_equal(self._solved[0], effective):
            return self._solved[1]
        arm = kinematics.forward(effective, self.cfg.robot, self.cfg.sensors,
                                 POINTS_PER_SECTION)
        self._solved = (effective, arm)
        return arm

    def read_sensors(self, arm: kinematics.Forward, t: float) -> tuple[list[float | None],
                                                                       list[int]]:
        """The sensors' readings at time `t`, at the device rate (sim.proximity_model)."""
        return self.sensors.read(arm.sensor_origin_mm, arm.sensor_axis, self._centres,
                                 self._radii, t)

    def measure(self, arm: kinematics.Forward) -> list[float]:
        """One raw measurement of each sensor now, as the device reports it (8190: none)."""
        return self.sensors.measure(arm.sensor_origin_mm, arm.sensor_axis, self._centres,
                                    self._radii)

    def truth(self, arm: kinematics.Forward, t: float, tick: int) -> SimTruth:
        distance = self.distance_mm(arm.backbone_mm)
        return SimTruth(t=t, tick=tick, backbone_mm=arm.backbone_mm, tip_mm=arm.tip_mm,
                        targets=self.targets, distance_mm=distance, contact=distance <= 0.0,
                        slack=arm.shape.slack, clamped=arm.shape.clamped)

    def distance_mm(self, backbone_mm: np.ndarray) -> float:
        """Gap between the arm's surface and the nearest target's; 0 in contact. With no
        targets, the sensors' maximum range stands for 'far'."""
        if not len(self._radii):
            return self.cfg.sensors.max_range_mm
        return float(surface_gap_mm(backbone_mm, self._body_radius_mm, self._centres,
                                    self._radii))


class World(Scene):
    """The simulated bench: the scene with modelled servos (sim.servo_model). With
    sim.physics = "mujoco", the simulator runs the physical bench of sim/physical_world.py
    instead."""

    def __init__(self, cfg: Config, targets: tuple[Target, ...]) -> None:
        super().__init__(cfg, targets)
        self.servos = ServoBank(cfg.motors)
        self.t_s = 0.0

    def step(self, goal_pull_mm: np.ndarray, dt_s: float, tick: int) -> Reading:
        """Advance the servos `dt_s` toward the goal, solve the arm's shape from the present
        pulls (tendril.kinematics), and read the sensors against the targets; `dt_s = 0`
        reads the bench as it is."""
        arm = self.arm(self.servos.pull_mm)
        if dt_s > 0:
            self.servos.step(goal_pull_mm, dt_s, arm.shape.tension_n)
            self.t_s += dt_s
            arm = self.arm(self.servos.pull_mm)
        ranges, status = self.read_sensors(arm, self.t_s)
        return bench_reading(self.servos, ranges, status, self.truth(arm, self.t_s, tick))
