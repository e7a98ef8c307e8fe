"""The Agent base: one behaviour, one OS process, talking over Zenoh.

A behaviour declares its inputs with `@on(key)`, a rule over several inputs with
`@each_tick(key, key, ...)`, its periodic work with `@every(seconds)`, and returns
the message it wants published (`out=`), or calls `self.publish`. Outgoing
messages left at the default `t` and `tick` are stamped with the agent's clock
and the tick being handled. The base hides the rest: the session, the liveliness token
`agents/<name>` and the `agents/<name>/info` queryable, one liveliness token per
key it publishes, the msgpack codec, the command line, logging to stderr and to
`log/<name>`, and a clean exit on every way out.

Every handler runs on the agent's main thread, one message at a time, in arrival
order, so a behaviour needs no locks. A payload that does not decode to the key's
message is dropped, counted and logged; the handler never sees it.

    class Echo(Agent):
        @on(keys.BEND_CMD, out=keys.pull("echo"))
        def follow(self, cmd: BendCmd) -> Pull: ...

    if __name__ == "__main__":
        Echo.main()
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import queue
import signal
import socket
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import zenoh

from tendril import bus, config, keys
from tendril.messages import AgentInfo, BadPayload, Log, Message, decode, encode

LOG_FIRST_DROPS = 5
"""Drops on a key logged one by one; after these, one line every LOG_DROPS_EVERY."""
LOG_DROPS_EVERY = 1000


@dataclass(frozen=True)
class _Input:
    key: keys.Key
    handler: str
    out: keys.Key | None
    join: _TickJoin | None = None
    slot: int = 0


@dataclass(frozen=True)
class _Timer:
    period_s: float
    handler: str
    out: keys.Key | None


def on(key: keys.Key, *, out: keys.Key | None = None) -> Callable:
    """Run the method on every message of `key`; publish what it returns on `out`.

    A key with a wildcard (`pull/*`) passes the concrete relative key as a second
    argument: `def compose(self, pull: Pull, key: str)`.
    """

    def mark(fn: Callable) -> Callable:
        fn._tendril_input = (key, out)
        return fn

    return mark


def each_tick(*inputs: keys.Key, out: keys.Key | None = None) -> Callable:
    """Run the method once per tick with that tick's message of every input, in order;
    publish what it returns on `out`.

    Lockstep (DESIGN section 5): tick n runs once every live publisher of each input
    (its `agents/*/pub/<key>` token) has delivered tick n, or after the config's
    `arbiter.lockstep_timeout_s` with what has come (a warning names what is missing).
    A wildcard input passes a dict {relative key: message}. Realtime (tick -1): the
    method runs on every message, with the latest message of each other input.
    """

    def mark(fn: Callable) -> Callable:
        fn._tendril_tick = (inputs, out)
        return fn

    return mark


def every(period_s: float | Callable[[config.Config], float], *,
          out: keys.Key | None = None) -> Callable:
    """Run the method every `period_s` seconds (a number, or a function of the config,
    e.g. `lambda cfg: cfg.sim.tick_s`); publish what it returns on `out`."""

    def mark(fn: Callable) -> Callable:
        fn._tendril_timer = (period_s, out)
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


class Agent:
    """Base of every tendril process; see the module docstring."""

    publishes: ClassVar[tuple[keys.Key, ...]] = ()
    """Keys published with `self.publish` besides the handlers' `out` keys."""

    def __init__(self, cfg: config.Config, args: argparse.Namespace) -> None:
        self.cfg = cfg
        self.args = args
        self.arm: str = args.arm or cfg.network.arm
        self.name: str = args.name or agent_name(type(self))
        self.log = logging.getLogger(self.name)
        self.dropped: Counter[str] = Counter()
        self.handler_errors = 0
        self._exit_code = 0
        self._inputs = [
            _Input(key, attr, out) for attr, (key, out) in _marked(type(self), "_tendril_input")
        ]
        for attr, (inputs, out) in _marked(type(self), "_tendril_tick"):
            join = _TickJoin(self, inputs, attr, out, cfg.arbiter.lockstep_timeout_s)
            self._inputs += [_Input(k, attr, out, join, i) for i, k in enumerate(inputs)]
        self._joins = list({id(i.join): i.join for i in self._inputs if i.join}.values())
        self.tick = -1
        """The tick being handled; -1 outside lockstep."""
        self._tick_t: float | None = None
        self._handled: dict[int, int] = {}
        """Per @on input, the last tick it handled."""
        self._sent_tick, self._sent = -1, []
        """What was published while handling the last tick, to send again on a resend."""
        self._resent_at = -math.inf
        self._resend_holdoff_s = cfg.arbiter.lockstep_timeout_s / 2.0
        """A tick is sent again at most once in this time: the simulator resends a tick
        every lockstep timeout, and a stage that answered each copy of each input (a stage
        of k inputs k times, the next stage as often as all of its inputs came again) would
        multiply the copies round the loop, tick after tick, into a storm."""
        self._timers = [
            _Timer(period_s(cfg) if callable(period_s) else period_s, attr, out)
            for attr, (period_s, out) in _marked(type(self), "_tendril_timer")
        ]
        outs = [i.out for i in [*self._inputs, *self._timers] if i.out] + list(self.publishes)
        self._outputs: dict[str, keys.Key] = {k.expr: k for k in outs}
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stopping = threading.Event()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._live: dict[str, set[str]] = {}
        self._live_lock = threading.Lock()
        self.session: zenoh.Session | None = None

    # -- what a behaviour overrides ---------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the agent's own command-line flags."""

    def setup(self) -> None:
        """Called once the session is open, before the first message."""

    def teardown(self) -> None:
        """Called once on the way out, while the session is still open."""

    # -- what a behaviour calls ------------------------------------------------------

    def publish(self, key: keys.Key, msg: Message) -> None:
        """Send `msg` on `key`, stamped with `now()` and `self.tick` if left at the defaults."""
        if key.expr not in self._outputs:
            raise KeyError(f"{self.name} publishes {key.expr} but did not declare it")
        if msg.t == 0.0 and msg.tick == -1:
            msg = dataclasses.replace(msg, t=self.now(), tick=self.tick)
        payload = encode(msg)
        if self.tick >= 0:
            if self._sent_tick != self.tick:
                self._sent_tick, self._sent, self._resent_at = self.tick, [], -math.inf
            self._sent.append((key.expr, payload))
        self._publishers[key.expr].put(payload)

    def now(self) -> float:
        """Seconds on this agent's clock: the handled message's time in lockstep (simulated
        time), wall time otherwise (comparable across machines)."""
        return self._tick_t if self._tick_t is not None else time.time()

    def live_publishers(self, key: keys.Key) -> frozenset[str]:
        """The relative keys matching `key` that some live agent holds a publisher token for."""
        with self._live_lock:
            return frozenset(self._live.get(key.expr, ()))

    def stop(self) -> None:
        """Leave the main loop after the current handler."""
        self._stopping.set()
        self._inbox.put(None)

    def fail(self, why: str) -> None:
        """Stop with exit code 1 (the launcher restarts the agent), logging `why`, which
        says what to check, as one error line. From `setup`: the agent never says it is
        live."""
        self.log.error("%s", why)
        self._exit_code = 1
        self.stop()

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
            cfg = config.load(args.config)
        except config.ConfigError as e:
            print(f"{name}: {e}", file=sys.stderr)
            sys.exit(2)
        sys.exit(cls(cfg, args).run())

    def run(self) -> int:
        """Open the session, serve until stopped, close the session; the exit code."""
        self._setup_logging()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop())
        endpoint = self.args.connect or self.cfg.network.endpoint
        try:
            self.session = bus.open_session(endpoint, self.args.mode or self.cfg.network.mode)
        except bus.BusError as e:
            self.log.error("%s", e)
            return 1
        try:
            self._declare()
            self.setup()
            if not self._exit_code:  # live only once set up: a failed start is not a crash
                self._tokens.append(self.session.liveliness().declare_token(
                    f"{keys.prefix(self.arm)}/{keys.agent(self.name)}"))
                self.log.info("%s live on %s (pid %d)", self.name, endpoint, os.getpid())
                self._loop()
            self.teardown()
            return self._exit_code
        except Exception:
            self.log.critical("stopped by an error:\n%s", traceback.format_exc())
            return 1
        finally:
            self.session.close()

    def _declare(self) -> None:
        s, arm = self.session, self.arm
        self._tokens = []
        for expr, key in self._outputs.items():
            # BLOCK, not zenoh's default DROP: a phase change or a tick lost to a full
            # queue on a loaded machine stalls the controller; the rates are small.
            self._publishers[expr] = s.declare_publisher(
                key.on(arm), congestion_control=zenoh.CongestionControl.BLOCK)
            token = f"{keys.prefix(arm)}/{keys.publisher_token(self.name, key)}"
            self._tokens.append(s.liveliness().declare_token(token))
        self._subscribers = []
        for index, spec in enumerate(self._inputs):
            self._subscribers.append(s.declare_subscriber(spec.key.on(arm), self._enqueue(index)))
            watch = f"{keys.prefix(arm)}/agents/*/pub/{spec.key.expr}"
            self._subscribers.append(
                s.liveliness().declare_subscriber(watch, self._track(spec.key), history=True)
            )
        self._queryable = s.declare_queryable(keys.agent_info(self.name).on(arm), self._answer_info)

    def _enqueue(self, index: int) -> zenoh.handlers.Callback:
        put = self._inbox.put
        return _direct(lambda sample: put((index, str(sample.key_expr),
                                           sample.payload.to_bytes())))

    def _track(self, key: keys.Key) -> zenoh.handlers.Callback:
        def update(sample: zenoh.Sample) -> None:
            published = str(sample.key_expr).split("/pub/", 1)[1]
            with self._live_lock:
                live = self._live.setdefault(key.expr, set())
                if sample.kind == zenoh.SampleKind.PUT:
                    live.add(published)
                else:
                    live.discard(published)

        return _direct(update)

    def _loop(self) -> None:
        start = time.monotonic()
        due = [start + t.period_s for t in self._timers]
        prefix_len = len(keys.prefix(self.arm)) + 1
        while not self._stopping.is_set():
            wait = min(due, default=start + 3600) - time.monotonic()
            try:
                item = self._inbox.get(timeout=min(max(wait, 0.0), 0.1))
            except queue.Empty:
                item = None
            if item is not None:
                index, full_key, payload = item
                self._deliver(self._inputs[index], full_key[prefix_len:], payload)
            now = time.monotonic()
            for join in self._joins:
                for tick, args in join.overdue(now):
                    self._run_tick(join, tick, args)
            for i, timer in enumerate(self._timers):
                if now >= due[i] and not self._stopping.is_set():
                    due[i] = max(due[i] + timer.period_s, now)
                    self.tick, self._tick_t = -1, None  # a timer answers no tick
                    self._call(timer.handler, timer.out)

    def _deliver(self, spec: _Input, key: str, payload: bytes) -> None:
        try:
            msg = decode(spec.key.message, payload)
        except BadPayload as e:
            self._drop(key, str(e))
            return
        if spec.join is not None:
            if 0 <= msg.tick <= spec.join.done:
                self._resend(msg.tick)
                return
            for tick, args in spec.join.offer(spec.slot, key, msg, time.monotonic()):
                self._run_tick(spec.join, tick, args)
            return
        if msg.tick >= 0:
            last = self._handled.get(id(spec), -1)
            if msg.tick < last or (msg.tick == last and self._resend(msg.tick)):
                return
            self._handled[id(spec)] = msg.tick
        extra = (key,) if "*" in spec.key.expr else ()
        self.tick, self._tick_t = msg.tick, msg.t if msg.tick >= 0 else None
        self._call(spec.handler, spec.out, msg, *extra)

    def _resend(self, tick: int) -> bool:
        """A tick handled before came again (the simulator resends a tick whose goal did not
        come, DESIGN section 5): send again what was sent for it, so that a message lost on
        the way is made good; False when nothing was sent for it."""
        if tick != self._sent_tick or not self._sent:
            return False
        now = time.monotonic()
        if now - self._resent_at >= self._resend_holdoff_s:
            self._resent_at = now
            for expr, payload in self._sent:
                self._publishers[expr].put(payload)
        return True

    def _run_tick(self, join: _TickJoin, tick: int, args: list[Any]) -> None:
        self.tick = tick
        stamps = [m.t for a in args for m in (a.values() if isinstance(a, dict) else [a])]
        self._tick_t = max(stamps) if tick >= 0 and stamps else None
        self._call(join.handler, join.out, *args)

    def _call(self, handler: str, out: keys.Key | None, *args: Any) -> None:
        try:
            result = getattr(self, handler)(*args)
            if out is not None and result is not None:
                self.publish(out, result)
        except Exception:
            self.handler_errors += 1
            self.log.error("%s failed:\n%s", handler, traceback.format_exc())

    def _drop(self, key: str, reason: str) -> None:
        self.dropped[key] += 1
        n = self.dropped[key]
        if n <= LOG_FIRST_DROPS or n % LOG_DROPS_EVERY == 0:
            self.log.warning("dropped payload #%d on %s: %s", n, key, reason)

    def info(self) -> AgentInfo:
        return AgentInfo(
            t=self.now(),
            name=self.name,
            pid=os.getpid(),
            host=socket.gethostname(),
            publishes=tuple(sorted(self._outputs)),
            subscribes=tuple(spec.key.expr for spec in self._inputs),
            dropped_payloads=sum(self.dropped.values()),
        )

    def _answer_info(self, query: zenoh.Query) -> None:
        query.reply(keys.agent_info(self.name).on(self.arm), encode(self.info()))

    def _setup_logging(self) -> None:
        level = self.args.log_level or self.cfg.logging.level
        self.log.setLevel(level)
        self.log.propagate = False
        stderr = logging.StreamHandler(sys.stderr)
        stderr.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.log.addHandler(stderr)
        self.log.addHandler(_NetworkLog(self))


