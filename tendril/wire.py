"""An agent's declarations on the process's Zenoh session, and its puts and gets; every
callback runs on Zenoh's own thread (docs/protocol.md, Transport) and hands the sample to
the agent's dispatch through the runtime, which holds the process's lock."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import zenoh

from tendril import keys
from tendril.dispatch import TICK_DONE
from tendril.messages import BadPayload, JoinAnswer, JoinAsk, decode, encode

if TYPE_CHECKING:
    from tendril.agent import Agent
    from tendril.behaviour import Ask
    from tendril.runtime import Runtime


JOIN_INTRODUCTION_S = 2.0
"""How long an agent waits for a new agent's answer with its join."""
JOIN_SLACK_S = 0.1
"""A join's get that ends this close to its time-out is taken to have timed out."""


class Wire:
    """One agent's publishers, subscribers, tokens and queryables: a publisher and a
    publisher token (`agents/<agent>/pub/<key>`) for every key it publishes, its TickDone
    publisher, a subscriber per input, the liveliness of the agents, its
    `agents/<agent>/info` and `agents/<agent>/join` queryables (the lockstep's joins), the
    queryables it answers, and a TickDone subscriber per member it follows. Samples come in
    the order each link delivered them; a payload above `network.max_payload_bytes` goes on
    as its size only, neither copied nor unpacked."""

    def __init__(self, agent: Agent, session: zenoh.Session, runtime: Runtime) -> None:
        self.agent = agent
        self.session = session
        self.runtime = runtime
        self.prefix = keys.prefix(agent.arm)
        self.done_key = agent.dispatch.stage.outbox.done_key
        self.full_keys: dict[str, str] = {}
        """The full key of each output (and of the TickDone's)."""
        self.name = agent.name.encode()
        """The attachment of a message of no lockstep source: the agent's name alone."""
        self.followed: dict[str, zenoh.Subscriber] = {}
        """The TickDone subscriber of each member followed."""
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list = []
        self.inbox = Inbox(agent.cfg.network.inbox_per_key)

    def declare(self) -> None:
        """Everything but the agent token, which says the agent is live (`live`)."""
        s, agent, arm = self.session, self.agent, self.agent.arm
        # BLOCK, not zenoh's default DROP: a phase change or a tick lost to a full queue
        # on a loaded machine stalls the controller; the rates are small.
        block = zenoh.CongestionControl.BLOCK
        for expr, key in agent.declared.outputs.items():  # this process's own: runtime.route
            self._publishers[expr] = s.declare_publisher(
                key.on(arm), congestion_control=block, allowed_destination=zenoh.Locality.REMOTE)
            self.full_keys[expr] = key.on(arm)
            token = f"{self.prefix}/{keys.publisher_token(agent.name, key)}"
            self._declared.append(s.liveliness().declare_token(token))
        self._publishers[self.done_key] = s.declare_publisher(
            keys.tick_done(agent.name).on(arm), congestion_control=block,
            allowed_destination=zenoh.Locality.REMOTE)
        self.full_keys[self.done_key] = keys.tick_done(agent.name).on(arm)
        for spec in agent.declared.inputs:
            self._declared.append(s.declare_subscriber(
                spec.key.on(arm), self._input(spec.slot, spec.key),
                allowed_origin=zenoh.Locality.REMOTE))
        self._declared.append(s.liveliness().declare_subscriber(  # with the tokens live already
            f"{self.prefix}/{keys.AGENTS_ANY}", _direct(self._agent_token), history=True))
        self._declared.append(s.declare_queryable(keys.agent_info(agent.name).on(arm),
                                                  self._answer_info))
        self._declared.append(s.declare_queryable(keys.agent_join(agent.name).on(arm),
                                                  self._answer_join))
        for answer in agent.declared.answers:
            self._declared.append(s.declare_queryable(answer.key.on(arm),
                                                      self._answering(answer.handler)))

    def renew(self, agent: Agent) -> None:
        """Serve `agent`, the same agent made anew for a new episode (tendril.runtime): its
        declarations, tokens and TickDone subscriptions are this wire's already, and what
        this wire knows of who is live stays; only the stage starts afresh, at tick 0."""
        membership = self.agent.dispatch.membership
        membership.renew()
        self.agent = agent
        agent.dispatch.membership = membership
        agent.dispatch.wire = self
        agent.dispatch.stage.first_tick = 0

    def live(self) -> None:
        """Say the agent is live: its token `agents/<agent>`."""
        self._declared.append(self.session.liveliness().declare_token(
            f"{self.prefix}/{keys.agent(self.agent.name)}"))

    def follow(self, member: str) -> None:
        """Hear the TickDones of `member` (once per member)."""
        if member not in self.followed:
            self.followed[member] = self.session.declare_subscriber(
                keys.tick_done(member).on(self.agent.arm),
                self._input(TICK_DONE, keys.tick_done(member)),
                allowed_origin=zenoh.Locality.REMOTE)

    def send(self, expr: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Put a message on Zenoh, and hand it to the agents of this process that take it
        (tendril.compose), as their Zenoh subscribers, which hear only other processes,
        would have. A message of no lockstep source carries the agent's name alone, for
        the tools that tell publishers apart (`tendril hz`)."""
        attachment = attachment or self.name
        self._publishers[expr].put(payload, attachment=attachment)
        if self.runtime.composed:
            self.runtime.route(self.agent, expr, self.full_keys[expr], payload, attachment)

    def ask(self, ask: Ask, then: Callable[[list[zenoh.Reply]], None]) -> None:
        """The Zenoh get of `ask`; `then(replies)` under the process's lock once the last
        reply has come or its time-out has passed."""
        replies: list[zenoh.Reply] = []

        def get() -> None:
            self.session.get(ask.selector, zenoh.handlers.Callback(
                replies.append, drop=lambda: self.runtime.run(self.agent, then, replies),
                indirect=False), timeout=ask.timeout_s)

        if ask.after_s > 0:
            threading.Timer(ask.after_s, get).start()
        else:
            get()

    def ask_now(self, ask: Ask) -> list[zenoh.Reply]:
        """The replies of the Zenoh get of `ask`, waited for on this thread."""
        time.sleep(ask.after_s)
        return list(self.session.get(ask.selector, timeout=ask.timeout_s))

    def _input(self, slot: int, key: keys.Key) -> zenoh.handlers.Callback:
        """The callback of an input's subscriber: the sample to the dispatch of the agent
        this wire serves (a new episode's, once it is made anew), unless its key's inbox is
        full (`Inbox`)."""
        run, inbox = self.runtime.run, self.inbox
        limit = self.agent.cfg.network.max_payload_bytes
        relative = None if "*" in key.expr else key.expr
        prefix_len = len(self.prefix) + 1

        def on_sample(sample: zenoh.Sample) -> None:
            heard = relative or str(sample.key_expr)[prefix_len:]
            if not inbox.take(heard):
                return
            agent = self.agent
            if (size := len(sample.payload)) > limit:
                run(agent, self._receive, slot, heard, size, None)
                return
            attachment = sample.attachment
            run(agent, self._receive, slot, heard, sample.payload.to_bytes(),
                attachment.to_bytes() if attachment is not None else None)

        return _direct(on_sample)

    def _receive(self, slot: int, key: str, payload: bytes | int, attachment: bytes | None
                 ) -> None:
        self.inbox.done(key)
        self.agent.dispatch.receive(slot, key, payload, attachment)

    def report_overflow(self) -> None:
        """Count and log what full inboxes dropped since the last report."""
        for key, n in self.inbox.overflowed().items():
            self.agent.drop(key, f"{n} messages beyond network.inbox_per_key "
                            f"({self.inbox.limit}) waiting on it: not read", count=n)

    def _agent_token(self, sample: zenoh.Sample) -> None:
        name, live = keys.agent_in(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT
        membership = self.agent.dispatch.membership
        membership.agent_token(name, live)
        if live and name != self.agent.name and not membership.knows(name) \
                and not self.runtime.hosts(name):
            self._introduce(name)
        self.runtime.run(self.agent, _members, self)

    def _introduce(self, name: str) -> None:
        """Ask an agent just live that this one has not heard join for its join (a query of
        `agents/<name>/join` with no ask): it joined while this one was starting, and its
        token says its join is done (Lockstep, 8)."""
        def on_reply(reply: zenoh.Reply) -> None:
            try:
                answer = decode(JoinAnswer, reply.ok.payload.to_bytes())
            except (AttributeError, BadPayload):
                return
            self.agent.dispatch.membership.join(name, answer.since, answer.keys)
            self.runtime.run(self.agent, _members, self)

        self.session.get(keys.agent_join(name).on(self.agent.arm),
                         zenoh.handlers.Callback(on_reply, indirect=False),
                         timeout=JOIN_INTRODUCTION_S)

    def _answer_info(self, query: zenoh.Query) -> None:
        query.reply(keys.agent_info(self.agent.name).on(self.agent.arm),
                    encode(self.agent.info()))

    def _answer_join(self, query: zenoh.Query) -> None:
        """Another agent's JoinAsk, taken or not by this agent's dispatch, or with no ask, this
        agent's own join: at once before the process handles anything (it may itself be
        joining), else under the process's lock."""
        def answer() -> None:
            dispatch = self.agent.dispatch
            try:
                answer = dispatch.take_join(decode(JoinAsk, query.payload.to_bytes())) \
                    if query.payload else dispatch.introduction()
            except BadPayload as e:
                self.agent.drop(keys.agent_join(self.agent.name).expr, str(e))
                query.reply_err(f"not a JoinAsk: {e}")
            else:
                query.reply(keys.agent_join(self.agent.name).on(self.agent.arm), encode(answer))
            query.drop()

        if self.runtime.begun:
            self.runtime.run(self.agent, answer)
        else:
            answer()

    def _answering(self, handler: str) -> Callable[[zenoh.Query], None]:
        """A queryable's callback: the agent's handler under the process's lock; a query
        the handler fails on is answered with the error."""
        def answer(query: zenoh.Query) -> None:
            def handle() -> None:
                self.inbox.done(asked)
                try:
                    getattr(self.agent, handler)(query)
                except Exception as e:
                    query.reply_err(str(e))
                    query.drop()
                    if not isinstance(e, ValueError):
                        self.agent.log.warning("query %s not answered: %s", query.selector, e)

            if self.inbox.take(asked):
                self.runtime.run(self.agent, handle)
            else:
                query.reply_err(f"busy: {self.inbox.limit} queries wait already")
                query.drop()

        asked = f"query:{handler}"
        return answer


def ask_join(session: zenoh.Session, arm: str, ask: JoinAsk, timeout_s: float
             ) -> tuple[dict[str, JoinAnswer], bool]:
    """The answers of the other processes' agents to `ask` (Lockstep, 8), by the agent
    each answered as (the key it answered on names it), and whether every agent with a
    join queryable answered (the get ended before its time-out): then a live token
    without an answer is no stage's."""
    answers = {}
    end = time.monotonic() + timeout_s
    for reply in session.get(
            f"{keys.prefix(arm)}/{keys.AGENT_JOIN_ANY.expr}", payload=encode(ask),
            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
            allowed_destination=zenoh.Locality.REMOTE, timeout=timeout_s):
        try:
            answered = decode(JoinAnswer, reply.ok.payload.to_bytes())
        except (AttributeError, BadPayload):  # an error reply, or not an answer
            continue
        answers[keys.agent_in(str(reply.ok.key_expr))] = answered
    return answers, time.monotonic() < end - JOIN_SLACK_S


def _members(wire: Wire) -> None:
    """The members of the agent the wire serves now, known afresh (it follows new ones)."""
    wire.agent.dispatch.members()


def _direct(fn: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback:
    """Run `fn` on zenoh's receiving thread: samples reach the dispatch in the order each
    link delivered them (zenoh's default runs every subscriber on a thread of its own,
    which reorders messages of different keys, even from one sender)."""
    return zenoh.handlers.Callback(fn, indirect=False)


class Inbox:
    """How many messages of each key wait for the agent, at most `limit` each (config
    network.inbox_per_key); one beyond is not taken, and counted (`overflowed`). Taken on
    Zenoh's threads, done under the process's lock."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._waiting: dict[str, int] = {}
        self._over: dict[str, int] = {}
        self._lock = threading.Lock()

    def take(self, key: str) -> bool:
        with self._lock:
            if (n := self._waiting.get(key, 0)) >= self.limit:
                self._over[key] = self._over.get(key, 0) + 1
                return False
            self._waiting[key] = n + 1
            return True

    def done(self, key: str) -> None:
        with self._lock:
            if (n := self._waiting.pop(key, 0) - 1) > 0:
                self._waiting[key] = n

    def clear(self) -> None:
        with self._lock:
            self._waiting.clear()

    def waiting(self) -> int:
        """How many messages wait, of every key."""
        with self._lock:
            return sum(self._waiting.values())

    def overflowed(self) -> dict[str, int]:
        """Per key, how many were not taken since the last call."""
        with self._lock:
            over, self._over = self._over, {}
            return over
