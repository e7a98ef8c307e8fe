"""The knowledge base (paper III.B (iii)): its pure rules, then the agent through real
processes: what it stores, what it answers, what survives a kill -9."""

import threading
import time

import pytest

from agents.knowledge import (
    HISTORY_PAGE,
    NOT_RECORDED,
    PAIR_WAIT_S,
    UNTIL_WAIT_S,
    best,
    in_effect,
    pulls_at,
    window,
)
from tendril import keys
from tendril.frames import seal
from tendril.messages import (
    BendCmd,
    KnowledgeHistory,
    KnowledgeRecord,
    MotorState,
    Phase,
    Proximity,
    Pull,
    ResistMode,
    decode,
    encode,
)
from tests.conftest import wait_for

ARM = "arm0"
NO_TARGET = 4


def record(tick: int, sensed: float | None, phase: str = "explore") -> KnowledgeRecord:
    return KnowledgeRecord(
        t=0.1 * tick, tick=tick, phase=phase, direction_rad=0.1 * tick, amplitude_mm=1.0,
        bend_source="circumnutation", resist_mode="off", restore_mm=0.0,
        pull_names=("bend",), pull_mm=((float(tick),) * 9,), motor_pull_mm=(0.0,) * 9,
        range_mm=(sensed, None, None), sensed_mm=sensed)


def reading(tick: int, *ranges: float | None) -> Proximity:
    return Proximity(t=0.1 * tick, tick=tick, range_mm=ranges,
                     status=tuple(0 if r is not None else NO_TARGET for r in ranges))


# ---- pure rules

def test_the_sensed_distance_is_the_least_valid_range():
    assert reading(0, 120.0, 80.0, 95.0).sensed_mm == 80.0
    assert reading(0, None, 80.0, None).sensed_mm == 80.0
    assert reading(0, None, None, None).sensed_mm is None
    flagged = Proximity(range_mm=(50.0, 90.0, None), status=(1, 0, NO_TARGET))
    assert flagged.sensed_mm == 90.0  # a range with a failing status is not valid


def test_best_is_the_least_sensed_distance_and_the_earliest_of_equals():
    records = [record(0, 120.0), record(1, None), record(2, 90.0), record(3, 95.0),
               record(4, 90.0), record(5, None)]
    assert best(records).tick == 2
    assert best([record(0, None), record(1, None)]) is None
    assert best([]) is None


def test_best_filters_by_phase_and_by_tick():
    records = [record(0, 100.0, phase=""), record(1, 90.0), record(2, 80.0), record(3, 85.0),
               record(4, 10.0, phase="reach")]
    assert best(records).tick == 4
    assert best(records, phase="explore").tick == 2
    assert best(records, phase="explore", until=1).tick == 1
    assert best(records, until=0).tick == 0
    assert best(records, phase="explore", until=0) is None
    assert best(records, phase="done") is None


def test_a_reading_pairs_with_the_commands_of_earlier_ticks_and_its_own_motor_state():
    # in lockstep the command of tick n answers reading n, so it is not behind reading n
    cmds = [BendCmd(tick=n, direction_rad=float(n), amplitude_mm=1.0, source="c")
            for n in range(4)]
    assert in_effect(cmds, 3).tick == 2
    assert in_effect(cmds, 3, same_tick=True).tick == 3
    assert in_effect(cmds, 0) is None
    assert in_effect(cmds, 9).tick == 3
    assert in_effect(cmds, -1).tick == 3  # realtime: the newest...
    realtime = [BendCmd(t=float(n), direction_rad=1.0, amplitude_mm=1.0, source="c")
                for n in range(4)]
    assert in_effect(realtime, -1, t=2.5) is realtime[2]  # ...sent by the reading's time
    assert in_effect(realtime, -1, t=0.5) is realtime[0]
    assert in_effect(realtime, -1, t=-1.0) is None
    assert in_effect(realtime, 5) is realtime[3]  # tick -1 counts as before any tick
    assert in_effect([], 5) is None