class _TickJoin:
    """Gathers the inputs of one `@each_tick` handler and says when a tick may run."""

    def __init__(self, agent: Agent, inputs: Sequence[keys.Key], handler: str,
                 out: keys.Key | None, timeout_s: float) -> None:
        self.agent = agent
        self.inputs = inputs
        self.handler = handler
        self.out = out
        self.timeout_s = timeout_s
        self.wildcard = ["*" in k.expr for k in inputs]
        self.latest: list[dict[str, Message]] = [{} for _ in inputs]
        self.pending: dict[int, list[dict[str, Message]]] = {}
        self.first_seen: dict[int, float] = {}
        self.warned: set[int] = set()
        self.done = -1

    def _args(self, per_input: list[dict[str, Message]]) -> list[Any] | None:
        """Handler arguments, or None while a single-key input has no message."""
        args = []
        for wildcard, got in zip(self.wildcard, per_input, strict=True):
            if wildcard:
                args.append(dict(sorted(got.items())))
            elif got:
                args.append(next(iter(got.values())))
            else:
                return None
        return args

    def offer(self, slot: int, key: str, msg: Message, now: float) -> list[tuple[int, list]]:
        if msg.tick < 0:
            self.latest[slot][key] = msg
            args = self._args(self.latest)
            return [] if args is None else [(-1, args)]
        if msg.tick <= self.done:
            return []  # a resent tick already handled
        tick = self.pending.setdefault(msg.tick, [{} for _ in self.inputs])
        self.first_seen.setdefault(msg.tick, now)
        tick[slot][key] = msg
        return self._release(self._complete)

    def _complete(self, n: int) -> bool:
        for key, got in zip(self.inputs, self.pending[n], strict=True):
            live = self.agent.live_publishers(key)
            if not live <= got.keys() or not (got or "*" in key.expr):
                return False
        return True

    def overdue(self, now: float) -> list[tuple[int, list]]:
        def late(n: int) -> bool:
            if now - self.first_seen[n] < self.timeout_s:
                return False
            if n not in self.warned:
                self.warned.add(n)
                missing = [k.expr for k, got in zip(self.inputs, self.pending[n], strict=True)
                           if not self.agent.live_publishers(k) <= got.keys()]
                self.agent.log.warning("tick %d: nothing on %s after %.1f s; going on without",
                                       n, ", ".join(missing), self.timeout_s)
            return self._args(self.pending[n]) is not None

        return self._release(late)

    def _release(self, ready: Callable[[int], bool]) -> list[tuple[int, list]]:
        """The oldest pending tick, if ready, else the newest ready one (older ones are
        abandoned: they will not complete once a later tick has)."""
        for n in sorted(self.pending, reverse=True):
            if ready(n):
                args = self._args(self.pending[n])
                if args is None:
                    continue
                for old in [m for m in self.pending if m <= n]:
                    del self.pending[old]
                    del self.first_seen[old]
                    self.warned.discard(old)
                self.done = n
                return [(n, args)]
        return []


