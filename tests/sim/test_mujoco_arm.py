"""The MuJoCo arm (sim/mujoco_arm.py) against the kinematic model: rest, statics, gravity,
the sensors' poses and rays; its dynamics: a step's ringing and settling, a sweep's
hysteresis; its contact with the paper's targets."""

import itertools
import math

import numpy as np
import pytest

from agents.bend import agonist_pulls
from sim.experiments.metrics import settling
from sim.fit_physics import TARGET_LOOP_FRACTION, sweep
from sim.mujoco_arm import PhysicalArm
from sim.physical_world import PhysicalWorld
from sim.proximity_model import cone_sphere_range
from sim.scenarios import load_scenario, target_arrays
from sim.workspace import sample, sample_pulls
from tendril import config, kinematics
from tendril.config import Config
from tendril.kinematics import body_radius_mm
from tendril.messages import SimTruth, Target
from tests.conftest import cpu_hog

CFG = Config()
BEND_DAMPING = CFG.mujoco.bend_damping_nms_per_rad


def physics(gravity: bool = True, friction: bool = True, **mujoco: float) -> Config:
    """The default config with gravity and the joints' friction on or off, and other
    [mujoco] values."""
    settings = {f"mujoco.{k}": v for k, v in mujoco.items()}
    settings["mujoco.gravity"] = gravity
    if not friction:
        settings["mujoco.bend_friction_nm"] = 0.0
    return config.override(CFG, settings)


WEIGHTLESS = physics(gravity=False, friction=False)
BENDS = [(direction, amplitude) for amplitude in (CFG.controller.amplitude_max_mm / 2,
                                                   CFG.controller.amplitude_max_mm)
         for direction in (0.0, math.pi / 3, 1.0, 3.5)]
"""A one-tendon and a two-tendon principal direction, two in between; half and all of the
explored amplitude."""
TIP_TOLERANCE_MM = 1.0
"""Measured with 2 links a unit: at most 0.89 mm (0.55 at the explored maximum, 114.2 vs
114.3 mm in x; 3 links: 0.45 mm), from the tendons' stretch under tension (50 N/mm), the
links' polygon and the tendons' chords between plates."""


@pytest.fixture(scope="module")
def weightless() -> PhysicalArm:
    return PhysicalArm(WEIGHTLESS)


def test_at_rest_the_arm_is_straight_at_its_length(weightless):
    weightless.set_pulls(np.zeros(9))
    weightless.settle()
    tip = weightless.tip_mm()
    print(f"rest tip {np.round(tip, 3)} mm")
    assert np.allclose(tip, [0.0, 0.0, 3 * 2 * 42.0], atol=0.5)


@pytest.mark.parametrize(("direction_rad", "amplitude_mm"), BENDS)
def test_under_pulls_the_tip_agrees_with_the_kinematic_model(weightless, direction_rad,
                                                            amplitude_mm):
    pull = agonist_pulls(direction_rad, amplitude_mm, CFG.robot)
    weightless.set_pulls(pull)
    took = weightless.settle(3.0)
    tip = weightless.tip_mm()
    model = kinematics.tip_position(kinematics.shape_from_pulls(pull, CFG.robot), CFG.robot)
    error = float(np.linalg.norm(tip - model))
    print(f"bend {direction_rad:.2f} rad {amplitude_mm:g} mm: MuJoCo {np.round(tip, 1)} "
          f"kinematic {np.round(model, 1)} mm, {error:.2f} mm apart, settled in {took:.2f} s")
    assert took < 3.0
    assert error < TIP_TOLERANCE_MM
    body = weightless.backbone_mm()  # the truth's body ends at the tip, along the model's
    assert np.linalg.norm(body[-1] - tip) < 1e-6
    model_body = kinematics.backbone_points(kinematics.shape_from_pulls(pull, CFG.robot),
                                            CFG.robot, CFG.mujoco.links_per_unit
                                            * CFG.robot.units_per_section)
    assert np.abs(body - model_body).max() < 2 * TIP_TOLERANCE_MM


