"""The pure rules of the behaviours, against hand-computed values (paper III.A-B)."""

import itertools
import math

import numpy as np
import pytest

from agents.arbiter import composed
from agents.bend import agonist_pulls, agonist_shortening, bend_vector
from agents.circumnutation import schedule
from agents.reach import towards
from agents.resist import antagonist_pulls, antagonist_shortening
from tendril import config, kinematics
from tendril.messages import BendCmd
from tendril.pacing import Pacer, StepClock

CFG = config.load()
ROBOT = CFG.robot
D = np.array(ROBOT.tendon_offset_mm)


# ---- bend: primitive (i)

@pytest.mark.parametrize("k", range(6))
def test_the_six_principal_directions_pull_one_tendon_or_two_adjacent(k):
    s = agonist_shortening(math.radians(60 * k), 6.0, ROBOT)
    pulled = np.flatnonzero(s[0] > 1e-9)
    if k % 2 == 0:  # a route's own angle: that tendon alone
        assert pulled.tolist() == [k // 2]
    else:  # the bisector of two routes: those two, equally
        assert pulled.tolist() == sorted([(k // 2) % 3, (k // 2 + 1) % 3])
        assert s[0, pulled[0]] == pytest.approx(s[0, pulled[1]])
    assert s[0].max() == pytest.approx(6.0)
    # every section alike: shortenings scale with the tendon offset (same bend angle)
    assert s / D[:, None] == pytest.approx(np.broadcast_to(s[0] / D[0], s.shape))


def test_route_zero_pulls_by_hand():
    pulls = agonist_pulls(0.0, 6.0, ROBOT)
    seg = 6.0 * D / D[0]  # 6, 5.4, 4.8 mm on route 0 of sections 0, 1, 2
    expected = np.zeros(9)
    expected[[0, 3, 6]] = np.cumsum(seg)
    assert pulls == pytest.approx(expected)


def test_between_principal_directions_the_pattern_blends_continuously():
    s30 = agonist_shortening(math.radians(30), 6.0, ROBOT)[0]
    assert s30[0] > s30[1] > 0 and s30[2] == 0
    directions = np.linspace(0, 2 * math.pi, 721)
    patterns = np.array([agonist_shortening(d, 6.0, ROBOT)[0] for d in directions])
    assert np.abs(np.diff(patterns, axis=0)).max() < 0.1  # 0.5 deg steps, no jump


@pytest.mark.parametrize("direction_deg", [0, 37, 60, 145, 240, 300])
def test_a_bend_commands_every_section_alike_toward_its_direction(direction_deg):
    direction = math.radians(direction_deg)
    pulls = agonist_pulls(direction, 6.0, ROBOT)
    # the command: under the all-taut kinematic map every section bends through one angle
    seg = kinematics.segment_lengths(pulls, ROBOT)
    commanded = kinematics.curvature_from_lengths(seg, D) * seg.mean(axis=1)
    assert commanded == pytest.approx(np.full(3, commanded[0]), rel=1e-9)
    # the arm: the leading agonist of every section stays taut and carries the bend; the
    # arm bends toward the command, each section within 15% of the others. (A distal
    # tendon's moment grows with d_j, so the least-energy shape may leave a proximal
    # antagonist or second agonist slightly slack.)
    shape = kinematics.shape_from_pulls(pulls, ROBOT)
    leading = agonist_shortening(direction, 6.0, ROBOT).argmax(axis=1) + 3 * np.arange(3)
    assert not shape.slack[leading].any()
    assert shape.bend_rad == pytest.approx(np.full(3, shape.bend_rad.mean()), rel=0.15)
    for plane in shape.plane_rad:
        assert math.remainder(plane - direction, 2 * math.pi) == pytest.approx(0.0, abs=0.05)


def test_no_amplitude_no_pull():
    assert agonist_pulls(1.0, 0.0, ROBOT) == pytest.approx(np.zeros(9))
    assert agonist_pulls(1.0, -3.0, ROBOT) == pytest.approx(np.zeros(9))


# ---- resist: primitive (ii)

AGONIST = np.array([[6.0, 0.0, 0.0], [5.4, 0.0, 0.0], [4.8, 0.0, 0.0]])
ROUTES = ROBOT.route_angle_rad


def test_resistance_off_restores_nothing():
    assert antagonist_shortening(AGONIST, "off", 2.0, np.ones(3), ROUTES) == pytest.approx(0.0)


def test_constant_resistance_pulls_every_antagonist_by_the_restoring_length():
    r = antagonist_shortening(AGONIST, "constant", 2.0, np.zeros(3), ROUTES)
    assert r == pytest.approx(np.array([[0, 2.0, 2.0]] * 3))
    pulls = antagonist_pulls(agonist_pulls(0.0, 6.0, ROBOT), np.zeros(9), "constant", 2.0, ROBOT)
    assert pulls == pytest.approx([0, 2, 2, 0, 4, 4, 0, 6, 6])  # routed: 2 mm per section


def test_proportional_resistance_is_alpha_times_the_agonist():
    alpha = np.array([0.5, 0.25, 1.0])
    r = antagonist_shortening(AGONIST, "proportional", 99.0, alpha, ROUTES)
    assert r == pytest.approx(np.array([[0, 3.0, 3.0], [0, 1.35, 1.35], [0, 4.8, 4.8]]))
    # alpha = 1: every segment of the section shortens alike; the section shortens, unbent
    seg = ROBOT.section_length_mm - (AGONIST + antagonist_shortening(
        AGONIST, "proportional", 0.0, np.ones(3), ROUTES))
    assert kinematics.curvature_from_lengths(seg, D) == pytest.approx(np.zeros(3), abs=1e-12)


def test_two_agonists_leave_one_antagonist():
    agonist = np.array([[3.0, 3.0, 0.0]] * 3)
    r = antagonist_shortening(agonist, "proportional", 0.0, np.full(3, 0.5), ROUTES)
    assert r == pytest.approx(np.array([[0, 0, 1.5]] * 3))


@pytest.mark.parametrize("direction_deg", [10, 37, 95.8, 145, 222, 300])
@pytest.mark.parametrize("mode", ["constant", "proportional"])
def test_between_principal_directions_the_restoring_bend_is_opposite_and_keeps_the_direction(
        direction_deg, mode):
    """The antagonists pull the bend straight back: the section's bend vector shrinks by
    the restoring length and keeps its direction; the routes only shorten."""
    agonist = agonist_shortening(math.radians(direction_deg), 6.0, ROBOT)
    alpha = np.array([0.5, 0.25, 1.0])
    restore = antagonist_shortening(agonist, mode, 2.0, alpha, ROUTES)
    assert (restore >= 0).all() and (restore == 0).any(axis=1).all()
    amplitude = 6.0 * D / D[0]
    left = amplitude - (2.0 if mode == "constant" else alpha * amplitude)
    unit = np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg))])
    assert bend_vector(agonist + restore, ROUTES) == pytest.approx(left[:, None] * unit)


