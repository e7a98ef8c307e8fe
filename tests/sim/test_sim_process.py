"""The simulator process driven through a real router, in lockstep and in realtime."""

import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from tendril import config, keys, kinematics
from tendril.messages import Estop, MotorGoal, SimDisturb, Target, encode
from tests.conftest import Heard, wait_for
from tests.tendril.test_agent import info_of

GOAL = (4.0, 0.0, 0.0, 8.0, 0.0, 0.0, 12.0, 0.0, 0.0)


def sensor0_at_rest():
    """Sensor 0 by hand: azimuth 60 deg, 20 mm out, on the tip plate (z = 252 mm),
    looking 30 deg outward from the tip axis."""
    az, tilt = math.radians(60.0), math.radians(30.0)
    origin = np.array([20.0 * math.cos(az), 20.0 * math.sin(az), 252.0])
    axis = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    return origin, axis


@pytest.fixture
def bench(tmp_path):
    """A config whose scenario puts a 100 mm sphere 250 mm in front of sensor 0, no noise."""
    origin, axis = sensor0_at_rest()
    centre = origin + 300.0 * axis
    scenario = tmp_path / "front.toml"
    scenario.write_text(
        'name = "front"\ndescription = "a target in front of sensor 0"\n[[placements]]\n'
        f'name = "front"\ntargets = [{{center_mm = {centre.tolist()}, radius_mm = 50.0}}]\n'
        "reachable = false\nobservable = true\n")

    def write(lockstep: bool, physics: str = "kinematic"):
        path = tmp_path / f"sim-{lockstep}-{physics}.toml"
        path.write_text(f'[sim]\nscenario = "{scenario}"\nlockstep = {str(lockstep).lower()}\n'
                        f'physics = "{physics}"\n'
                        "[sensors]\nnoise_mm = 0.0\nnoise_fraction = 0.0\n")
        return str(path)

    return write


class Listen:
    """The decoded messages of some keys: `listen[key]`, those of `key` so far."""

    def __init__(self, session, *watched: keys.Key):
        self.heard = {key: Heard(session, key) for key in watched}

    def __getitem__(self, key: keys.Key) -> list:
        return self.heard[key]()


def test_lockstep_advances_one_tick_per_goal_and_tracks_it(spawn, client, bench):
    listen = Listen(client, keys.CLOCK, keys.MOTOR_STATE, keys.SENSOR_PROXIMITY,
                    keys.SIM_TRUTH)
    spawn("sim", "--config", bench(lockstep=True))
    wait_for(lambda: all(listen[k] for k in (keys.CLOCK, keys.SENSOR_PROXIMITY, keys.SIM_TRUTH)),
             20, "tick 0 of the simulator")  # each key's subscriber hears in its own time
    reading = listen[keys.SENSOR_PROXIMITY][-1]
    assert reading.tick == 0
    assert reading.range_mm[0] == pytest.approx(250.0, abs=1e-6)
    assert reading.range_mm[1:] == (None, None) and reading.status == (0, 4, 4)
    truth = listen[keys.SIM_TRUTH][-1]
    assert truth.tip_mm == pytest.approx((0.0, 0.0, 252.0))
    # no goal, no tick: only tick 0 is ever sent, however long we wait
    time.sleep(1.0)
    assert {c.tick for c in listen[keys.CLOCK]} == {0}
    goal = client.declare_publisher(keys.MOTOR_GOAL.on("arm0"))
    for tick in range(60):
        goal.put(encode(MotorGoal(t=0.0, tick=tick, pull_mm=GOAL)))
        wait_for(lambda t=tick: any(c.tick == t + 1 for c in listen[keys.CLOCK]), 10,
                 f"tick {tick + 1}")
    clocks = [c for c in listen[keys.CLOCK] if c.tick > 0]
    assert [c.tick for c in clocks] == list(range(1, 61))
    assert clocks[-1].t == pytest.approx(60 * 0.02)
    state = next(s for s in listen[keys.MOTOR_STATE] if s.tick == 60)
    assert state.pull_mm == pytest.approx(GOAL)
    # pulling route 0 in every section bends the arm toward +x, off the straight line
    truth = next(s for s in listen[keys.SIM_TRUTH] if s.tick == 60)
    assert truth.tip_mm[0] > 20.0 and abs(truth.tip_mm[1]) < 1e-6 and truth.tip_mm[2] < 252.0
    model = kinematics.forward(np.asarray(state.pull_mm), config.load().robot)
    assert truth.tip_mm == pytest.approx(tuple(model.tip_mm))
    assert truth.slack == tuple(model.shape.slack) and not truth.slack[6]


