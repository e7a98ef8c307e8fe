"""The Agent base: a behaviour's inputs, rule and outputs, and nothing else.

A behaviour declares its inputs with `@on(key)`, a rule over several inputs with
`@each_tick(key, key, ...)`, its periodic work with `@every(seconds)`, the queries it
answers with `@answers(key)`, and returns the message it wants published (`out=`), or
calls `self.publish`. A handler that needs an answer from the network yields an `Ask` and
gets the replies back, without holding up anything else (in lockstep its tick waits for
it). The rest is hidden: the lockstep and the journal (`tendril.dispatch`), the session's
declarations (`tendril.wire`), the process, its lock, timers and signals
(`tendril.runtime`), and the command line.

Handlers run one at a time, under the process's lock, so a behaviour needs no locks of its
own. In lockstep a stage handles one tick at a time, once it has all of it: that tick's
messages go to the handlers in the order the handlers are written in the class, then the
`@each_tick` rules run, and what they publish is stamped with the tick. In realtime (tick
-1) every message is handled as it comes. A payload that does not decode to the key's
message is dropped, counted and logged in one short line; the handler never sees it.

    class Echo(Agent):
        @on(keys.BEND_CMD, out=keys.pull("echo"))
        def follow(self, cmd: BendCmd) -> Pull: ...

    if __name__ == "__main__":
        Echo.main()
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import socket
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from tendril import config, keys
from tendril.lockstep import Join
from tendril.messages import AgentInfo, BadPayload, Message, ParamChanged, ParamSet, decode
from tendril.throttle import worth_a_line

if TYPE_CHECKING:
    import zenoh

    from tendril.dispatch import Dispatch

LOG_FIRST_DROPS = 5
"""Drops on a key logged one by one; after these, one line every LOG_DROPS_EVERY."""
LOG_DROPS_EVERY = 1000
LOG_REASON_CHARS = 160
"""A drop's reason is logged cut to this many characters, on one line: a decode error can
quote the data."""
EXIT_FATAL = 2
"""The exit code of an agent that a restart cannot help (a full disk, a journal that cannot
be resumed, a namesake already live): the launcher does not restart it."""
LAUNCHED_ENV = "TENDRIL_LAUNCHED"
"""Set to 1 by the launcher in its children's environment: their log lines are short."""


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

    In lockstep the message is handled in its tick (module docstring); `immediate` handles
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
        for attr, mark, value in _marked(type(agent), "_tendril_input", "_tendril_tick",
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


class Agent:
    """Base of every tendril process; see the module docstring."""

    publishes: ClassVar[tuple[keys.Key, ...]] = ()
    """Keys published with `self.publish` besides the handlers' `out` keys."""
    tunable: ClassVar[tuple[str, ...]] = ()
    """Config keys the behaviour reads afresh from `self.cfg` whenever it uses them, so that
    `tendril set` may change them while it runs (`param/set`); `retuned` hears of it."""

    def __init__(self, cfg: config.Config, args: argparse.Namespace) -> None:
        from tendril.dispatch import Dispatch  # it drives this class's handlers

        self.cfg = cfg
        self.args = args
        self.arm: str = args.arm or cfg.network.arm
        self.name: str = args.name or agent_name(type(self))
        self.endpoint: str = args.connect or cfg.network.endpoint
        self.log = logging.getLogger(self.name)
        self.dropped: Counter[str] = Counter()
        self.handler_errors = 0
        self.declared = Declarations.of(self, cfg)
        self.tick = -1
        """The tick being handled; -1 outside lockstep."""
        self.session: zenoh.Session | None = None
        """The process's Zenoh session, once it is open."""
        self.stopping = False
        """A plain flag, not an Event: set from signal handlers, which may come again while
        one runs (the kernel repeats a parent's death signal), where a lock would deadlock."""
        self.exit_code = 0
        self.orphaned = False
        """SIGHUP: the launcher died; stop without leaving (a restarted launcher resumes)."""
        self.dispatch: Dispatch = Dispatch(self)

    # -- what a behaviour overrides ---------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the agent's own command-line flags."""

    def setup(self) -> None:
        """Called once the session is open, before the first message."""

    def ready(self) -> None:
        """Called once set up and, with --resume, its journal replayed, before it is live:
        what the agent may do only once it knows the state its journal restored (the servo
        driver's torque, which a latched estop keeps off)."""

    @property
    def replaying(self) -> bool:
        """Whether its journal is being replayed (--resume): its handlers rebuild its state,
        its messages are not sent, and a driver touches no hardware."""
        return self.dispatch.muted

    def teardown(self) -> None:
        """Called once on the way out, while the session is still open."""

    def retuned(self, key: str) -> None:
        """Called once `self.cfg` holds a new value of the tunable `key`."""

    # -- what a behaviour calls ------------------------------------------------------

    def publish(self, key: keys.Key, msg: Message) -> None:
        """Send `msg` on `key`. While handling tick n a message of an earlier tick (or of
        none, -1) is stamped with tick n: a stage answers its tick, or sends a later one
        (the simulator's next). A `t` left at 0 is stamped with `now()`."""
        if key.expr not in self.declared.outputs:
            raise KeyError(f"{self.name} publishes {key.expr} but did not declare it")
        self.dispatch.publish(key.expr, msg)

    def send_again(self) -> None:
        """Send again everything of the newest tick sent, its TickDone included (the
        simulator, when the goal of its tick does not come)."""
        self.dispatch.send_again(force=True)

    def now(self) -> float:
        """Seconds on this agent's clock: the handled tick's time in lockstep (simulated
        time), wall time otherwise (comparable across machines)."""
        t = self.dispatch.tick_t
        return t if t is not None else time.time()

    def stop(self) -> None:
        """Leave the main loop after the current handler."""
        self.stopping = True
        if self.dispatch.wire is not None:
            self.dispatch.wire.runtime.stopped = True

    def fail(self, why: str) -> None:
        """Stop with exit code 1 (the launcher restarts the agent), logging `why`, which
        says what to check, as one error line. From `setup`: the agent never says it is
        live."""
        self.log.error("%s", why)
        self.exit_code = 1
        self.stop()

    def drop(self, key: str, reason: str, count: int = 1) -> None:
        """Count a message on `key` that is not taken (malformed, or refused by a rule of
        the agent's: the simulator's disturbance bounds), or `count` of them, and log it in
        one short line: the first LOG_FIRST_DROPS per key, then every LOG_DROPS_EVERY-th."""
        self.dropped[key] += count
        n = self.dropped[key]
        if worth_a_line(n, LOG_FIRST_DROPS, LOG_DROPS_EVERY, count):
            self.log.warning("dropped payload #%d on %s: %s", n, one_line(key, 80),
                             one_line(reason, LOG_REASON_CHARS))

    def info(self) -> AgentInfo:
        return AgentInfo(
            t=self.now(),
            name=self.name,
            pid=os.getpid(),
            host=socket.gethostname(),
            publishes=tuple(sorted(self.declared.outputs)),
            subscribes=tuple(spec.key.expr for spec in self.declared.inputs),
            dropped_payloads=sum(self.dropped.values()),
            zid=str(self.session.zid()),
            tunable=self.tunable,
            command=command_line(),
            cpu_s=time.process_time(),
            rss_mb=resident_mb(),
            behind=self.dispatch.wire.inbox.waiting() if self.dispatch.wire else 0,
            restarts=self.args.restarts,
        )

    # -- lifecycle -------------------------------------------------------------------

    @classmethod
    def main(cls, argv: Sequence[str] | None = None) -> None:
        """Parse the command line, run the agent, exit 0 on a clean stop."""
        name = agent_name(cls)
        parser = argparse.ArgumentParser(
            prog=f"python -m {module_name(cls)}", description=(cls.__doc__ or "").strip()
        )
        add_common_arguments(parser)
        cls.add_arguments(parser)
        args = parser.parse_args(argv)
        try:
            cfg = config_of(args)
        except config.ConfigError as e:
            print(f"{name}: {e}", file=sys.stderr)
            sys.exit(2)
        sys.exit(cls(cfg, args).run())

    def run(self) -> int:
        """Open the session, serve until stopped, close the session; the exit code."""
        from tendril.runtime import serve  # the process runs agents of this class

        return serve([self])

    def _retune(self, change: ParamSet) -> ParamChanged | None:
        """`tendril set`: a tunable key's new value into `self.cfg`, checked as the config
        file's would be, logged; answered either way. Keys of other agents are not ours."""
        if change.key not in self.tunable:
            return None
        was = config.toml_value(config.value_of(self.cfg, change.key))
        try:
            self.cfg = config.override(self.cfg, {change.key: config.parse_value(change.value)},
                                       where="tendril set")
        except config.ConfigError as e:
            self.log.warning("not set: %s", e)
            return ParamChanged(agent=self.name, key=change.key, value=was, was=was,
                                refused=str(e))
        now = config.toml_value(config.value_of(self.cfg, change.key))
        self.log.info("set %s = %s (was %s)%s", change.key, now, was,
                      f" at tick {self.tick}" if self.tick >= 0 else "")
        self.retuned(change.key)
        return ParamChanged(agent=self.name, key=change.key, value=now, was=was, refused="")


def config_of(args: argparse.Namespace) -> config.Config:
    """The config an agent's command line gives: --config, then each --set, then --secure;
    ConfigError naming the file or the key."""
    return config.load_set(args.config, args.set,
                           {"security.enabled": True} if args.secure else None)


def resident_mb() -> float:
    """The process's resident memory, MB, from /proc (Linux); 0 elsewhere."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every agent takes (and the launcher passes on)."""
    parser.add_argument("--arm", help="arm name, the key prefix tendril/<arm>/ (default: arm0)")
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help="Zenoh router endpoint (default: tcp/127.0.0.1:7447)")
    parser.add_argument("--config", metavar="FILE", help="TOML config file (default: paper values)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override one config value, as launch.py's --set does, e.g. "
                        "--set motors.port=/dev/ttyUSB1 (repeatable; VALUE is TOML)")
    parser.add_argument("--mode", choices=("peer", "client"),
                        help="Zenoh session mode (default: peer)")
    parser.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    parser.add_argument("--name", help="agent name, when running a second instance")
    parser.add_argument("--secure", action="store_true",
                        help="secure mode (docs/security.md): TLS to a tls/ router as this "
                        "agent's identity, with this machine's files of security.dir")
    parser.add_argument("--run-dir", default="runs/standalone", metavar="DIR",
                        help="folder for the files this agent writes, its journal among them "
                        "(default: %(default)s)")
    parser.add_argument("--join-at", type=int, metavar="TICK",
                        help="take part in a running lockstep from this tick (default: tick 0, "
                        "or arbiter.join_ahead_ticks after the newest tick handled when the "
                        "episode has begun); refused if a stage has handled it already")
    parser.add_argument("--restarts", type=int, default=0, metavar="N",
                        help="how many times the launcher has started this agent again, for "
                        "`tendril top` (default: 0)")
    parser.add_argument("--drop", metavar="AGENT:KEY@TICK,...", default="",
                        help="fault injection, for tests of the lockstep's healing: leave out "
                        "the first sending of these messages, as a lossy link would "
                        "(tendril.lockstep.drops_of)")
    parser.add_argument("--resume", action="store_true",
                        help="after a crash: replay this agent's journal in --run-dir and go "
                        "on where it was (the launcher restarts agents so); without it the "
                        "journal starts afresh")


