"""The lockstep rule, written once (docs/protocol.md, Lockstep): a stage handles tick n once,
with every message of tick n that the agents it depends on sent, in an order fixed by the
code, so that what it does cannot depend on the order messages come in, on the link they
take, or on how loaded the machine is."""

from __future__ import annotations

import enum
import functools
import math
import threading
from collections import Counter
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import NamedTuple

import msgspec

from tendril import keys
from tendril.config import Arbiter
from tendril.messages import JoinAnswer, Message, Sent, TickDone

SOURCE_SEP = "#"
AGAIN = b"#again"
"""The end of the attachment of a copy sent again (Healing)."""

NEVER = 2**62
"""The tick a member that has not said it leaves leaves at."""


class Member(NamedTuple):
    """An agent a stage waits for: on which keys, and in which ticks (Lockstep, 8)."""

    keys: frozenset[str]
    """The relative keys it sends on in its ticks that the stage waits for."""
    since: int = 0
    """The tick it joined at."""
    until: int = NEVER
    """The first tick it sends nothing of: the tick it leaves at."""

    def takes_part(self, tick: int) -> bool:
        return self.since <= tick < self.until


Members = Mapping[str, Member]
"""Member agent -> what the stage waits for from it."""
Counts = Mapping[str, int]
"""Relative key -> how many messages an agent sent on it in a tick (a key not named: 0)."""

LEAVING = -1
"""The tick of the TickDone an agent sends as it stops on purpose."""
PARSED_KEPT = 4096
"""Attachments parsed and kept: a stage's come again every tick (only the seq and the
counts tell them apart), so that a few per member cover an episode."""


@dataclass(frozen=True)
class Source:
    """Where a lockstep message comes from: its agent, its place among the agent's messages
    of the tick (`seq`), how many the agent sent of the tick on each key (`counts`), and
    whether it is a copy sent again (Healing)."""

    agent: str
    seq: int
    counts: Counts
    again: bool = False


def source_attachment(agent: str, seq: int, counts: Counts, again: bool = False) -> bytes:
    """`<agent>#<seq>#<key>=<count>,...`: an agent's `seq`-th message of a tick, with the
    count of every key it sent on in the tick, sorted; `#again` ends a copy sent again."""
    sent = ",".join(f"{k}={n}" for k, n in sorted(counts.items()) if n)
    text = f"{agent}{SOURCE_SEP}{seq}{SOURCE_SEP}{sent}".encode()
    return text + AGAIN if again else text


@functools.lru_cache(maxsize=PARSED_KEPT)
def parse_source(attachment: bytes | None) -> Source | None:
    """The Source an attachment names; None when it names none."""
    if not attachment:
        return None
    again = attachment.endswith(AGAIN)
    text = attachment[:-len(AGAIN)] if again else attachment
    parts = text.decode(errors="replace").rsplit(SOURCE_SEP, 2)
    if len(parts) != 3 or not parts[0] or not parts[1].isdigit():
        return None
    counts: dict[str, int] = {}
    for item in filter(None, parts[2].split(",")):
        key, _, count = item.rpartition("=")
        if not key or not count.isdigit():
            return None
        counts[key] = int(count)
    return Source(parts[0], int(parts[1]), MappingProxyType(counts), again)


def publisher(attachment: bytes | None) -> str | None:
    """The agent an attachment names: a lockstep message's source, or the name alone that
    an agent's other messages carry; None without an attachment."""
    if not attachment:
        return None
    source = parse_source(attachment)
    return source.agent if source else attachment.decode(errors="replace")


class Arrival(NamedTuple):
    """A message of a tick, with the input it came on and where it came from."""

    slot: int
    """The input's place among the agent's handlers, in the order they are written."""
    key: str
    msg: Message
    source: str = ""
    seq: int = 0
    payload: bytes = b""
    """The message as received, for the journal."""

    @property
    def order(self) -> tuple[int, str, int]:
        return self.slot, self.source, self.seq


class _Tick:
    """What a stage holds of one tick still to come."""

    __slots__ = ("came", "counts", "held", "said", "since")

    def __init__(self, since: float) -> None:
        self.held: dict[tuple[str, int], Arrival] = {}
        self.came: dict[tuple[str, str], int] = {}
        """How many messages came from each (agent, key)..."""
        self.counts: dict[str, Counts] = {}
        """...and how many each agent says it sent, by key."""
        self.said: dict[str, float] = {}
        """The `t` of each agent's TickDone."""
        self.since = since
        """When the first of it came."""


