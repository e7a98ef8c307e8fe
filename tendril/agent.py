"""The Agent base: a behaviour's inputs, rule and outputs, and nothing else. It gathers the
class's marks (tendril.behaviour); its dispatch runs the handlers in lockstep, one at a time
under the process's lock (tendril.dispatch, docs/protocol.md, Lockstep), and its process
holds the session (tendril.runtime).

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
import socket
import sys
import time
from collections import Counter
from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

from tendril import config, keys
from tendril.behaviour import (
    Ask,
    Declarations,
    Fatal,
    agent_name,
    answers,
    each_tick,
    every,
    module_name,
    on,
)
from tendril.dispatch import Dispatch
from tendril.messages import AgentInfo, Message, ParamChanged, ParamSet
from tendril.process import add_common_arguments, command_line, config_of, resident_mb
from tendril.runtime import serve
from tendril.throttle import worth_a_line

if TYPE_CHECKING:
    import zenoh

__all__ = ["Agent", "Ask", "Fatal", "answers", "each_tick", "every", "on"]
"""What a behaviour's file imports: the base and the marks of tendril.behaviour."""

LOG_FIRST_DROPS = 5
"""Drops on a key logged one by one; after these, one line every LOG_DROPS_EVERY."""
LOG_DROPS_EVERY = 1000
LOG_REASON_CHARS = 160
"""A drop's reason is logged cut to this many characters, on one line: a decode error can
quote the data."""


class Agent:
    """Base of every tendril process. Handlers run one at a time, under the process's lock,
    so a behaviour needs no locks of its own. In lockstep a tick's messages go to the
    handlers in the order they are written in the class, then the `@each_tick` rules run,
    and what they publish is stamped with the tick; in realtime (tick -1) every message is
    handled as it comes. A payload that does not decode to its key's message is dropped,
    counted and logged (`drop`); the handler never sees it. A handler that needs an answer
    from the network yields an `Ask` and is sent the replies, holding up nothing else."""

    publishes: ClassVar[tuple[keys.Key, ...]] = ()
    """Keys published with `self.publish` besides the handlers' `out` keys."""
    tunable: ClassVar[tuple[str, ...]] = ()
    """Config keys the behaviour reads afresh from `self.cfg` whenever it uses them, so that
    `tendril set` may change them while it runs (`param/set`); `retuned` hears of it."""

    def __init__(self, cfg: config.Config, args: argparse.Namespace) -> None:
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


def one_line(text: str, limit: int) -> str:
    """`text` on one line, cut to `limit` characters (marked by "...")."""
    flat = text[:limit + 1].replace("\r", "\\r").replace("\n", "\\n")
    return flat if len(flat) <= limit else flat[:limit - 3] + "..."
