"""The knowledge base: the paper's abstract behaviour III.B (iii), "learning from history":
every reading stored with the configuration behind it, and the best of them found for the
reaching phase (docs/protocol.md, Keys)."""

from __future__ import annotations

import math
import time
from collections import defaultdict, deque
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TypeVar

import zenoh

from tendril import keys
from tendril.agent import Agent, answers, every, on
from tendril.knowledge_store import KnowledgeStore
from tendril.messages import (
    MOTORS,
    BendCmd,
    EpisodeResult,
    KnowledgeHistory,
    KnowledgeRecord,
    Message,
    MotorState,
    Phase,
    Proximity,
    Pull,
    ResistMode,
    encode,
)
from tendril.throttle import worth_a_line

UNTIL_WAIT_S = 10.0
"""How long `knowledge/best?until=N` waits for tick N to be recorded: long enough for a
loaded machine, since an answer from fewer records would change the episode."""
WAITING_MAX = 64
"""Queries of `knowledge/best` that may wait for their tick at once; one more is answered
at once with an error starting "busy"."""
EXPIRE_EVERY_S = 0.25
"""How often the waiting queries are looked at for their time-out."""
HISTORY_PAGE = 5000
"""The most records one `knowledge/history` reply holds."""
HEARD = 64
"""Messages kept per input key to pair with the readings: the last few ticks' suffice."""
PAIR_WAIT_S = 0.5
"""How long after a realtime reading a motors' state of its time may come: ten bus cycles
at 57600 baud; after that the reading is stored with the newest state."""
LOG_UNPAIRED_EVERY = 1000
"""Readings stored without a motors' state of their time: the first logged, then one line
every this many."""
NO_TARGET = "no target sensed yet"
NOT_RECORDED = "not recorded yet"

M = TypeVar("M", bound=Message)


# -- the rule, as plain functions ----------------------------------------------------------

def best(records: Iterable[KnowledgeRecord], phase: str | None = None,
         until: int | None = None) -> KnowledgeRecord | None:
    """The configuration "that has the least distance with the external stimulus" (III.C
    (ii)): the record of least `sensed_mm`, the earliest of equals, among those of `phase`
    and of tick <= `until` when given; None if none sensed anything."""
    candidates = (r for r in records
                  if r.sensed_mm is not None
                  and (phase is None or r.phase == phase)
                  and (until is None or r.tick <= until))
    return min(candidates, key=lambda r: r.sensed_mm, default=None)


def in_effect(heard: Sequence[M], tick: int, *, same_tick: bool = False,
              t: float = math.inf) -> M | None:
    """The newest of `heard` (oldest first) in effect when the reading of `tick` was taken.

    In lockstep the simulator publishes tick n after stepping with the goal of tick n-1
    (docs/protocol.md, Lockstep), so the commands behind reading n are those of ticks before n;
    one of tick n, sent in answer to that very reading, is not. The motors' state of
    reading n is that of tick n itself (`same_tick`). A message of tick -1 counts as
    before any tick; outside lockstep (`tick` -1) the newest sent by the reading's time
    `t` is in effect.
    """
    for msg in reversed(heard):
        if (msg.t <= t) if tick < 0 else (msg.tick < tick or (same_tick and msg.tick == tick)):
            return msg
    return None


def pulls_at(states: Sequence[MotorState], t: float) -> tuple[float, ...] | None:
    """The motors' pulls at time `t`, interpolated linearly between the states (oldest
    first) measured either side of it; the nearest state when `t` is outside them, None
    with no state."""
    after = next((i for i, s in enumerate(states) if s.t >= t), None)
    if after is None or after == 0:
        return states[-1 if after is None else 0].pull_mm if states else None
    before, later = states[after - 1], states[after]
    span = later.t - before.t
    share = (t - before.t) / span if span > 0 else 1.0
    return tuple(a + share * (b - a) for a, b in zip(before.pull_mm, later.pull_mm,
                                                     strict=True))