def test_proportional_alpha_comes_from_the_curvature_of_the_present_pulls():
    straight = antagonist_pulls(agonist_pulls(0.0, 6.0, ROBOT), np.zeros(9), "proportional",
                                0.0, ROBOT)
    assert straight == pytest.approx(np.zeros(9))  # a straight arm has alpha 0
    present = agonist_pulls(0.0, 6.0, ROBOT)
    alpha = kinematics.alpha(present, ROBOT)
    assert (alpha > 0).all() and (alpha <= 1).all()
    pulls = antagonist_pulls(present, present, "proportional", 0.0, ROBOT)
    seg = np.cumsum(alpha * 6.0 * D / D[0])
    assert pulls[[1, 4, 7]] == pytest.approx(seg) and pulls[[2, 5, 8]] == pytest.approx(seg)
    assert pulls[[0, 3, 6]] == pytest.approx(0.0)


# ---- circumnutation: abstract (i)

C = CFG.controller


def test_the_circular_shift_turns_counter_clockwise_in_100_steps():
    n = C.steps_per_rotation
    assert n == 100
    directions = [schedule(i, C)[0] for i in range(n)]
    assert directions == pytest.approx([2 * math.pi * i / n for i in range(n)])
    assert schedule(n, C)[0] == pytest.approx(0.0)  # the next rotation starts over


def test_the_amplitude_rises_once_per_rotation_up_to_the_maximum():
    n, total = C.steps_per_rotation, C.steps_per_rotation * C.rotations
    amplitudes = [schedule(i, C)[1] for i in range(total)]
    per_rotation = [set(amplitudes[r * n:(r + 1) * n]) for r in range(C.rotations)]
    assert all(len(a) == 1 for a in per_rotation)
    levels = [a.pop() for a in per_rotation]
    assert levels[0] == C.amplitude_start_mm and levels[-1] == pytest.approx(C.amplitude_max_mm)
    assert all(b > a for a, b in itertools.pairwise(levels))
    assert schedule(total, C) is None