class Barrier:
    """The ticks a stage has not handled yet, and when each may run: once every member has
    said how many messages it sent of the tick on each key (in the source of any of them,
    or in its TickDone), and all of those on the keys waited for have come. There is no
    time-out: a member that is slow is waited for."""

    def __init__(self) -> None:
        self.done = -1
        """The newest tick handled."""
        self.ticks: dict[int, _Tick] = {}
        self.refused: list[Arrival] = []
        """The messages of the tick `next_ready` gave last whose source names a member that
        does not send on their key (Lockstep, 4): not handled."""

    def _tick(self, tick: int, now: float) -> _Tick:
        held = self.ticks.get(tick)
        if held is None:
            held = self.ticks[tick] = _Tick(now)
        return held

    def hold(self, arrival: Arrival, counts: Counts | None, now: float) -> bool:
        """Keep a message of a tick still to come, with what its source says it sent of the
        tick; False if it is a copy already held."""
        held = self._tick(arrival.msg.tick, now)
        ident = (arrival.source, arrival.key, arrival.seq) if arrival.source \
            else ("", arrival.key, len(held.held))  # a forged source takes no other key's place
        if ident in held.held:
            return False
        held.held[ident] = arrival
        came = (arrival.source, arrival.key)
        held.came[came] = held.came.get(came, 0) + 1
        if counts is not None:
            held.counts[arrival.source] = counts
        return True

    def tick_done(self, agent: str, done: TickDone, now: float) -> None:
        """`agent` has sent everything of `done.tick`, as counted."""
        held = self._tick(done.tick, now)
        held.said[agent] = done.t
        held.counts[agent] = {s.key: s.count for s in done.sent}

    def next_ready(self, members: Members) -> tuple[int, float, list[Arrival]] | None:
        """The oldest tick still to come, its time and its messages in handling order (but
        those `refused`), if every member has sent all of it; None while one has not. Its
        time is the newest `t` of its messages and of the TickDones of the members that sent
        it none."""
        if not self.ticks:
            return None
        tick = min(self.ticks)
        if tick <= self.done:  # held before a replay moved past it
            self.forget(self.done)
            return self.next_ready(members)
        held = self.ticks[tick]
        counted, came = held.counts, held.came
        for agent, member in members.items():
            if not member.takes_part(tick):
                continue
            counts = counted.get(agent)
            if counts is None:
                return None
            for key in member.keys:
                if came.get((agent, key), 0) < counts.get(key, 0):
                    return None
        arrivals = sorted(held.held.values(), key=Arrival.order.fget)
        self.refused = [a for a in arrivals if a.source in members
                        and a.key not in members[a.source].keys]
        arrivals = [a for a in arrivals if a not in self.refused]
        sources = {a.source for a in arrivals}
        t = max([a.msg.t for a in arrivals] +
                [t for agent, t in held.said.items() if agent not in sources])
        del self.ticks[tick]
        self.done = tick
        return tick, t, arrivals

    def forget(self, upto: int) -> None:
        """Let go of what is held of the ticks up to `upto`."""
        for old in [n for n in self.ticks if n <= upto]:
            del self.ticks[old]

    def missing(self, tick: int, members: Members) -> list[str]:
        """What tick `tick` still waits for: one phrase per member and key."""
        held = self.ticks.get(tick) or _Tick(0.0)
        out = []
        for agent, member in members.items():
            if not member.takes_part(tick):
                continue
            counts = held.counts.get(agent)
            for key in member.keys:
                came = held.came.get((agent, key), 0)
                if counts is None:
                    out.append(f"{agent} on {key} (nothing yet)")
                elif came < counts.get(key, 0):
                    out.append(f"{agent} on {key} ({came} of {counts.get(key, 0)})")
        return sorted(out)

    def waiting_since(self) -> tuple[int, float] | None:
        """(tick, when the first of it came) of the oldest tick still to come."""
        if not self.ticks:
            return None
        tick = min(self.ticks)
        return tick, self.ticks[tick].since


Outgoing = tuple[str, bytes, bytes]
"""(relative key, payload, attachment) of a message to put."""