@pytest.mark.alone
def test_realtime_steps_on_the_wall_clock_toward_the_latest_goal(spawn, client, bench):
    listen = Listen(client, keys.MOTOR_STATE, keys.CLOCK)
    spawn("sim", "--config", bench(lockstep=False))
    wait_for(lambda: len(listen[keys.MOTOR_STATE]) > 5, 20, "realtime motor states")
    goal = client.declare_publisher(keys.MOTOR_GOAL.on("arm0"))
    goal.put(encode(MotorGoal(t=0.0, tick=-1, pull_mm=GOAL)))
    wait_for(lambda: listen[keys.MOTOR_STATE][-1].pull_mm == pytest.approx(GOAL), 10,
             "the servos to reach the goal")
    states = listen[keys.MOTOR_STATE]
    assert all(s.tick == -1 for s in states) and not listen[keys.CLOCK]
    start = len(states)
    time.sleep(1.0)
    rate = len(listen[keys.MOTOR_STATE]) - start
    assert 25 <= rate <= 55  # 50 Hz nominal, on a loaded 2-core machine


def test_disturbances_move_the_target_and_offset_a_tendon(spawn, client, bench):
    from tendril.messages import SimDisturb, Target

    listen = Listen(client, keys.SENSOR_PROXIMITY, keys.SIM_TRUTH)
    spawn("sim", "--config", bench(lockstep=False))
    wait_for(lambda: listen[keys.SENSOR_PROXIMITY] and
             listen[keys.SENSOR_PROXIMITY][-1].range_mm[0] is not None, 20, "the target seen")
    disturb = client.declare_publisher(keys.SIM_DISTURB.on("arm0"))
    far = Target(center_mm=(0.0, 0.0, -900.0), radius_mm=50.0)
    offset = (0.0,) * 6 + (6.0, 0.0, 0.0)  # the tip tendon of route 0 lost 6 mm
    disturb.put(encode(SimDisturb(tendon_offset_mm=offset, targets=(far,))))
    wait_for(lambda: listen[keys.SIM_TRUTH] and listen[keys.SIM_TRUTH][-1].targets == (far,),
             10, "the target moved")  # a step's truth comes after its reading
    wait_for(lambda: listen[keys.SENSOR_PROXIMITY][-1].range_mm == (None, None, None), 5,
             "the sensors to see nothing: the target is out of their range")
    truth = listen[keys.SIM_TRUTH][-1]
    assert truth.tip_mm[0] > 5.0  # the shortened tendon bends the arm toward route 0