class _NetworkLog(logging.Handler):
    """Publishes the agent's log records on `log/<name>`."""

    def __init__(self, agent: Agent) -> None:
        super().__init__()
        self.agent = agent
        self.key = keys.log(agent.name)
        agent._outputs[self.key.expr] = self.key

    def emit(self, record: logging.LogRecord) -> None:
        publisher = self.agent._publishers.get(self.key.expr)
        if publisher is None or self.agent.session is None or self.agent.session.is_closed():
            return
        msg = Log(t=record.created, level=record.levelname, msg=record.getMessage())
        publisher.put(encode(msg))


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every agent takes (and the launcher passes on)."""
    parser.add_argument("--arm", help="arm name, the key prefix tendril/<arm>/ (default: arm0)")
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help="Zenoh router endpoint (default: tcp/127.0.0.1:7447)")
    parser.add_argument("--config", metavar="FILE", help="TOML config file (default: paper values)")
    parser.add_argument("--mode", choices=("peer", "client"),
                        help="Zenoh session mode (default: peer)")
    parser.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    parser.add_argument("--name", help="agent name, when running a second instance")
    parser.add_argument("--run-dir", default="runs/standalone", metavar="DIR",
                        help="folder for the files this agent writes (default: %(default)s)")


def _direct(fn: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback:
    """Run `fn` on zenoh's receiving thread: samples reach the inbox in the order each
    link delivered them (zenoh's default runs every subscriber on a thread of its own,
    which reorders messages of different keys, even from one sender)."""
    return zenoh.handlers.Callback(fn, indirect=False)


def _marked(cls: type, mark: str) -> list[tuple[str, Any]]:
    """(method name, mark) of every method of `cls` decorated with `on` or `every`."""
    return [
        (attr, getattr(fn, mark))
        for attr in dir(cls)
        if not attr.startswith("__") and hasattr(fn := getattr(cls, attr), mark)
    ]