class Outbox:
    """What a stage sends for a tick: held until the tick's handlers have returned, then
    sent with their sources; kept, for the newest tick, to send again.

    Stamping: a message published while a stage handles tick n carries tick n
    (`Stage.stamp`), and leaves with its source in its Zenoh attachment,
    `<agent>#<seq>#<key>=<count>,...` (`source_attachment`): its place among the agent's
    messages of the tick, and how many the agent sent of the tick on each key, so that any
    one of them tells a stage all it is to wait for."""

    def __init__(self, agent: str, outputs: Collection[str], holdoff_s: float,
                 done_key: str) -> None:
        self.agent = agent
        self.outputs = outputs
        """The keys the agent may send in a tick: one without a message calls for a TickDone."""
        self.holdoff_s = holdoff_s
        self.done_key = done_key
        self.held: list[tuple[int, str, bytes]] = []
        self.tick = -1
        """The newest tick sent."""
        self.sent: list[Outgoing] = []
        """What was sent of the newest tick, to send again as copies."""
        self.resent_at = -math.inf

    def add(self, tick: int, expr: str, payload: bytes) -> None:
        """Hold a message of `tick` until the tick is done."""
        self.held.append((tick, expr, payload))

    def close(self, tick: int, t: float, encode: Callable[[TickDone], bytes]) -> list[Outgoing]:
        """Everything to send now that the stage has handled `tick`, or sent what it had
        for a later one (the simulator sends tick n+1 in answer to the goal of tick n):
        the held messages with their sources, and a TickDone if a key had no message: a
        stage that sent nothing on one of its keys for tick n says so, with a TickDone of
        tick n on `tick/<agent>` that counts what it sent on each key."""
        ticks = {n for n, _, _ in self.held}
        if len(ticks) > 1:
            raise ValueError(f"{self.agent}: messages of ticks {sorted(ticks)} in one tick")
        tick = max([tick, *ticks])
        counts = Counter(expr for _, expr, _ in self.held)
        out = [(expr, payload, source_attachment(self.agent, seq, counts))
               for seq, (_, expr, payload) in enumerate(self.held)]
        self.held = []
        if any(counts[k] == 0 for k in self.outputs):
            done = TickDone(t=t, tick=tick, sent=tuple(Sent(key=k, count=c)
                                                       for k, c in sorted(counts.items())))
            out.append((self.done_key, encode(done), source_attachment(self.agent, 0, counts)))
        if tick != self.tick:
            self.tick, self.sent, self.resent_at = tick, out, -math.inf
        else:
            self.sent = self.sent + out
        return out

    def again(self, tick: int, now: float, *, force: bool = False) -> list[Outgoing]:
        """The copies to send because `tick` came again: all of that tick's, unless it is
        not the newest or was sent again less than a hold-off ago (`force` skips the
        hold-off). A stage that answered every copy of every input would multiply copies
        round the loop, tick after tick, into a storm.

        Healing: the simulator sends its tick again when its goal does not come, each
        copy's source ending `#again`; a stage that hears such a copy of a tick it has done
        sends again what it sent for it, its TickDone included, marked so too. A member's
        first sending that comes after its tick ran (a TickDone whose counts its messages
        had said) asks for nothing (`Route.SEEN`). Copies are told apart by source."""
        if tick != self.tick or not self.sent:
            return []
        if not force and now - self.resent_at < self.holdoff_s:
            return []
        self.resent_at = now
        return [(k, p, a + AGAIN) for k, p, a in self.sent]


class Join:
    """The inputs of one `@each_tick` rule, gathered per tick (or, in realtime, the newest
    of each), and whether the rule may run: once per tick, when every single-key input has
    its message; a wildcard input passes {relative key: message}, sorted."""

    def __init__(self, inputs: tuple, handler: str, out) -> None:
        self.wildcard = ["*" in k.expr for k in inputs]
        self.handler = handler
        self.out = out
        self.latest: list[dict[str, Message]] = [{} for _ in inputs]
        self.tick = -1
        self.gathered: list[dict[str, Message]] = [{} for _ in inputs]
        self.ran = False

    def begin(self, tick: int) -> None:
        """Gather for `tick` from now on."""
        if tick != self.tick:
            self.tick, self.ran = tick, False
            self.gathered = [{} for _ in self.wildcard]

    def add(self, slot: int, key: str, msg: Message) -> None:
        """A message for the rule: of the tick being gathered, or of tick -1 (realtime)."""
        if msg.tick < 0:
            self.latest[slot][key] = msg
            return
        self.begin(msg.tick)
        self.gathered[slot].setdefault(key, msg)

    def realtime_args(self) -> list | None:
        return self._args(self.latest)

    def tick_args(self) -> list | None:
        """The rule's arguments for the gathered tick, once: None if it ran or cannot."""
        args = None if self.ran else self._args(self.gathered)
        self.ran |= args is not None
        return args

    def _args(self, per_input: list[dict[str, Message]]) -> list | None:
        args = []
        for wildcard, got in zip(self.wildcard, per_input, strict=True):
            if wildcard:
                args.append(dict(sorted(got.items())))
            elif got:
                args.append(next(iter(got.values())))
            else:
                return None
        return args