def test_a_step_is_held_for_its_time_whatever_the_readings_rate():
    lockstep = StepClock(C.step_s)
    t, steps = 0.0, []
    for _ in range(3000):  # simulated time, a sum of 20 ms ticks, as the simulator keeps it
        steps.append(lockstep.step(t))
        t += 0.02
    assert steps == [tick // 3 for tick in range(3000)]
    on_the_arm = StepClock(C.step_s)
    readings_at_30_hz = [on_the_arm.step(1.8e9 + i / 30) for i in range(9)]  # wall time
    assert readings_at_30_hz == [0, 0, 1, 1, 2, 2, 3, 3, 4]


def test_a_jump_of_the_readings_clock_is_skipped_not_swept():
    clock = StepClock(C.step_s)
    assert clock.step(1.8e9) == 0  # a first reading stamped with wall time, then sim time
    assert [clock.step(0.02 * i) for i in range(1, 7)] == [0, 0, 0, 1, 1, 1]
    assert clock.step(0.14 + 3600.0) == 1  # a wall clock set an hour ahead
    assert clock.step(0.16 + 3600.0) == 2


def test_the_reachings_ticks_last_their_time_whatever_the_readings_rate():
    """In lockstep a tick per reading; on the wall clock a tick per 20 ms of the readings'
    time: 50 in a second at 30 readings a second, and a reading 0.31 s late moves the plan
    on by the 15 ticks it missed, not one."""
    lockstep = Pacer(0.02)
    assert [lockstep.ticks(tick, 0.02 * tick) for tick in range(5)] == [1] * 5
    pacer = Pacer(0.02)
    at_30_hz = [pacer.ticks(-1, 1.8e9 + i / 30) for i in range(31)]
    assert sum(at_30_hz) == 51 and set(at_30_hz) == {1, 2}
    assert pacer.ticks(-1, 1.8e9 + 1.31) == 15
    pacer.restart()
    assert pacer.ticks(-1, 1.8e9 + 5.0) == 1  # the first reading after the plan was made
    assert pacer.ticks(-1, 1.8e9 + 5.0 + 0.001) == 0  # readings faster than ticks


def test_max_amplitude_bends_the_arm_about_60_degrees():
    shape = kinematics.shape_from_pulls(agonist_pulls(0.0, C.amplitude_max_mm, ROBOT), ROBOT)
    total, _ = kinematics.bend_angle(shape)
    assert math.degrees(float(total)) == pytest.approx(ROBOT.max_bend_deg, abs=1.0)


# ---- arbiter and reach


def test_the_arbiter_sums_clips_and_rate_limits():
    a, b = np.full(9, 3.0), np.array([1.0, -5, 0, 0, 0, 0, 0, 0, 50])
    goal = composed(np.zeros(9), [a, b], max_pull_mm=40.0, step_mm=100.0)
    assert goal == pytest.approx([4, 0, 3, 3, 3, 3, 3, 3, 40])
    slow = composed(np.zeros(9), [a, b], max_pull_mm=40.0, step_mm=1.0)
    assert slow == pytest.approx([1, 0, 1, 1, 1, 1, 1, 1, 1])


def test_reach_moves_the_short_way_round():
    start = BendCmd(direction_rad=math.radians(350), amplitude_mm=2.0, source="c")
    goal = BendCmd(direction_rad=math.radians(10), amplitude_mm=6.0, source="r")
    half = towards(start, goal, 0.5)
    assert math.remainder(half.direction_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert half.amplitude_mm == 4.0
    assert towards(start, goal, 1.0).direction_rad % (2 * math.pi) == pytest.approx(
        math.radians(10))


@pytest.mark.parametrize("direction_deg", [0, 23, 60, 100, 180, 299])
def test_bend_of_reads_a_bend_back_from_its_pulls(direction_deg):
    from agents.bend import bend_of

    direction, amplitude = bend_of(agonist_pulls(math.radians(direction_deg), 7.5, ROBOT), ROBOT)
    assert math.remainder(direction - math.radians(direction_deg), 2 * math.pi) == (
        pytest.approx(0.0, abs=1e-12))
    assert amplitude == pytest.approx(7.5)


def test_bend_of_reads_where_the_tip_was_while_the_distal_sections_lagged():
    """Pulls caught mid-sweep: the proximal section at 96 deg, the distal ones still behind
    at 80 and 65 deg (their tendons pull more and the servos follow late). The bend read
    back puts the tip within 0.5 mm of where those pulls put it; the proximal section's
    own bend would put it over 10 mm away."""
    from agents.bend import bend_of, proximal_bend_of

    sections = [agonist_shortening(math.radians(d), 10.3, ROBOT)[j]
                for j, d in enumerate((96, 80, 65))]
    pulls = kinematics.pulls_for_segments(ROBOT.section_length_mm - np.array(sections), ROBOT)
    tip = kinematics.forward(pulls, ROBOT).tip_mm

    def miss_mm(bend: tuple[float, float]) -> float:
        return float(np.linalg.norm(kinematics.forward(agonist_pulls(*bend, ROBOT), ROBOT).tip_mm
                                    - tip))

    assert miss_mm(bend_of(pulls, ROBOT)) < 0.5
    assert miss_mm(proximal_bend_of(pulls, ROBOT)) > 10.0
