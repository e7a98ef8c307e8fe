"""What a behaviour declares, read off its class: its inputs (`@on`), its rules over
several inputs (`@each_tick`), its timers (`@every`), the queries it answers (`@answers`),
and every key it publishes. The Agent base (tendril.agent) gathers them; the dispatch and
the wire serve them (docs/protocol.md, Lockstep)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from tendril import config, keys
from tendril.lockstep import Join

if TYPE_CHECKING:
    from tendril.agent import Agent


@dataclass(frozen=True)
class Input:
    key: keys.Key
    handler: str
    out: keys.Key | None
    join: Join | None = None
    slot: int = 0
    """The input's place among all of the agent's inputs, in the order they are written."""
    join_slot: int = 0
    """Its place among its rule's inputs."""
    immediate: bool = False


@dataclass(frozen=True)
class Timer:
    period_s: float
    handler: str
    out: keys.Key | None


@dataclass(frozen=True)
class Answer:
    """A queryable the agent answers: `handler(query)` under the process's lock."""

    key: keys.Key
    handler: str


@dataclass(frozen=True)
class Ask:
    """What a handler yields to ask the network (a Zenoh get of `selector`, `after_s` from
    now); it is sent the replies, a list of `zenoh.Reply`, once the last has come or
    `timeout_s` has passed."""

    selector: str
    timeout_s: float
    after_s: float = 0.0


def on(key: keys.Key, *, out: keys.Key | None = None, immediate: bool = False) -> Callable:
    """Run the method on every message of `key`; publish what it returns on `out`.

    In lockstep the message is handled in its tick (`Agent`); `immediate` handles
    it the moment it comes, in lockstep too: for commands from outside the loop, such as
    `estop`, whose senders are not waited for. A key with a wildcard (`pull/*`) passes the
    concrete relative key as a second argument: `def compose(self, pull: Pull, key: str)`.
    """

    def mark(fn: Callable) -> Callable:
        fn._tendril_input = (key, out, immediate)
        return fn

    return mark


def each_tick(*inputs: keys.Key, out: keys.Key | None = None) -> Callable:
    """Run the method once per tick with that tick's message of every input, in order;
    publish what it returns on `out`.

    Lockstep: once the tick has all its messages (tendril.lockstep), after the tick's `@on`
    handlers; not at all in a tick where a single-key input has no message. A wildcard input
    passes a dict {relative key: message}. Realtime (tick -1): the method runs on every
    message, with the latest message of each other input.
    """

    def mark(fn: Callable) -> Callable:
        fn._tendril_tick = (inputs, out)
        return fn

    return mark


def every(period_s: float | Callable[[config.Config], float], *,
          out: keys.Key | None = None) -> Callable:
    """Run the method every `period_s` seconds (a number, or a function of the config,
    e.g. `lambda cfg: cfg.sim.tick_s`); publish what it returns on `out`. A timer answers
    no tick: what it publishes carries tick -1. The messages that came before a timer is
    due are handled first, so a slow timer (a bus cycle) acts on the newest ones."""

    def mark(fn: Callable) -> Callable:
        fn._tendril_timer = (period_s, out)
        return fn

    return mark


def answers(key: keys.Key) -> Callable:
    """Answer the queries of `key` with the method, `def answer(self, query: zenoh.Query)`,
    under the process's lock like any handler: it replies, or keeps the query to reply
    later (the query is finished once it is replied to and let go: `query.drop()`)."""

    def mark(fn: Callable) -> Callable:
        fn._tendril_answer = key
        return fn

    return mark


def module_name(cls: type) -> str:
    """The importable module of `cls`, also when it runs as `python -m MODULE`
    (a package's `__main__` counts as the package)."""
    spec = getattr(sys.modules[cls.__module__], "__spec__", None)
    return (spec.name if spec else cls.__module__).removesuffix(".__main__")


def agent_name(cls: type) -> str:
    """An agent's name is its module's last part (`agents.resist` -> `resist`)."""
    return module_name(cls).rsplit(".", 1)[-1]


@dataclass
class Declarations:
    """What an agent class declares: its inputs (each rule's among them), timers, the
    queries it answers, and every key it publishes."""

    inputs: list[Input] = field(default_factory=list)
    joins: list[Join] = field(default_factory=list)
    timers: list[Timer] = field(default_factory=list)
    answers: list[Answer] = field(default_factory=list)
    outputs: dict[str, keys.Key] = field(default_factory=dict)
    """Relative key expression -> key, of every key the agent publishes."""
    in_ticks: tuple[str, ...] = ()
    """The outputs it may publish while handling a tick: one of them without a message in a
    tick calls for a TickDone. An immediate input's `out` is not among them (it answers no
    tick), nor a timer's."""

    @classmethod
    def of(cls, agent: Agent, cfg: config.Config) -> Declarations:
        """An agent's, from its class's marks and its `publishes` (which an instance may
        set before `Agent.__init__`: a key named after `--name`)."""
        d = cls()
        for attr, mark, value in marked(type(agent), "_tendril_input", "_tendril_tick",
                                         "_tendril_timer", "_tendril_answer"):
            if mark == "_tendril_input":
                key, out, immediate = value
                d.inputs.append(Input(key, attr, out, slot=len(d.inputs), immediate=immediate))
            elif mark == "_tendril_tick":
                inputs, out = value
                join = Join(inputs, attr, out)
                d.joins.append(join)
                d.inputs += [Input(k, attr, out, join, len(d.inputs) + i, i)
                             for i, k in enumerate(inputs)]
            elif mark == "_tendril_timer":
                period_s, out = value
                d.timers.append(Timer(period_s(cfg) if callable(period_s) else period_s, attr,
                                      out))
            else:
                d.answers.append(Answer(value, attr))
        if agent.tunable:
            for key in agent.tunable:  # a misspelt one is the agent's bug: named at once
                config.value_of(cfg, key)
            d.inputs.append(Input(keys.PARAM_SET, "_retune", keys.PARAM_CHANGED,
                                  slot=len(d.inputs), immediate=True))
        in_ticks = [i.out for i in d.inputs if i.out and not i.immediate] + list(agent.publishes)
        d.in_ticks = tuple(dict.fromkeys(k.expr for k in in_ticks))
        outs = [i.out for i in [*d.inputs, *d.timers] if i.out] + list(agent.publishes)
        d.outputs = {k.expr: k for k in outs}
        return d


def marked(cls: type, *marks: str) -> list[tuple[str, str, Any]]:
    """(method name, mark, its value) of every method of `cls` decorated with one of
    `marks`, in the order the methods are written (base classes first)."""
    methods: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        methods.update(vars(klass))
    return [(attr, mark, getattr(fn, mark)) for attr, fn in methods.items()
            for mark in marks if hasattr(fn, mark)]


class Fatal(RuntimeError):
    """An error of a behaviour's that a restart cannot help: the agent stops with
    EXIT_FATAL, and the launcher ends the run naming it."""