class Membership:
    """Who a stage waits for (docs/protocol.md, Lockstep, 4 and 8): the agents that have
    joined the lockstep, each from the tick it joined at until the tick it leaves at, on
    the keys of its join that the stage waits for (`Member`). An agent is introduced by its
    join's ask, or by the answer of a stage it asked; one gone without a word is still
    waited for. Tokens, joins and leavings come on Zenoh's threads; `members` is asked on
    the stage's own.

    An agent takes part from a tick every stage that waits for it has taken
    (tendril.runtime asks, `Dispatch.take_join` answers); one that stops on purpose says so
    with a TickDone of tick LEAVING naming the tick it leaves at, and is waited for no more
    from then; one whose tokens go without it (killed, crashed, its machine lost) is waited
    for until it is back, resumed from its journal."""

    def __init__(self, me: str, waited: Collection[str]) -> None:
        self.me = me
        self.waited = waited
        """The input expressions the stage waits for in lockstep."""
        self.changes = 0
        """Counts every token, join and leaving heard."""
        self.agents: set[str] = set()
        """The agents whose `agents/<name>` token is live."""
        self._joined: dict[str, Member] = {}
        self._introduced: set[str] = set()
        """Every agent whose join the stage has heard, member or not."""
        self._lock = threading.Lock()

    def agent_token(self, agent: str, live: bool) -> None:
        with self._lock:
            (self.agents.add if live else self.agents.discard)(agent)
            self.changes += 1

    def knows(self, agent: str) -> bool:
        """Whether the stage has heard `agent`'s join (or has it from its journal)."""
        with self._lock:
            return agent in self._joined or agent in self._introduced

    def waits_for(self, published: Collection[str]) -> frozenset[str]:
        """Those of the keys an agent sends on in its ticks that the stage waits for."""
        return frozenset(k for k in published if any(matches(e, k) for e in self.waited))

    def join(self, agent: str, since: int, published: Collection[str]) -> bool:
        """`agent` takes part from tick `since` on, sending on `published` in its ticks;
        whether the stage waits for it (it sends on a key the stage waits for)."""
        waited = self.waits_for(published)
        with self._lock:
            self._introduced.add(agent)
            if agent == self.me or not waited:
                return False
            self._joined[agent] = Member(waited, since)
            self.changes += 1
            return True

    def withdraw(self, agent: str) -> None:
        """`agent`'s join is taken back: it takes part in no tick."""
        with self._lock:
            if self._joined.pop(agent, None) is not None:
                self.changes += 1

    def leaving(self, agent: str, until: int) -> None:
        """`agent` sends nothing of tick `until` or after."""
        with self._lock:
            if (member := self._joined.get(agent)) is not None:
                self._joined[agent] = member._replace(until=min(until, member.until))
                self.changes += 1

    def expect(self, members: Members) -> None:
        """These members, and no others, as journaled before a restart."""
        with self._lock:
            self._joined = dict(members)
            self.changes += 1

    def renew(self) -> None:
        """A new episode begins at tick 0: the live members of this one take part in it
        from its start."""
        with self._lock:
            self._joined = {a: Member(m.keys) for a, m in self._joined.items()
                            if a in self.agents and m.until == NEVER}
            self.changes += 1

    def members(self) -> dict[str, Member]:
        with self._lock:
            return dict(self._joined)

    @property
    def absent(self) -> list[str]:
        """The members whose agent token is not live: gone without a word, or not yet said
        to be live."""
        with self._lock:
            return sorted(a for a in self._joined if a not in self.agents)