def test_the_motor_pulls_at_a_readings_time_are_interpolated_between_states():
    states = [MotorState(t=t, pull_mm=(p,) + (0.0,) * 8, current_ma=(0.0,) * 9,
                         temperature_c=(30.0,) * 9, hw_error=(0,) * 9, torque_on=True)
              for t, p in ((1.0, 0.0), (2.0, 4.0), (4.0, 8.0))]
    assert pulls_at(states, 1.5)[0] == 2.0
    assert pulls_at(states, 3.0)[0] == 6.0
    assert pulls_at(states, 2.0)[0] == 4.0
    assert pulls_at(states, 0.5)[0] == 0.0 and pulls_at(states, 9.0)[0] == 8.0  # nearest
    assert pulls_at([], 1.0) is None


def test_a_history_window_is_ticks_inclusive_then_skip_then_a_page():
    records = [record(n, float(n)) for n in range(10)]
    assert [r.tick for r in window(records, 2, 4)] == [2, 3, 4]
    assert [r.tick for r in window(records, None, 1)] == [0, 1]
    assert [r.tick for r in window(records, 7, None)] == [7, 8, 9]
    assert [r.tick for r in window(records, 2, None, skip=5)] == [7, 8, 9]
    assert [r.tick for r in window(records, None, None, skip=3, limit=2)] == [3, 4]
    many = [record(n, None) for n in range(HISTORY_PAGE + 7)]
    assert len(window(many, None, None)) == HISTORY_PAGE
    assert len(window(many, None, None, skip=HISTORY_PAGE)) == 7


# ---- the agent, through real processes

def put(session, key: keys.Key, msg) -> None:
    session.put(key.on(ARM), encode(msg))


def ask(session, key: keys.Key, parameters: str = "", timeout_s: float = 5.0):
    """The decoded reply, or the error text."""
    selector = key.on(ARM) + (f"?{parameters}" if parameters else "")
    replies = list(session.get(selector, timeout=timeout_s))
    assert len(replies) == 1, f"{len(replies)} replies to {selector}"
    if replies[0].ok is None:
        return replies[0].err.payload.to_string()
    return decode(key.message, replies[0].ok.payload.to_bytes())


def history(session, parameters: str = "") -> KnowledgeHistory:
    return ask(session, keys.KNOWLEDGE_HISTORY, parameters)


def start(spawn, client, run_dir, *args: str):
    proc = spawn("agents.knowledge", "--run-dir", str(run_dir), *args)

    def up():
        replies = list(client.get(keys.KNOWLEDGE_HISTORY.on(ARM), timeout=1.0))
        return replies and replies[0].ok is not None

    wait_for(up, 15, "the knowledge agent to answer")
    return proc


DISTANCES = [120.0, 100.0, 90.0, 95.0, 90.0, None, 110.0, 70.0, 50.0]
"""The sensed distance of each tick; ticks 2 and 4 tie for the best of the exploration,
which ends at tick 6 (readings from tick 7 on are of the reach phase)."""


def one_tick(client, n: int, sensed: float | None = None) -> None:
    """Tick n as the network sends it in lockstep: the simulator's motor state and reading
    (at DISTANCES[n] unless `sensed`), then the behaviours' answers to it. Sent in a burst,
    they may reach the agent in another order than this (a subscriber thread per key)."""
    put(client, keys.MOTOR_STATE, MotorState(
        t=0.1 * n, tick=n, pull_mm=(float(n),) * 9, current_ma=(0.0,) * 9,
        temperature_c=(25.0,) * 9, hw_error=(0,) * 9, torque_on=True))
    sensed = DISTANCES[n] if sensed is None else sensed
    put(client, keys.SENSOR_PROXIMITY, reading(n, sensed, None, None))
    if n == 0:
        put(client, keys.PHASE, Phase(t=0.0, tick=0, phase="explore"))
    if n == 6:
        put(client, keys.PHASE, Phase(t=0.6, tick=6, phase="reach"))
        put(client, keys.RESIST_MODE, ResistMode(t=0.6, tick=6, mode="proportional",
                                                 restore_mm=2.0))
    put(client, keys.BEND_CMD, BendCmd(t=0.1 * n, tick=n, direction_rad=0.1 * n,
                                       amplitude_mm=float(n), source="circumnutation"))
    put(client, keys.pull("bend"), Pull(t=0.1 * n, tick=n, pull_mm=(n + 0.5,) * 9))