def test_gravity_sags_the_bent_tip_a_little():
    """The explored largest bend's tip drops under the arm's weight (6 units of 10 g), by
    more than 0.1 mm (the tendons' stretch alone, 0.6 N on 50 N/mm, is 0.01 mm) and less
    than 5 mm: against the sections' EI alone the weight's moment (0.6 N at about half the
    tip's 114 mm reach) would bend the arm by tens of mm; the position-held tendons carry
    most of it. Straight, the arm stands: gravity along its axis does not buckle it."""
    pull = agonist_pulls(0.0, CFG.controller.amplitude_max_mm, CFG.robot)
    tips = {}
    for gravity in (False, True):
        arm = PhysicalArm(physics(gravity=gravity, friction=False))
        straight = arm.tip_mm()
        arm.set_pulls(pull)
        arm.settle(3.0)
        tips[gravity] = arm.tip_mm()
    sag = tips[True] - tips[False]
    print(f"arm of {6 * CFG.mujoco.unit_mass_kg * 1e3:g} g: straight tip with gravity "
          f"{np.round(straight, 3)} mm; bent tip moves {np.round(sag, 2)} mm "
          f"({np.linalg.norm(sag):.2f} mm)")
    assert np.allclose(straight, [0.0, 0.0, 252.0], atol=0.5)
    assert -5.0 < sag[2] < -0.1
    assert np.linalg.norm(sag) < 5.0


def _step_response(bend_damping_nms: float) -> dict[str, float]:
    """The tip's x after a step of the explored largest bend, from rest, weightless and
    without friction, sampled every 1 ms for 2 s: its final value (the last 0.2 s), the
    overshoot, the first trough's depth below it, the 2% settling time, and the dominant
    mode's damping ratio and natural frequency from the logarithmic decrement of the
    ringing's half-cycle extrema after the first swing."""
    arm = PhysicalArm(physics(gravity=False, friction=False,
                              bend_damping_nms_per_rad=bend_damping_nms))
    arm.set_pulls(agonist_pulls(0.0, CFG.controller.amplitude_max_mm, CFG.robot))
    t, x = [], []
    for _ in range(2000):
        arm.step(1e-3)
        t.append(arm.t_s)
        x.append(arm.tip_mm()[0])
    t, x = np.array(t), np.array(x)
    final = float(x[t > 1.8].mean())
    error = x - final
    outside = np.nonzero(np.abs(error) > 0.02 * abs(final))[0]
    settling = float(t[outside[-1] + 1]) if outside.size else 0.0
    # The ringing's extrema: where the error changes sign, the largest |error| between.
    crossings = np.nonzero(np.diff(np.sign(error)) != 0)[0]
    extrema = [a + int(np.argmax(np.abs(error[a:b]))) for a, b in itertools.pairwise(crossings)]
    # After the first swing (the whip, force-limited), while above the numerical floor.
    extrema = [i for i in extrema[1:] if abs(error[i]) > 0.1][:8]
    decrement = float(np.mean(np.log(np.abs(error[extrema[:-1]]) / np.abs(error[extrema[1:]]))))
    zeta = decrement / math.hypot(math.pi, decrement)  # half-cycle decrement pi z / sqrt(1-z^2)
    omega_n = math.pi / float(np.mean(np.diff(t[extrema]))) / math.sqrt(1.0 - zeta**2)
    return {"final": final, "overshoot": float(x.max()) - final,
            "first_trough": float(-error[extrema[0]]), "settling": settling, "zeta": zeta,
            "omega_n": omega_n, "predicted": 4.0 / (zeta * omega_n)}