class Joining:
    """An agent's asks to join the lockstep (docs/protocol.md, Lockstep, 8), as a rule: from
    each ask's answers, whether the tick asked is agreed, else the tick to ask next."""

    def __init__(self, wanted: int | None, ahead: int) -> None:
        self.wanted = wanted
        """--join-at: that tick or none."""
        self.ahead = ahead
        self.tick = wanted or 0
        """The tick to ask for."""
        self.agreed = False
        self.refused = False
        self.why = ""
        """What stood in the way of the last ask."""

    def heard(self, answers: Mapping[str, JoinAnswer], live: Collection[str],
              here: Collection[str]) -> bool:
        """The answers of an ask, by agent: agreed once every `live` agent (those that may
        not have answered in time) and every member an answer names (but those `here`, of
        the asker's process) has taken it. A stage that refused names its newest tick, and
        the next ask is `ahead` after the newest any answer names, unless the tick was
        `wanted` (then asking again cannot help)."""
        refused = sorted(n for n, a in answers.items() if not a.taken)
        named = {m for a in answers.values() for m in a.members}
        unheard = sorted((set(live) | named) - set(answers) - set(here))
        self.refused = bool(refused)
        if refused:
            newest = max(answers[n].newest for n in refused)
            self.why = f"{', '.join(refused)} handled tick {newest} already"
            if self.wanted is None:
                self.tick = max(a.newest for a in answers.values()) + self.ahead
        elif unheard:
            self.why = f"{', '.join(unheard)} did not answer (stalled, or being resumed?)"
        self.agreed = not refused and not unheard
        return self.agreed

    @property
    def hopeless(self) -> bool:
        return self.refused and self.wanted is not None

    def failure(self, agent: str, asks: int) -> str:
        if self.hopeless:
            return (f"{agent} cannot join the lockstep at tick {self.wanted} (--join-at): "
                    f"{self.why}; give a later tick, or no --join-at to join at the next one "
                    f"it can")
        return f"{agent} could not join the lockstep in {asks} asks: {self.why}"


def matches(expr: str, key: str) -> bool:
    """Whether the key expression `expr` (`*` a chunk, `**` any chunks) matches `key`."""
    def match(ex: list[str], ks: list[str]) -> bool:
        if not ex:
            return not ks
        if ex[0] == "**":
            return any(match(ex[1:], ks[i:]) for i in range(len(ks) + 1))
        return bool(ks) and ex[0] in ("*", ks[0]) and match(ex[1:], ks[1:])

    return match(expr.split("/"), key.split("/"))


class Route(enum.Enum):
    """What a stage does with a message that came."""

    NOW = "handled at once: of no tick outside lockstep, or an immediate input"
    HOLD = "held for its tick"
    AGAIN = "a member's copy of a tick handled, sent again: send that tick again"
    SEEN = "a member's first sending of a tick handled without it (a TickDone whose " \
           "counts the tick's messages had said): nothing to do"
    IN_TICK = "from outside the lockstep, in the tick just handled: handled at once"
    LATE = "came after its tick was handled"
    FAR = "more than arbiter.lockstep_window ticks after the newest tick handled"
    NO_TICK = "tick -1 in lockstep: a message of no tick drives no stage (publish it " \
              "while handling a tick, which stamps it)"
    STRAY = "of the episode before: a stage that begins a new episode takes part from its " \
            "tick 0"


