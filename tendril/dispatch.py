"""An agent's messages to its handlers: each decoded once, in lockstep held for its tick
and handled with it in a fixed order (tendril.lockstep, docs/protocol.md, Lockstep), each
tick journaled before it is handled (tendril.journal), what the handlers publish sent once
the tick is done."""

from __future__ import annotations

import logging
import time
import traceback
from collections.abc import Generator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tendril import config, keys
from tendril.behaviour import Fatal, Input
from tendril.files import DiskError
from tendril.journal import AT_ONCE, MEMBERS, Entry, Handled, Journal, header
from tendril.lockstep import (
    LEAVING,
    Arrival,
    Member,
    Membership,
    Outgoing,
    Route,
    Stage,
    drops_of,
    parse_source,
)
from tendril.messages import BadPayload, JoinAnswer, JoinAsk, Message, TickDone, decode, encode

if TYPE_CHECKING:
    from tendril.agent import Agent
    from tendril.wire import Wire

TICK_DONE = -1
"""The input slot of the members' `tick/*` subscriptions."""


class Dispatch:
    """One agent's part of the lockstep, and the calls of its handlers. It runs under its
    process's lock (tendril.runtime), called on whichever thread the data arrived on: there
    is no hand-off between threads. A handler that yields an `Ask` goes on once the replies
    have come; meanwhile its tick stays open (what it publishes still belongs to the tick,
    and the next tick waits), and the other agents of the process go on. The wire
    (tendril.wire) puts what the dispatch sends, and follows the TickDones of the members it
    names."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        declared = agent.declared
        self.inputs = declared.inputs
        self.joins = declared.joins
        arbiter = agent.cfg.arbiter
        self.stage = Stage(agent.name, declared.in_ticks, arbiter.lockstep_timeout_s,
                           arbiter.lockstep_window,
                           drops_of(getattr(agent.args, "drop", "") or "", agent.name))
        self.membership = Membership(agent.name, {i.key.expr for i in self.inputs
                                                  if not i.immediate})
        self.wire: Wire | None = None
        """Set by the runtime once the session is open."""
        self.journal: Journal | None = None
        self.tick_t: float | None = None
        """The handled tick's time; None outside lockstep."""
        self.muted = False
        """While the journal is replayed: what the handlers publish is kept, not sent."""
        self.asking = 0
        """Asks of the tick being handled whose replies have not come: it stays open."""
        self.joined_at = 0
        """The tick this agent takes part from (Lockstep, 8)."""
        self._members: dict[str, Member] = {}
        self._members_asked: tuple[int, bool, bool] | None = None
        """What `members` was last asked with: its answer holds while they are the same."""
        self._journaled_members: dict[str, Member] = {}

    # -- what the agent publishes ----------------------------------------------------

    def publish(self, expr: str, msg: Message) -> None:
        msg = self.stage.stamp(msg, self.agent.tick, self.agent.now)
        payload = encode(msg)
        if msg.tick >= 0:
            self.stage.outbox.add(msg.tick, expr, payload)  # sent when the tick is done
        elif not self.muted:
            self.wire.send(expr, payload)

    def send_again(self, *, force: bool = False, tick: int | None = None) -> None:
        """Send again what was sent of the newest tick (or of `tick`, if it is the newest),
        as copies (Lockstep, 7); `force` skips the hold-off."""
        outbox = self.stage.outbox
        self._put(outbox.again(outbox.tick if tick is None else tick, time.monotonic(),
                               force=force))

    def close(self, tick: int) -> None:
        """Tick `tick` is handled (-1: a setup or a timer is done): send what was published
        for it, with its sources, and a TickDone if a key had nothing. Not while an ask
        holds the tick open."""
        if self.asking:
            return
        if tick >= 0 or self.stage.outbox.held:
            self._put(self.stage.close(tick, self.agent.now(), encode))

    def _put(self, sent: list[Outgoing]) -> None:
        if self.muted:
            return
        for expr, payload, attachment in sent:
            self.wire.send(expr, payload, attachment)

    # -- what comes ------------------------------------------------------------------

    def receive(self, slot: int, key: str, payload: bytes | int, attachment: bytes | None
                ) -> None:
        """A sample of input `slot` (TICK_DONE: a member's TickDone) on relative `key`: its
        payload, or the size of one too large to read."""
        if isinstance(payload, int):
            self.agent.drop(key, f"{payload} bytes, above network.max_payload_bytes "
                            f"({self.agent.cfg.network.max_payload_bytes}); not read")
        elif slot == TICK_DONE:
            self._heard_done(key.rsplit("/", 1)[1], payload, attachment)
        else:
            self._deliver(self.inputs[slot], key, payload, attachment)
        self.run_ready_ticks()

    def _deliver(self, spec: Input, key: str, payload: bytes, attachment: bytes | None) -> None:
        try:
            msg = decode(spec.key.message, payload)
        except BadPayload as e:
            self.agent.drop(key, str(e))
            return
        source = parse_source(attachment)
        members = self.members()
        claimed = members.get(source.agent) if source is not None else None
        if claimed is not None and not spec.immediate and key not in claimed.keys:
            self._forged(key, source.agent)
            return
        member = claimed is not None
        route = self.stage.route(msg, immediate=spec.immediate, member=member,
                                 again=source is not None and source.again)
        if route is Route.HOLD:
            arrival = Arrival(spec.slot, key, msg, source.agent, source.seq, payload) \
                if source else Arrival(spec.slot, key, msg, payload=payload)
            self.stage.barrier.hold(arrival, source.counts if source else None,
                                    time.monotonic())
        elif route is Route.AGAIN:
            self.send_again(tick=msg.tick)
        elif route in (Route.NOW, Route.IN_TICK):
            in_tick = route is Route.IN_TICK
            self._at(msg.tick if in_tick else -1, msg.t if in_tick else None)
            if self.journal is not None:
                self.journal.at_once(Handled(spec.slot, key, payload), self.agent.tick,
                                     self.tick_t or 0.0, in_tick)
            self.hand(spec, key, msg, run_rule=True)
            self.close(self.agent.tick)
        elif route is not Route.SEEN:
            self.agent.drop(key, f"tick {msg.tick} {route.value}")

    def _forged(self, key: str, agent: str) -> None:
        self.agent.drop(key, f"its source names {agent}, which sends nothing on it "
                        f"(Lockstep, 4: a member is heard only on its own keys)")

    def _heard_done(self, agent: str, payload: bytes, attachment: bytes | None) -> None:
        if agent not in self.members():
            return
        try:
            done = decode(TickDone, payload)
        except BadPayload as e:
            self.agent.drop(keys.tick_done(agent).expr, str(e))
            return
        if done.tick == LEAVING:
            self.membership.leaving(agent, done.leaves_at)
            return
        source = parse_source(attachment)
        route = self.stage.heard_done(agent, done, time.monotonic(),
                                      again=source is not None and source.again)
        if route is Route.AGAIN:
            self.send_again(tick=done.tick)
        elif route in (Route.FAR, Route.STRAY):
            self.agent.drop(keys.tick_done(agent).expr, f"tick {done.tick} {route.value}")

    def members(self) -> dict[str, Member]:
        """The agents this stage waits for in lockstep, each with the keys and the ticks it
        is waited for in (`Membership`); the wire follows the TickDones of each new one,
        and the journal notes every change while the lockstep runs."""
        asked = (self.membership.changes, self.stage.running, self.muted)
        if asked == self._members_asked:  # nothing came or went since
            return self._members
        members = self.membership.members()
        for agent in members:
            self.wire.follow(agent)
        if self.stage.running and members != self._journaled_members and not self.muted:
            self.journal.members(members)
            self._journaled_members = members
        self._members_asked, self._members = asked, members
        return members

    def run_ready_ticks(self) -> None:
        while not self.asking and (ready := self.stage.barrier.next_ready(self.members())):
            tick, t, arrivals = ready
            for forged in self.stage.barrier.refused:
                self._forged(forged.key, forged.source)
            self.journal.tick(tick, t, arrivals)
            self._run_tick(tick, t, arrivals)

    def _run_tick(self, tick: int, t: float, arrivals: list[Arrival]) -> None:
        """Tick `tick`: its messages to their handlers in order, then the rules."""
        self._at(tick, t)
        for join in self.joins:
            join.begin(tick)
        for arrival in arrivals:
            self.hand(self.inputs[arrival.slot], arrival.key, arrival.msg)
        for join in self.joins:
            if (args := join.tick_args()) is not None:
                self.call(join.handler, join.out, *args)
        self.close(tick)

    def _at(self, tick: int, t: float | None) -> None:
        """Handle tick `tick` of time `t` from now on (-1, None: no tick)."""
        self.agent.tick, self.tick_t = tick, t

    def hand(self, spec: Input, key: str, msg: Message, *, run_rule: bool = False) -> None:
        """Give a message of the tick being handled (or of no tick) to its handler, or to
        its rule, which runs now if `run_rule` (otherwise at the end of the tick)."""
        if spec.join is None:
            extra = (key,) if "*" in spec.key.expr else ()
            self.call(spec.handler, spec.out, msg, *extra)
            return
        spec.join.add(spec.join_slot, key, msg)
        if not run_rule:
            return
        args = spec.join.realtime_args() if msg.tick < 0 else spec.join.tick_args()
        if args is not None:
            self.call(spec.join.handler, spec.join.out, *args)

    def timer(self, handler: str, out: keys.Key | None) -> None:
        """A timer's handler; it answers no tick."""
        tick, t = self.agent.tick, self.tick_t
        self._at(-1, None)
        self.call(handler, out)
        self.close(-1)
        if self.asking:  # a tick open for an ask goes on being that tick
            self._at(tick, t)

    def call(self, handler: str, out: keys.Key | None, *args: Any) -> None:
        """Run a handler; publish what it returns on `out`; a generator is driven through
        its asks (`_drive`). An error is logged and counted, and the agent goes on."""
        try:
            result = getattr(self.agent, handler)(*args)
            if isinstance(result, Generator):
                self._drive(result, out, handler, None)
            elif out is not None and result is not None:
                self.agent.publish(out, result)
        except (DiskError, Fatal):
            raise
        except Exception:
            self._failed(handler)

    def _failed(self, handler: str) -> None:
        self.agent.handler_errors += 1
        self.agent.log.error("%s failed:\n%s", handler, traceback.format_exc())

    def _drive(self, gen: Generator, out: keys.Key | None, handler: str, replies: Any) -> None:
        """Send `replies` into the handler `gen` and run it to its next ask, which is put to
        the network (its tick kept open meanwhile); at its end, publish what it returned.
        While the journal is replayed the asks are answered at once, on this thread."""
        while True:
            try:
                ask = gen.send(replies)
            except StopIteration as end:
                if out is not None and end.value is not None:
                    self.agent.publish(out, end.value)
                return
            if not self.muted:
                break
            replies = self.wire.ask_now(ask)
        self.asking += 1
        tick, t = self.agent.tick, self.tick_t
        self.wire.ask(ask, lambda got: self._answered(gen, out, handler, got, tick, t))

    def _answered(self, gen: Generator, out: keys.Key | None, handler: str, replies: list,
                  tick: int, t: float | None) -> None:
        """The replies of an ask: the handler goes on in the tick it asked in; once no ask
        holds the tick open, it is closed, and the ticks it held up run."""
        self.asking -= 1
        self._at(tick, t)
        try:
            self._drive(gen, out, handler, replies)
        except (DiskError, Fatal):
            raise
        except Exception:
            self._failed(handler)
        if not self.asking:
            self.close(tick)
            self.run_ready_ticks()

    def warn_if_waiting(self, now: float) -> None:
        if (waiting := self.stage.waiting(now, self.members())) is not None:
            absent = self.membership.absent
            gone = f"; gone without a word, waited for: {', '.join(sorted(absent))}" \
                if absent else ""
            self.agent.log.warning("%s%s", waiting, gone)

    def leave(self) -> None:
        """Say the agent leaves the lockstep: a TickDone of tick LEAVING, from the tick after
        the newest it has sent (Lockstep, 8), which no stage can have handled without it."""
        until = max(self.stage.barrier.done, self.stage.outbox.tick) + 1
        done = TickDone(t=self.agent.now(), tick=LEAVING, sent=(), leaves_at=until)
        self.wire.send(self.stage.outbox.done_key, encode(done))

    # -- joining (Lockstep, 8) ---------------------------------------------------------

    def take_join(self, ask: JoinAsk) -> JoinAnswer:
        """Another agent's ask to take part from tick `ask.from_tick`: taken, unless the
        stage waits for one of its keys and has handled that tick already. An ask taken back
        (tick -1) is taken only for an agent whose token is not live: the joiner that could
        not join, or a member lost that the launcher drops (--drop-lost)."""
        if ask.from_tick < 0:
            if ask.agent in self.membership.agents:
                return self._answer(False)
            self.membership.withdraw(ask.agent)
        elif ask.from_tick <= self.newest and self.membership.waits_for(ask.keys):
            return self._answer(False)
        else:
            self.membership.join(ask.agent, ask.from_tick, ask.keys)
        return self._answer(True)

    def introduction(self) -> JoinAnswer:
        """This agent's own join, for an agent that has not heard it."""
        return self._answer(True)

    @property
    def published(self) -> tuple[str, ...]:
        """The keys this agent sends on in its ticks, sorted: what its join names."""
        return tuple(sorted(self.stage.outbox.outputs))

    @property
    def newest(self) -> int:
        """The newest tick handled; -1 before the first (the tick it joined at)."""
        done = self.stage.barrier.done
        return done if done >= self.joined_at else -1

    def _answer(self, taken: bool) -> JoinAnswer:
        return JoinAnswer(t=self.agent.now(), taken=taken, newest=self.newest,
                          since=self.joined_at, keys=self.published,
                          members=tuple(sorted(self.membership.members())))

    def join_at(self, tick: int) -> None:
        """Take part from tick `tick` on: what comes of the ticks before is not waited for."""
        self.joined_at = tick
        if tick > 0:
            self.stage.barrier.done = tick - 1
            self.stage.barrier.forget(tick - 1)

    # -- the journal -----------------------------------------------------------------

    def open_journal(self, run_dir: Path, resume: bool) -> None:
        """Start this agent's journal, or with `resume` replay it and go on from it; then
        send what set-up, or the newest tick replayed, published (the simulator's tick)."""
        agent = self.agent
        if not self.inputs:
            self.close(-1)
            return
        path = run_dir / "journal" / f"{agent.name}.{agent.arm}.msgpack"
        head = header(agent.name, agent.arm, [i.key.expr for i in self.inputs],
                      config.dump(agent.cfg))
        if not resume:
            self.journal, replaced = Journal.start(path, head)
            if replaced:
                agent.log.info("started a new journal %s over one of %d bytes (--resume "
                               "continues from it)", path, replaced)
            self.close(-1)
            return
        self.journal, entries = Journal.resume(path, head)
        started = time.monotonic()
        self.muted = True
        agent.log.addFilter(_REPLAY_FILTER)
        try:
            self.close(-1)
            for entry in entries:
                self._replay(entry)
        finally:
            self.muted = False
            agent.log.removeFilter(_REPLAY_FILTER)
        agent.log.info("resumed from %s: %d entries replayed in %.2f s, newest tick %d",
                       path, len(entries), time.monotonic() - started, self.stage.barrier.done)
        self.send_again(force=True)

    def _replay(self, entry: Entry) -> None:
        """Hand a journaled entry to the handlers as it was handled the first time; the
        members journaled last are waited for until they are back (they may be resuming
        too: a launcher lost with all its agents)."""
        if entry.kind == MEMBERS:
            self.membership.expect(entry.members)
            self._journaled_members = entry.members
            return
        arrivals = [Arrival(m.slot, m.key, decode(self.inputs[m.slot].key.message, m.payload))
                    for m in entry.messages]
        if entry.kind == AT_ONCE:
            spec, arrival = self.inputs[arrivals[0].slot], arrivals[0]
            self._at(*(entry.tick, entry.t) if entry.in_tick else (-1, None))
            self.hand(spec, arrival.key, arrival.msg, run_rule=True)
            self.close(self.agent.tick)
            return
        self.stage.running = True
        self.stage.barrier.done = entry.tick
        self._run_tick(entry.tick, entry.t, arrivals)


class _Replaying(logging.Filter):
    """While the journal is replayed, only warnings and errors are logged again."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING


_REPLAY_FILTER = _Replaying()