def test_a_step_rings_and_settles_as_the_bend_damping_sets():
    """A step to the explored largest bend (28 mm on the distal tendon at once) first whips the tip
    far past its final x: the position actuators (50 N/mm on a 28 mm error) start at their force
    limit (130 N) on the 60 g arm, a first swing the bend damping hardly changes (measured: 68 mm,
    60%, with mujoco.bend_damping_nms_per_rad; 62 mm, 54%, with a tenth of it). After it the arm
    rings in its dominant mode (about 6.6 Hz) and the bend damping (0.02 N m s/rad on each ball
    joint, an assumption) sets the decay: the logarithmic decrement of the ringing gives a damping
    ratio of 0.28 (0.066 with a tenth: the actuators' own damping and the axial slides give the
    rest), so the 2% settling time of a second-order mode, 4 / (zeta omega_n), is 0.34 s (1.62 s
    with a tenth); measured 0.31 s (1.60 s), the first trough 27 mm below the final x (74 mm with a
    tenth). Asserted: the ratio in [0.15, 0.45]; the 2% settling within 0.5 s and, for both
    dampings, within 30% of 4 / (zeta omega_n); a tenth of the damping rings more (ratio below half,
    a deeper first trough) and settles later (more than twice as long)."""
    chosen, tenth = _step_response(BEND_DAMPING), _step_response(BEND_DAMPING / 10)
    for name, r in (("chosen", chosen), ("a tenth", tenth)):
        print(f"bend damping {name}: final x {r['final']:.1f} mm, overshoot "
              f"{r['overshoot']:.1f} mm ({100 * r['overshoot'] / r['final']:.0f}%), first "
              f"trough {r['first_trough']:.1f} mm below, 2% settling {r['settling']:.3f} s; "
              f"zeta {r['zeta']:.3f}, {r['omega_n'] / (2 * math.pi):.2f} Hz, "
              f"4/(zeta omega_n) {r['predicted']:.3f} s")
    assert chosen["overshoot"] > 0.0
    assert 0.15 < chosen["zeta"] < 0.45
    assert chosen["settling"] < 0.5
    for r in (chosen, tenth):
        assert abs(r["settling"] - r["predicted"]) < 0.3 * r["predicted"]
    assert tenth["zeta"] < chosen["zeta"] / 2
    assert tenth["first_trough"] > chosen["first_trough"]
    assert tenth["settling"] > 2 * chosen["settling"]