def test_the_physical_arm_answers_on_the_same_keys_and_takes_disturbances(spawn, client,
                                                                          bench):
    """`sim.physics = "mujoco"`: the same keys and lockstep. The sensor's rays see the sphere
    250 mm ahead (within a millimetre: they sample the cone); after 60 ticks of the goal the
    servos stand at it, the pulled distal tendon carries the bend's tension (its current), the
    tip stands within 3 mm of the kinematic model's (the joints' friction holds it up to
    the 3.8 mm of the fitted loop, docs/physics.md); a `sim/disturb` moves the
    target out of sight and shortens a tendon, which bends the arm further."""
    listen = Listen(client, keys.CLOCK, keys.MOTOR_STATE, keys.SENSOR_PROXIMITY,
                    keys.SIM_TRUTH)
    spawn("sim", "--config", bench(lockstep=True, physics="mujoco"))
    wait_for(lambda: all(listen[k] for k in (keys.CLOCK, keys.SENSOR_PROXIMITY, keys.SIM_TRUTH)),
             30, "tick 0 of the physical simulator")
    reading = listen[keys.SENSOR_PROXIMITY][-1]
    assert reading.range_mm[0] == pytest.approx(250.0, abs=1.0)
    assert reading.range_mm[1:] == (None, None) and reading.status == (0, 4, 4)
    assert listen[keys.SIM_TRUTH][-1].tip_mm == pytest.approx((0.0, 0.0, 252.0), abs=0.5)
    lockstep_ticks(client, listen, GOAL, 60)
    state = next(s for s in listen[keys.MOTOR_STATE] if s.tick == 60)
    assert state.pull_mm == pytest.approx(GOAL)
    print(f"currents {np.round(state.current_ma, 1)} mA")
    assert state.current_ma[6] > 10.0 + max(state.current_ma[7:])  # the pulled distal tendon
    truth = next(s for s in listen[keys.SIM_TRUTH] if s.tick == 60)
    model = kinematics.forward(np.asarray(state.pull_mm), config.load().robot)
    assert np.linalg.norm(np.subtract(truth.tip_mm, model.tip_mm)) < 3.0
    assert len(truth.backbone_mm) == 13 and not truth.contact
    far = Target(center_mm=(0.0, 0.0, -900.0), radius_mm=50.0)
    client.put(keys.SIM_DISTURB.on("arm0"), encode(SimDisturb(
        tendon_offset_mm=(0.0,) * 6 + (6.0, 0.0, 0.0), targets=(far,))))
    time.sleep(0.5)  # an immediate input: taken before the next tick
    lockstep_ticks(client, listen, GOAL, 120)
    truth = next(s for s in listen[keys.SIM_TRUTH] if s.tick == 120)
    assert truth.targets == (far,)
    assert next(s for s in listen[keys.SENSOR_PROXIMITY] if s.tick == 120).range_mm == (
        None, None, None)
    assert truth.tip_mm[0] > model.tip_mm[0] + 5.0


def lockstep_ticks(client, listen: Listen, goal_mm: tuple[float, ...], ticks: int) -> None:
    """Send the goal of every tick from 0 to `ticks` - 1, each once its tick has come."""
    goal = client.declare_publisher(keys.MOTOR_GOAL.on("arm0"))
    for tick in range(ticks):
        wait_for(lambda t=tick: any(c.tick == t for c in listen[keys.CLOCK]), 10, f"tick {tick}")
        goal.put(encode(MotorGoal(t=0.0, tick=tick, pull_mm=goal_mm)))
    wait_for(lambda: any(c.tick == ticks for c in listen[keys.CLOCK]), 10, f"tick {ticks}")


FORGED = (100.0,) * 4 + (-100.0,) + (100.0,) * 4
"""A forged goal: far beyond motors.max_pull_mm (40 mm), and one tendon asked to push."""


def test_a_forged_goal_of_100_mm_moves_no_simulated_motor_beyond_the_limit(spawn, client,
                                                                             bench):
    """In lockstep, goals of 100 mm for 3 s of simulated time: every motor stops at 40 mm
    (the servo model alone would go on to 100), the one asked -100 mm stays at 0."""
    listen = Listen(client, keys.CLOCK, keys.MOTOR_STATE)
    sim = spawn("sim", "--config", bench(lockstep=True))
    lockstep_ticks(client, listen, FORGED, 150)
    pulls = np.array([s.pull_mm for s in listen[keys.MOTOR_STATE]])
    assert pulls.max() <= 40.0 and pulls[:, 4].min() == 0.0
    assert pulls[-1] == pytest.approx([40.0] * 4 + [0.0] + [40.0] * 4)
    sim.send_signal(signal.SIGTERM)
    assert "motor/goal #1 of tick 0 clipped to [0, 40] mm and 60 mm/s" in sim.communicate(10)[0]