def test_the_agent_stores_every_reading_and_answers_best_and_history(spawn, client, tmp_path):
    start(spawn, client, tmp_path)
    assert "no target sensed yet" in ask(client, keys.KNOWLEDGE_BEST)
    for n in range(len(DISTANCES)):
        one_tick(client, n)
    put(client, keys.SENSOR_PROXIMITY, reading(8, 50.0, None, None))  # tick 8 sent again
    wait_for(lambda: len(history(client).records) >= len(DISTANCES), 10, "every tick stored")

    stored = history(client)
    assert [r.tick for r in stored.records] == list(range(len(DISTANCES)))
    assert [r.sensed_mm for r in stored.records] == DISTANCES
    assert stored.tick == 8
    assert [r.phase for r in stored.records] == [""] + ["explore"] * 6 + ["reach"] * 2

    explored = ask(client, keys.KNOWLEDGE_BEST, "phase=explore")
    assert explored == stored.records[2]
    # reading 2 came of the commands of tick 1 and of the motors at tick 2
    assert (explored.direction_rad, explored.amplitude_mm) == (pytest.approx(0.1), 1.0)
    assert explored.bend_source == "circumnutation"
    assert explored.pull_names == ("bend",) and explored.pull_mm == ((1.5,) * 9,)
    assert explored.motor_pull_mm == (2.0,) * 9
    assert explored.range_mm == (90.0, None, None)
    assert explored.resist_mode == "" and explored.restore_mm == 0.0
    reaching = stored.records[7]
    assert (reaching.resist_mode, reaching.restore_mm) == ("proportional", 2.0)

    assert ask(client, keys.KNOWLEDGE_BEST).tick == 8
    assert ask(client, keys.KNOWLEDGE_BEST, "phase=explore;until=1").tick == 1
    assert "no target sensed yet" in ask(client, keys.KNOWLEDGE_BEST, "phase=explore;until=0")
    assert "until='x'" in ask(client, keys.KNOWLEDGE_BEST, "until=x")
    assert [r.tick for r in history(client, "from=2;to=4").records] == [2, 3, 4]
    assert [r.tick for r in history(client, "from=2;skip=4").records] == [6, 7, 8]


def test_a_killed_agent_resumes_with_everything_it_stored(spawn, client, tmp_path):
    agent = start(spawn, client, tmp_path)
    for n in range(len(DISTANCES)):
        one_tick(client, n)
    wait_for(lambda: len(history(client).records) == len(DISTANCES), 10, "every tick stored")
    before = history(client)
    best_before = ask(client, keys.KNOWLEDGE_BEST, "phase=explore")

    agent.kill()
    agent.wait(5)
    store = tmp_path / f"knowledge.{ARM}.msgpack"
    with store.open("ab") as f:  # as if it had died mid-write
        f.write(seal(encode(best_before))[:25])
    agent = start(spawn, client, tmp_path, "--resume")
    assert history(client) == before
    assert ask(client, keys.KNOWLEDGE_BEST, "phase=explore") == best_before
    put(client, keys.SENSOR_PROXIMITY, reading(8, 50.0, None, None))  # resent: not new
    put(client, keys.SENSOR_PROXIMITY, reading(9, 40.0, None, None))
    wait_for(lambda: len(history(client).records) == 10, 10, "tick 9 stored")
    after = history(client)
    assert after.records[:9] == before.records and after.records[9].sensed_mm == 40.0

    agent.kill()  # the cut file took the new frame whole: a second restart reads it all
    agent.wait(5)
    start(spawn, client, tmp_path, "--resume")
    assert history(client) == after
    assert ask(client, keys.KNOWLEDGE_BEST).tick == 9


def test_an_agent_started_afresh_moves_another_episodes_file_aside(spawn, client, tmp_path):
    agent = start(spawn, client, tmp_path)
    one_tick(client, 0)
    wait_for(lambda: len(history(client).records) == 1, 10, "tick 0 stored")
    agent.terminate()
    agent.wait(5)
    first = (tmp_path / f"knowledge.{ARM}.msgpack").read_bytes()
    start(spawn, client, tmp_path)
    assert history(client).records == ()
    assert (tmp_path / f"knowledge.{ARM}.1.msgpack").read_bytes() == first