def test_a_back_and_forth_sweep_shows_the_friction_loop():
    """The joints' dry friction (mujoco.bend_friction_nm, fitted by sim.fit_physics to a loop
    of TARGET_LOOP_FRACTION of the tip's travel) leaves the tip behind on the way back: at
    the same pull in the lower half of the sweep it stands farther out than on the way up
    (measured: 1.8-3.8 mm; near the largest bend the legs cross within 1 mm), the loop as
    wide as fitted (within a quarter of it), while the whole arm's bending angle, which the tendons'
    lengths fix, follows the pull on both legs, linearly to about 60 degrees (paper IV.A).
    Without friction there is no loop."""
    rubbing, smooth = sweep(CFG), sweep(physics(friction=False))
    for name, s in (("friction", rubbing), ("none", smooth)):
        print(f"{name}: loop {s.loop_mm:.2f} mm of {s.travel_mm:.1f} mm travel "
              f"({100 * s.loop_mm / s.travel_mm:.2f}%); bend at the largest "
              f"{s.bend_up_deg[-1]:.1f} deg, R^2 {s.linearity_r2:.5f}; tip x down - up "
              f"{np.round(s.tip_down_mm[:, 0] - s.tip_up_mm[:, 0], 2)} mm")
    assert abs(rubbing.loop_mm / rubbing.travel_mm - TARGET_LOOP_FRACTION) \
        < TARGET_LOOP_FRACTION / 4
    lower = slice(1, len(rubbing.amplitude_mm) // 2)
    assert np.all(rubbing.tip_down_mm[lower, 0] - rubbing.tip_up_mm[lower, 0] > 1.0)
    assert smooth.loop_mm < 0.01
    for s in (rubbing, smooth):
        assert abs(s.bend_up_deg[-1] - 60.0) < 3.0
        assert s.linearity_r2 > 0.999
        assert np.abs(s.bend_down_deg - s.bend_up_deg).max() < 1.0


def test_friction_in_the_holes_alone_opens_a_loop_that_stops_growing_once_the_tendons_stick():
    """The tendons' friction in the plates' holes (mujoco.hole_friction, a capstan; the
    joints' off): at 0.02 the tendons slide through the holes and the loop is narrow; from
    0.1 they stick, and the loop stays 1-2% of the travel (measured 1.41% at 0.1, 1.45% at
    0.2, 1.44% at 0.75), narrower than the joints' fitted 3%: the tendons' lengths hold the
    tip's path, the friction only where the bend sits along the arm. The bending angle
    follows the pull as without it. Without hole friction the arm has its 9 tendons alone."""
    assert PhysicalArm(CFG).model.ntendon == 9
    holes = {mu: physics(friction=False, hole_friction=mu) for mu in (0.02, 0.2)}
    assert PhysicalArm(holes[0.2]).model.ntendon == 9 + 3 * (1 + 3 + 5)
    sweeps = {mu: sweep(cfg) for mu, cfg in holes.items()}
    for mu, s in sweeps.items():
        print(f"hole friction {mu}: loop {s.loop_mm:.2f} mm of {s.travel_mm:.1f} mm "
              f"({100 * s.loop_mm / s.travel_mm:.2f}%), bend {s.bend_up_deg[-1]:.1f} deg")
    stuck = sweeps[0.2]
    assert 0.01 < stuck.loop_mm / stuck.travel_mm < 0.02
    assert sweeps[0.02].loop_mm < stuck.loop_mm / 2
    assert abs(stuck.bend_up_deg[-1] - 60.0) < 3.0 and stuck.linearity_r2 > 0.999


POSES = [agonist_pulls(direction, amplitude, CFG.robot)
         for amplitude in (0.0, 4.0, 8.0, CFG.controller.amplitude_max_mm)
         for direction in np.arange(0.0, 2 * math.pi, math.pi / 4)][7:]
"""Straight, then 8 directions at 3 amplitudes up to the explored largest."""


def test_the_sensors_sit_where_the_kinematic_model_puts_them(weightless):
    """Origins within 1.5 mm and axes within 1 degree of tendril.kinematics.sensor_poses at
    the same pulls (the links' polygon, the tendons' stretch), over the exploration's bends.
    Beyond them, at the reach's largest amplitude (14 mm) between two routes, the models
    part by up to 11 mm (docs/physics.md): the kinematic model lets the distal antagonist go
    slack, the MuJoCo arm keeps it just taut (0.1 N), a shape on the edge between the two."""
    worst_mm, worst_deg = 0.0, 0.0
    for pull in POSES:
        weightless.set_pulls(pull)
        weightless.settle(3.0)
        origins, axes = weightless.sensor_poses_mm()
        model_origins, model_axes = kinematics.sensor_poses(
            kinematics.shape_from_pulls(pull, CFG.robot), CFG.robot, CFG.sensors)
        worst_mm = max(worst_mm, float(np.linalg.norm(origins - model_origins, axis=1).max()))
        cosines = np.clip(np.sum(axes * model_axes, axis=1), -1.0, 1.0)
        worst_deg = max(worst_deg, float(np.degrees(np.arccos(cosines)).max()))
    print(f"sensors over {len(POSES)} poses: origins at most {worst_mm:.2f} mm, axes "
          f"{worst_deg:.2f} deg from the kinematic model's")
    assert worst_mm < 1.5
    assert worst_deg < 1.0


def ray_tolerance_mm(range_mm: float) -> float:
    """Half the device's noise (sensors.noise_mm + noise_fraction * range): the rays sample
    the cone 2 degrees apart (6 rings), and the nearest point of a sphere between them is up
    to d^2 delta^2 / 2r farther (measured: 1.0 mm at 400 mm, 1.95 at 425 mm on a sphere
    that grazes the edge; with 4 rings 6 mm)."""
    return 0.5 * (CFG.sensors.noise_mm + CFG.sensors.noise_fraction * range_mm)
GRAZE_DEG = 3.5
"""A sphere that meets the cone only within this of its edge may fall between the rays."""


def _spheres_around(origin: np.ndarray, axis: np.ndarray, rng: np.random.Generator
                    ) -> list[Target]:
    """Spheres of the paper's two sizes in front of a sensor, some across its cone's edge."""
    spheres = []
    for radius in (50.0, 80.0):
        for distance in (120.0, 250.0, 400.0):
            off = rng.normal(size=3)
            off -= off @ axis * axis
            off /= np.linalg.norm(off)
            angle = math.radians(rng.uniform(0.0, 25.0))
            direction = math.cos(angle) * axis + math.sin(angle) * off
            spheres.append(Target(center_mm=tuple(origin + (distance + radius) * direction),
                                  radius_mm=radius))
    return spheres


def test_the_rays_range_as_the_cone_sphere_model_does():
    """Each sensor's rays (mujoco.ray_rings) against the analytic cone of sim.proximity_model
    at the MuJoCo sensor's own pose, over the poses and spheres in front of each sensor
    (one at a time): both see nothing, or both the same range within `ray_tolerance_mm`,
    except a sphere that only grazes the cone's edge, which the rays may miss."""
    rng = np.random.default_rng(7)
    arm = PhysicalArm(WEIGHTLESS)
    half = math.radians(CFG.sensors.cone_deg) / 2
    compared, grazed, worst = 0, 0, 0.0
    for pull in POSES[::3]:
        arm.set_pulls(pull)
        arm.settle(3.0)
        origins, axes = arm.sensor_poses_mm()
        for sensor in range(3):
            for target in _spheres_around(origins[sensor], axes[sensor], rng):
                arm.move_targets((target,))
                rays = arm.ranges_mm()
                cone = cone_sphere_range(origins, axes, half, [target.center_mm],
                                         [target.radius_mm])
                for i in range(3):
                    if math.isinf(cone[i]):
                        assert math.isinf(rays[i]), (pull, i, target, rays[i])
                    elif math.isinf(rays[i]):
                        grazed += 1
                        v = np.asarray(target.center_mm) - origins[i]
                        outside = math.degrees(math.acos(v @ axes[i] / np.linalg.norm(v))
                                               - half)
                        across = math.degrees(math.asin(target.radius_mm / np.linalg.norm(v)))
                        assert outside > across - GRAZE_DEG, (pull, i, target)
                    else:
                        compared += 1
                        assert cone[i] <= rays[i] + 1e-3  # the rays sample the cone
                        worst = max(worst, (rays[i] - cone[i]) / ray_tolerance_mm(cone[i]))
    print(f"{compared} ranges compared, rays at most {worst:.2f} of the tolerance beyond the "
          f"cone model; {grazed} grazing spheres missed by the rays")
    assert compared > 100
    assert worst < 1.0


REACHABLE = [(name, p) for name in ("default", "paper_100", "paper_160")
             for p in load_scenario(name).placements if p.reachable]


@pytest.mark.parametrize(("scenario", "placement"), REACHABLE,
                         ids=[p.name for _, p in REACHABLE])
def test_the_arm_never_sinks_into_a_reachable_target(scenario, placement):
    """The servos drive the arm from straight to the bend of the workspace sample
    (sim.workspace, amplitudes to the reach's largest) that the kinematic model puts
    deepest into the target, at the servos' speed, and hold it there for 1 s: the arm
    meets the sphere (MuJoCo's gap reaches 0) and never sinks more than 1 mm into it."""
    cfg = CFG
    samples = sample(cfg)
    centres, radii = target_arrays(placement.targets)
    gaps = np.linalg.norm(samples.body_points[:, :, None, :] - centres, axis=-1) \
        - radii - body_radius_mm(cfg.robot)[:, None]
    deepest = int(np.argmin(gaps.min(axis=(1, 2))))
    pull = sample_pulls(cfg)[deepest]
    world = PhysicalWorld(cfg, placement.targets)
    gap = []
    for tick in range(round(3.0 / cfg.sim.tick_s)):
        world.step(pull, cfg.sim.tick_s, tick)
        gap.append(world.arm.gap_mm())
    print(f"{scenario} {placement.name}: kinematic model {gaps.min():.1f} mm into it; MuJoCo "
          f"gap at least {min(gap):.2f} mm, last {gap[-1]:.2f} mm")
    assert min(gap) <= 0.0
    assert min(gap) > -1.0


def test_targets_moved_on_the_bench_leave_the_arm_as_it_was(weightless):
    """A `sim/disturb` that moves the targets rebuilds the model: the arm goes on from the
    same state (tip unchanged) and the sensors see the new sphere."""
    pull = agonist_pulls(0.5, CFG.controller.amplitude_max_mm, CFG.robot)
    weightless.set_pulls(pull)
    weightless.step(0.2)
    origins, axes = weightless.sensor_poses_mm()
    tip = weightless.tip_mm()
    ahead = Target(center_mm=tuple(origins[0] + 200.0 * axes[0]), radius_mm=50.0)
    weightless.move_targets((ahead,))
    assert np.allclose(weightless.tip_mm(), tip, atol=1e-9)
    assert weightless.ranges_mm()[0] == pytest.approx(150.0, abs=0.5)
    weightless.step(0.5)
    weightless.move_targets(())
    assert math.isinf(weightless.ranges_mm()[0]) and math.isinf(weightless.gap_mm())


PUSH_TICK = 10


def _pushed_tips(cfg: Config, ticks: int = 160) -> dict[int, SimTruth]:
    """The sim's truth, tick by tick, of the straight arm held still for `ticks` lockstep
    ticks through PhysicalWorld.step, as the sim process steps it."""
    world = PhysicalWorld(cfg, ())
    goal = np.zeros(cfg.robot.motor_count)
    return {n: world.step(goal, cfg.sim.tick_s, n).truth for n in range(1, ticks + 1)}


def test_a_pushed_tip_swings_and_settles_where_the_friction_holds_it():
    """`mujoco.impulse_tick`: the tip plate takes 0.02 N s sideways through one tick. Before
    it the arm is still; the push swings the tip 2-5 mm (measured 3.2) and it settles within
    SETTLED_MM of where it ends in 1-3 s (measured 2.4 s; the joints' dry friction keeps it
    a little off its first rest); without the push nothing moves. Run twice, once beside a
    CPU hog: the same tips, byte for byte."""
    pushed = config.override(CFG, {"mujoco.impulse_tick": PUSH_TICK,
                                   "mujoco.impulse_n_s": [0.02, 0.0, 0.0]})
    truth = _pushed_tips(pushed)
    with cpu_hog():
        again = _pushed_tips(pushed)
    assert all(truth[n].tip_mm.tobytes() == again[n].tip_mm.tobytes() for n in truth)
    tips = np.array([truth[n].tip_mm for n in sorted(truth)])
    rest = tips[0]
    before = np.linalg.norm(tips[: PUSH_TICK - 1] - rest, axis=1)
    after = np.linalg.norm(tips[PUSH_TICK - 1:] - rest, axis=1)
    assert before.max() < 0.05 and 2.0 < after.max() < 5.0, (before.max(), after.max())
    measured = settling(truth, PUSH_TICK, sorted(truth), CFG.sim.tick_s)
    assert 1.0 < measured["settling_s"] < 3.0 and measured["disturbed_rms_mm"] > 0.2, measured
    still = np.array([t.tip_mm for t in _pushed_tips(CFG, 60).values()])
    assert np.linalg.norm(still - still[0], axis=1).max() < 0.05