def test_a_forged_goal_moves_no_simulated_motor_faster_than_the_arbiters_rate(
        spawn, client, bench, tmp_path):
    """With the rate at 5 mm/s, slower than the servos' profile: 0.1 mm per tick at most."""
    path = tmp_path / "slow.toml"
    path.write_text(Path(bench(lockstep=True)).read_text() +
                    "[arbiter]\nmax_rate_mm_per_s = 5.0\n")
    listen = Listen(client, keys.CLOCK, keys.MOTOR_STATE)
    spawn("sim", "--config", str(path))
    lockstep_ticks(client, listen, FORGED, 50)
    for state in listen[keys.MOTOR_STATE]:
        assert max(state.pull_mm) <= 0.1 * state.tick + 1e-9, state


def test_a_disturbance_beyond_the_bounds_is_refused_and_counted(spawn, client, bench):
    """65 targets, a centre or a radius out of the box, a tendon offset beyond 40 mm: each
    refused, counted and logged; the targets stay; a disturbance within the bounds moves."""
    listen = Listen(client, keys.SIM_TRUTH)
    sim = spawn("sim", "--config", bench(lockstep=False))
    wait_for(lambda: listen[keys.SIM_TRUTH], 20, "the simulator's truth")
    targets = listen[keys.SIM_TRUTH][-1].targets
    near = Target(center_mm=(0.0, 0.0, 400.0), radius_mm=50.0)
    still = (0.0,) * 9
    refused = [SimDisturb(tendon_offset_mm=still, targets=(near,) * 65),
               SimDisturb(tendon_offset_mm=still, targets=(Target(center_mm=(0.0, 5001.0, 0.0),
                                                                  radius_mm=50.0),)),
               SimDisturb(tendon_offset_mm=still, targets=(Target(center_mm=(0.0, 0.0, 400.0),
                                                                  radius_mm=0.0),)),
               SimDisturb(tendon_offset_mm=(41.0, *still[1:]), targets=None)]
    for disturbance in refused:
        client.put(keys.SIM_DISTURB.on("arm0"), encode(disturbance))
    wait_for(lambda: getattr(info_of(client, "sim"), "dropped_payloads", None) == 4, 10,
             "4 refused")  # its info answers once it is live, a moment after its first truth
    assert listen[keys.SIM_TRUTH][-1].targets == targets
    client.put(keys.SIM_DISTURB.on("arm0"), encode(SimDisturb(tendon_offset_mm=still,
                                                              targets=(near,) * 64)))
    wait_for(lambda: listen[keys.SIM_TRUTH][-1].targets == (near,) * 64, 10, "64 targets")
    sim.send_signal(signal.SIGTERM)
    out = sim.communicate(10)[0]
    for why in ("65 targets, at most 64", "target 0's centre beyond +-5000 mm",
                "target 0's radius 0 mm not in (0, 1000]", "a tendon offset beyond +-40 mm"):
        assert f"on sim/disturb: refused: {why}" in out, out[-3000:]


def test_an_estop_holds_the_simulated_motors_until_it_is_cleared(spawn, client, bench):
    """On its own, whatever the goals say: the world steps on, the motors stay."""
    states = Heard(client, keys.MOTOR_STATE)
    clock = Heard(client, keys.CLOCK)
    spawn("sim", "--config", bench(lockstep=True))
    wait_for(lambda: clock.last, 20, "tick 0 of the simulator")
    goal = client.declare_publisher(keys.MOTOR_GOAL.on("arm0"))

    def ticks(first: int, count: int, pull_mm: tuple[float, ...]) -> float:
        for tick in range(first, first + count):
            goal.put(encode(MotorGoal(t=0.0, tick=tick, pull_mm=pull_mm)))
            wait_for(lambda t=tick: clock.last.tick == t + 1, 10, f"tick {tick + 1}")
        return states.last.pull_mm[0]

    moving = ticks(0, 40, GOAL)
    assert moving > 1.0
    client.put(keys.ESTOP.on("arm0"), encode(Estop(reason="test")))
    time.sleep(0.3)
    held = states.last.pull_mm[0]
    after = ticks(40, 40, (0.0,) * 9)
    assert after == pytest.approx(held, abs=0.05), "the motors followed a goal under estop"
    client.put(keys.ESTOP.on("arm0"), encode(Estop(reason="over", clear=True)))
    time.sleep(0.3)
    assert ticks(80, 40, (0.0,) * 9) < held - 1.0