class Stage:
    """One agent's part in the lockstep: the rule applied to what it hears and sends."""

    def __init__(self, agent: str, outputs: Collection[str], timeout_s: float,
                 window: int = Arbiter.lockstep_window,
                 drops: Collection[tuple[str, int]] = ()) -> None:
        self.barrier = Barrier()
        self.outbox = Outbox(agent, outputs, timeout_s / 2.0, keys.tick_done(agent).expr)
        self.timeout_s = timeout_s
        self.window = window
        self.running = False
        """Set once a message of a tick has come: the agent is in lockstep from then on."""
        self.warned = -1
        self.to_drop = set(drops)
        """Fault injection (`drops_of`): (key, tick) of messages whose first sending is
        left out, as a lossy link would."""
        self.first_tick: int | None = None
        """The tick a stage of a new episode begins at (0): until it has handled it, a
        message of another tick is the episode before's, sent as it ended."""

    @staticmethod
    def stamp(msg: Message, tick: int, now: Callable[[], float]) -> Message:
        """`msg` as sent while handling `tick`: a message of an earlier tick (or of none)
        carries `tick`, a later one (the simulator's next) keeps its own; a `t` left at
        0 is `now()`."""
        if msg.tick < tick:
            return msgspec.structs.replace(msg, tick=tick, t=msg.t or now())
        if msg.tick == -1 and msg.t == 0.0:
            return msgspec.structs.replace(msg, t=now())
        return msg

    def route(self, msg: Message, *, immediate: bool, member: bool, again: bool = False
              ) -> Route:
        """What to do with `msg`: from a member or not, on an immediate input or not, a
        copy sent again or not. A message without a source, or from an agent that is not a
        member, cannot be waited for: it joins its tick if the stage has not moved past it,
        and is late (dropped, counted) if it has."""
        if immediate or (msg.tick < 0 and not self.running):
            return Route.NOW
        if msg.tick < 0:
            return Route.NO_TICK
        if self.stray(msg.tick):
            return Route.STRAY
        if self.far(msg.tick, member=member):
            return Route.FAR
        if msg.tick > self.barrier.done:
            self.running = True
            return Route.HOLD
        if member:
            return Route.AGAIN if again else Route.SEEN
        return Route.IN_TICK if msg.tick == self.barrier.done else Route.LATE

    def stray(self, tick: int) -> bool:
        """Whether `tick` is another than the first of a new episode not handled yet."""
        return self.first_tick is not None and self.barrier.done < self.first_tick != tick

    def far(self, tick: int, *, member: bool) -> bool:
        """Whether `tick` is beyond the window: more than `window` ticks after the newest
        tick handled. Before the first, a member's tick is within it whatever it is (an
        agent that joins late takes part from the tick it hears), a non-member's beyond
        `window`. A message beyond it is dropped and counted: a tick that far would be
        held, and never run."""
        return tick > self.barrier.done + self.window and (self.barrier.done >= 0 or not member)

    def heard_done(self, agent: str, done: TickDone, now: float, *, again: bool = False
                   ) -> Route:
        """A member's TickDone: of a tick handled, AGAIN if it is a copy sent again (send
        that tick again), else SEEN; FAR beyond the window (drop it); else HOLD."""
        if done.tick <= self.barrier.done:
            return Route.AGAIN if again else Route.SEEN
        if self.stray(done.tick):
            return Route.STRAY
        if self.far(done.tick, member=True):
            return Route.FAR
        self.barrier.tick_done(agent, done, now)
        return Route.HOLD

    def close(self, tick: int, t: float, encode: Callable[[TickDone], bytes]) -> list[Outgoing]:
        """What to send now that `tick` is handled (Outbox.close), less what `to_drop`
        leaves out."""
        sent = self.outbox.close(tick, t, encode)
        if self.to_drop:
            sent = [m for m in sent if not _dropped(self.to_drop, m[0], self.outbox.tick)]
        return sent

    def waiting(self, now: float, members: Members) -> str | None:
        """Once per tick, after the time-out: what the oldest tick still waits for."""
        waiting = self.barrier.waiting_since()
        if waiting is None or waiting[0] == self.warned or now - waiting[1] < self.timeout_s:
            return None
        tick, since = waiting
        missing = self.barrier.missing(tick, members)
        if not missing:
            return None
        self.warned = tick
        return f"tick {tick}: waiting {now - since:.1f} s for {', '.join(missing)}"


def drops_of(spec: str, agent: str) -> set[tuple[str, int]]:
    """Fault injection, for the tests of healing (an agent's `--drop`): `AGENT:KEY@TICK,...`
    makes AGENT leave out the first sending of its message on KEY of tick TICK (`tick/AGENT`
    is its TickDone), as a lossy link would; copies sent again are not left out. The
    (key, tick) of `agent`'s."""
    drops = set()
    for item in filter(None, (i.strip() for i in spec.split(","))):
        name, _, rest = item.partition(":")
        key, _, tick = rest.rpartition("@")
        if name == agent and key and tick.lstrip("-").isdigit():
            drops.add((key, int(tick)))
    return drops


def _dropped(drops: set[tuple[str, int]], key: str, tick: int) -> bool:
    """Whether to leave this message out, once."""
    if (key, tick) in drops:
        drops.discard((key, tick))
        return True
    return False