def window(records: Sequence[KnowledgeRecord], start: int | None, end: int | None,
           skip: int = 0, limit: int = HISTORY_PAGE) -> list[KnowledgeRecord]:
    """The records of ticks `start` to `end` inclusive (either open when None), in order,
    without the first `skip` of them, at most `limit`."""
    chosen = [r for r in records
              if (start is None or r.tick >= start) and (end is None or r.tick <= end)]
    return chosen[skip:skip + limit]


# -- the agent ----------------------------------------------------------------------------

class Knowledge(Agent):
    """Learning from history (paper III.B (iii)): store every reading with the bending and
    resistance configuration behind it; answer knowledge/best and knowledge/history."""

    publishes = (keys.KNOWLEDGE_RECORD,)
    ended_at = -1
    """The tick of the episode's result, in lockstep; -1 before it."""

    def setup(self) -> None:
        """The records go to `<run dir>/knowledge.<arm>.msgpack` as they come
        (tendril.knowledge_store: a frame each, checksummed, damage skipped when loading),
        fsynced at each phase change and at exit. An agent started with `--resume` loads
        what its predecessor stored, then replays its journal, storing no record twice; one
        started afresh moves a file it finds aside."""
        self.heard: defaultdict[str, deque[Message]] = defaultdict(lambda: deque(maxlen=HEARD))
        self.base = KnowledgeStore(Path(self.args.run_dir), self.arm, self.log,
                                   self.args.resume)
        self.records = self.base.records
        self.stored_before = len(self.records)
        """Records the predecessor stored: the first readings its journal replays."""
        self.realtime_stored = 0
        self.unpaired_stored = 0
        self.unpaired: deque[Proximity] = deque()
        """Realtime readings waiting for the motors' state of their time, oldest first."""
        self.waiting: list[tuple[zenoh.Query, str | None, int, float]] = []
        """(query, phase, until, deadline) of the `knowledge/best` queries waiting for tick
        `until` to be recorded, oldest first."""
        if self.records:
            self.log.info("%d records loaded from %s", len(self.records), self.base.path)

    def teardown(self) -> None:
        self.pair(force=True)
        self.base.sync()
        self.base.close()

    # what the arm does, heard as it happens

    @on(keys.BEND_CMD)
    def bend(self, cmd: BendCmd) -> None:
        self.heard[keys.BEND_CMD.expr].append(cmd)

    @on(keys.PULL_ANY)
    def pull(self, pull: Pull, key: str) -> None:
        self.heard[key].append(pull)

    @on(keys.MOTOR_STATE)
    def motors(self, state: MotorState) -> None:
        self.heard[keys.MOTOR_STATE.expr].append(state)
        self.pair()

    @on(keys.RESIST_MODE)
    def resist(self, mode: ResistMode) -> None:
        self.heard[keys.RESIST_MODE.expr].append(mode)

    @on(keys.PHASE)
    def phase(self, phase: Phase) -> None:
        self.heard[keys.PHASE.expr].append(phase)
        self.base.sync()  # the phase's records on the disk itself

    @on(keys.EPISODE_RESULT)
    def over(self, result: EpisodeResult) -> None:
        """In lockstep the episode ends at the result's tick, and that tick's reading is not
        stored: handled before it (handlers run in the order written), the result makes
        the knowledge base the same whether this agent is stopped before that tick's
        reading comes or after."""
        if result.tick >= 0:
            self.ended_at = result.tick

    @on(keys.SENSOR_PROXIMITY, out=keys.KNOWLEDGE_RECORD)
    def sense(self, reading: Proximity) -> KnowledgeRecord | None:
        """Store the reading with the configuration behind it, once: "as the system moves,
        its bending configuration, resistance to bending configuration, and sensory data is
        stored over time, forming a knowledge base"; in the exploration phase "the traversed
        configurations and respective distance to the target are saved in a knowledge base"
        (III.C).

        In lockstep the agent handles a tick once it has all of it (tendril.lockstep), the
        reading after the other messages of its tick (the handlers' order above), so the
        record of tick n is the same whatever order the messages came in. Each record is
        published as stored, on `knowledge/record`; in lockstep the simulator waits for it
        before it steps, so the world moves on only once the tick is in the knowledge base,
        and a knowledge agent that is killed is waited for and resumes (docs/protocol.md,
        Recovery): no tick goes unrecorded. A tick is stored once (a copy, or a tick
        replayed after a restart, is not stored again), and none from the tick of the
        episode's result on. On the wall clock (tick -1) the reading waits for the motors'
        state of its time (`pair`)."""
        if 0 <= self.ended_at <= reading.tick:
            return None
        if reading.tick < 0:
            self.unpaired.append(reading)
            self.pair()
            return None
        record = self.record_of(reading)
        if not self.records or record.tick > self.records[-1].tick:
            self.store(record)
        return record

    def pair(self, force: bool = False) -> None:
        """Store the realtime readings whose time the motors' state has reached, in order:
        those PAIR_WAIT_S apart from the newest reading (older, or of a clock gone wrong),
        or all when `force`d, with what there is. Everything used is in the messages, so
        a resumed agent's replay pairs them alike and skips as many as its predecessor
        stored.

        Each `t` is when the value was measured (the reading's, the middle of its
        measurement; the motors', when the servos were read), so the record takes the
        commands sent by the reading's `t` and the motor pulls interpolated to it
        (`pulls_at`), not those of a bus cycle before (at 57600 baud the newest state is
        some 50 ms old, 3 degrees of circumnutation). With no state of its time within
        PAIR_WAIT_S of readings after it (the servo driver stopped), a reading is stored
        with the newest state."""
        states = self.heard.get(keys.MOTOR_STATE.expr, ())
        while self.unpaired:
            reading = self.unpaired[0]
            if not (force or not states or states[-1].t >= reading.t
                    or abs(self.unpaired[-1].t - reading.t) > PAIR_WAIT_S):
                return
            self.unpaired.popleft()
            if states and states[-1].t < reading.t and not force:
                self.unpaired_stored += 1
                if worth_a_line(self.unpaired_stored, 1, LOG_UNPAIRED_EVERY):
                    self.log.warning(
                        "reading of t %.3f stored with the newest motors' state, of t %.3f: "
                        "none of its time came within %.1f s (%d so far); is the servo "
                        "driver running, and are the machines' clocks synchronised (NTP)?",
                        reading.t, states[-1].t, PAIR_WAIT_S, self.unpaired_stored)
            self.realtime_stored += 1
            if self.realtime_stored > self.stored_before:
                record = self.record_of(reading)
                self.store(record)
                if not force:
                    self.publish(keys.KNOWLEDGE_RECORD, record)

    def store(self, record: KnowledgeRecord) -> None:
        self.base.append(record)
        self.answer_waiting()

    def record_of(self, reading: Proximity) -> KnowledgeRecord:
        """The record of `reading`: it, and what was in effect when it was taken
        (`in_effect`). The reading's ranges and their least valid one
        (`Proximity.sensed_mm`), with the bend command (`bend/cmd`), the resistance mode
        (`resist/mode`), each behaviour's pull (`pull/*`), the motors' pulls (`motor/state`)
        and the phase (`phase`)."""

        def heard(key: str, same_tick: bool = False):
            return in_effect(self.heard.get(key, ()), reading.tick, same_tick=same_tick,
                             t=reading.t)

        bend, mode = heard(keys.BEND_CMD.expr), heard(keys.RESIST_MODE.expr)
        phase = heard(keys.PHASE.expr)
        if reading.tick < 0:
            motor_pull = pulls_at(self.heard.get(keys.MOTOR_STATE.expr, ()), reading.t)
        else:
            motors = heard(keys.MOTOR_STATE.expr, same_tick=True)
            motor_pull = motors.pull_mm if motors else None
        pulls = {k: p for k in sorted(self.heard) if k.startswith("pull/") and (p := heard(k))
                 and (reading.tick < 0 or p.tick == reading.tick - 1)}  # the arbiter's
        return KnowledgeRecord(
            t=reading.t,
            tick=reading.tick,
            phase=phase.phase if phase else "",
            direction_rad=bend.direction_rad if bend else 0.0,
            amplitude_mm=bend.amplitude_mm if bend else 0.0,
            bend_source=bend.source if bend else "",
            resist_mode=mode.mode if mode else "",
            restore_mm=mode.restore_mm if mode else 0.0,
            pull_names=tuple(k.removeprefix("pull/") for k in pulls),
            pull_mm=tuple(p.pull_mm for p in pulls.values()),
            motor_pull_mm=motor_pull if motor_pull is not None else (0.0,) * MOTORS,
            range_mm=reading.range_mm,
            sensed_mm=reading.sensed_mm,
        )

    # the queryables: answered as they come, or once their tick is recorded

    @answers(keys.KNOWLEDGE_BEST)
    def answer_best(self, query: zenoh.Query) -> None:
        """`knowledge/best?phase=P;until=N` (both optional; Zenoh 1.x separates selector
        parameters with `;`): the `best` record of phase P and tick <= N, replied on the
        concrete key. Until the newest record has reached tick N the query waits for it (at
        most WAITING_MAX at once, each up to UNTIL_WAIT_S, none on a thread of its own), so
        that a caller asking as exploration ends gets every record up to that tick; a
        caller's time-out should exceed UNTIL_WAIT_S. With no sensed record it replies an
        error starting NO_TARGET; a bad parameter is an error too."""
        phase = query.parameters.get("phase")
        until = _int_parameter(query, "until")
        if until is None or self.recorded(until):
            self.reply_best(query, phase, until)
        elif len(self.waiting) >= WAITING_MAX:
            raise ValueError(f"busy: {WAITING_MAX} queries wait for their tick already")
        else:
            self.waiting.append((query, phase, until, time.monotonic() + UNTIL_WAIT_S))

    def recorded(self, tick: int) -> bool:
        return bool(self.records) and self.records[-1].tick >= tick

    def reply_best(self, query: zenoh.Query, phase: str | None, until: int | None) -> None:
        found = best(self.records, phase, until)
        if found is None:
            asked = "".join(f", {n}={v}" for n, v in (("phase", phase), ("until", until))
                            if v is not None)
            query.reply_err(f"{NO_TARGET} ({len(self.records)} records{asked})")
        else:
            query.reply(keys.KNOWLEDGE_BEST.on(self.arm), encode(found))
        query.drop()

    def answer_waiting(self) -> None:
        """Reply to the waiting queries whose tick is now recorded."""
        if self.waiting:
            ready = [w for w in self.waiting if self.recorded(w[2])]
            self.waiting = [w for w in self.waiting if not self.recorded(w[2])]
            for query, phase, until, _ in ready:
                self.reply_best(query, phase, until)

    @every(EXPIRE_EVERY_S)
    def expire(self) -> None:
        """A query whose tick is not recorded within UNTIL_WAIT_S: an error, never a best of
        fewer records."""
        now = time.monotonic()
        for query, _, until, _ in [w for w in self.waiting if w[3] <= now]:
            newest = self.records[-1].tick if self.records else None
            query.reply_err(f"{NOT_RECORDED}: tick {until} (newest {newest}) after "
                            f"{UNTIL_WAIT_S:.0f} s")
            query.drop()
        self.waiting = [w for w in self.waiting if w[3] > now]

    @answers(keys.KNOWLEDGE_HISTORY)
    def answer_history(self, query: zenoh.Query) -> None:
        """`knowledge/history?from=A;to=B;skip=K` (all optional): KnowledgeHistory of the
        records of ticks A to B inclusive, in the order stored, without the first K of them,
        at most HISTORY_PAGE (`window`); its `t` and `tick` are those of the newest record.
        To page: ask again with skip increased by the records received, until a reply holds
        fewer than HISTORY_PAGE."""
        start, end = _int_parameter(query, "from"), _int_parameter(query, "to")
        skip = _int_parameter(query, "skip") or 0
        if skip < 0:
            raise ValueError(f"skip={skip}: must be 0 or more")
        newest = self.records[-1] if self.records else None
        history = KnowledgeHistory(t=newest.t if newest else 0.0,
                                   tick=newest.tick if newest else -1,
                                   records=tuple(window(self.records, start, end, skip)))
        query.reply(keys.KNOWLEDGE_HISTORY.on(self.arm), encode(history))
        query.drop()


def _int_parameter(query: zenoh.Query, name: str) -> int | None:
    value = query.parameters.get(name)
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r}: must be an integer tick") from None


if __name__ == "__main__":
    Knowledge.main()