def test_best_until_waits_for_the_tick_to_be_stored(spawn, client, tmp_path):
    start(spawn, client, tmp_path)
    for n in range(3):
        one_tick(client, n, sensed=100.0)
    answers = []

    def asking():
        started = time.monotonic()
        answers.append(ask(client, keys.KNOWLEDGE_BEST, "phase=explore;until=5"))
        answers.append(time.monotonic() - started)

    thread = threading.Thread(target=asking)
    thread.start()
    time.sleep(0.4)
    for n in range(3, 6):
        one_tick(client, n, sensed=60.0 - n)
    thread.join(10)
    found, waited = answers
    assert found.tick == 5 and found.sensed_mm == 55.0 and waited >= 0.3

    started = time.monotonic()  # a tick that does not come: an error, never a partial best
    answer = ask(client, keys.KNOWLEDGE_BEST, "until=99", timeout_s=UNTIL_WAIT_S + 5)
    assert answer.startswith(NOT_RECORDED) and "tick 99 (newest 5)" in answer
    assert UNTIL_WAIT_S - 0.1 <= time.monotonic() - started < UNTIL_WAIT_S + 2


def state_at(t: float, pull: float) -> MotorState:
    return MotorState(t=t, pull_mm=(pull,) * 9, current_ma=(0.0,) * 9,
                      temperature_c=(30.0,) * 9, hw_error=(0,) * 9, torque_on=True)


def sensed_at(t: float, range_mm: float) -> Proximity:
    return Proximity(t=t, range_mm=(None, range_mm, 60.0), status=(NO_TARGET, 0, 0))


@pytest.mark.alone
def test_a_realtime_reading_waits_for_the_motors_state_of_its_time(spawn, client, tmp_path):
    """On the wall clock each `t` is when the value was measured: the record takes the
    commands sent by the reading's time and the motor pulls interpolated to it, once a
    state of that time has come; with none within PAIR_WAIT_S, the newest."""
    start(spawn, client, tmp_path)
    put(client, keys.BEND_CMD, BendCmd(t=10.0, direction_rad=1.0, amplitude_mm=3.0,
                                       source="reach"))
    put(client, keys.RESIST_MODE, ResistMode(t=10.5, mode="constant", restore_mm=1.5))
    put(client, keys.MOTOR_STATE, state_at(11.0, 1.0))
    time.sleep(0.1)  # heard before the reading: these come from other processes
    put(client, keys.SENSOR_PROXIMITY, sensed_at(12.0, 42.0))
    put(client, keys.BEND_CMD, BendCmd(t=12.5, direction_rad=2.0, amplitude_mm=4.0,
                                       source="reach"))  # sent after the reading's time
    time.sleep(0.3)
    assert history(client).records == ()  # no motors' state of its time yet
    put(client, keys.MOTOR_STATE, state_at(13.0, 3.0))
    (got,) = wait_for(lambda: history(client).records, 1.0, "the reading stored")
    assert (got.t, got.tick, got.sensed_mm, got.range_mm) == (12.0, -1, 42.0,
                                                              (None, 42.0, 60.0))
    assert (got.direction_rad, got.amplitude_mm, got.bend_source) == (1.0, 3.0, "reach")
    assert (got.resist_mode, got.restore_mm) == ("constant", 1.5)
    assert got.pull_names == () and got.motor_pull_mm == (2.0,) * 9  # halfway: 11 -> 13
    assert ask(client, keys.KNOWLEDGE_BEST) == got

    # the servo driver falls silent: stored with the newest state once a reading is
    # PAIR_WAIT_S younger
    put(client, keys.SENSOR_PROXIMITY, sensed_at(20.0, 30.0))
    put(client, keys.SENSOR_PROXIMITY, sensed_at(20.0 + PAIR_WAIT_S / 2, 31.0))
    time.sleep(0.3)
    assert len(history(client).records) == 1
    put(client, keys.SENSOR_PROXIMITY, sensed_at(20.0 + 2 * PAIR_WAIT_S, 32.0))
    stored = wait_for(lambda: len(history(client).records) == 3 and history(client).records,
                      1.0, "the two older readings stored")
    assert [r.sensed_mm for r in stored] == [42.0, 30.0, 31.0]
    assert stored[1].motor_pull_mm == stored[2].motor_pull_mm == (3.0,) * 9
    assert stored[2].direction_rad == 2.0  # the command of t 12.5 was in effect by then