class NameTaken(RuntimeError):
    """Another agent of this name is live on the arm."""


class Fatal(RuntimeError):
    """An error of a behaviour's that a restart cannot help: the agent stops with
    EXIT_FATAL, and the launcher ends the run naming it."""


def holder(session: zenoh.Session, arm: str, name: str, attempts: int = 5) -> str:
    """Who holds agent `name` of `arm`, as its info says: "pid P on host H": another
    session's answer (the asking agent answers to its name too), asked again while a
    session that has just joined does not know the holder's queryable yet."""
    import zenoh

    me = str(session.zid())
    for _ in range(attempts):
        for reply in session.get(keys.agent_info(name).on(arm), timeout=2.0,
                                 target=zenoh.QueryTarget.ALL):  # not only the nearest
            if reply.replier_id is not None and str(reply.replier_id.zid) == me:
                continue
            if (info := info_in(reply)) is not None:  # the key asked names `name`
                return f"pid {info.pid} on host {info.host}"
        time.sleep(0.5)
    return "its info does not answer"


def info_in(reply: zenoh.Reply) -> AgentInfo | None:
    """The AgentInfo of a reply, if it holds one naming the agent of the key it answered on:
    an agent's identity is never taken from the payload alone (secure mode's access control
    lets it answer only on its own key)."""
    try:
        info = decode(AgentInfo, reply.ok.payload.to_bytes())
    except (AttributeError, BadPayload):  # an error reply, or no info
        return None
    return info if info.name == keys.agent_in(str(reply.ok.key_expr)) else None


def command_line() -> str:
    """This process's command as one would type it again: `python -m MODULE ARGS` (the
    zygote's children too, whose `sys.argv` it sets so)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    argv = ["python", "-m", spec.name, *sys.argv[1:]] if spec else sys.orig_argv
    return shlex.join(argv)


def one_line(text: str, limit: int) -> str:
    """`text` on one line, cut to `limit` characters (marked by "...")."""
    flat = text[:limit + 1].replace("\r", "\\r").replace("\n", "\\n")
    return flat if len(flat) <= limit else flat[:limit - 3] + "..."


def _marked(cls: type, *marks: str) -> list[tuple[str, str, Any]]:
    """(method name, mark, its value) of every method of `cls` decorated with one of
    `marks`, in the order the methods are written (base classes first)."""
    methods: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        methods.update(vars(klass))
    return [(attr, mark, getattr(fn, mark)) for attr, fn in methods.items()
            for mark in marks if hasattr(fn, mark)]
