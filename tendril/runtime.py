"""The process: one Zenoh session for its agents (one, or several composed), one lock
their handlers run under, their timers, signals, logging and lifecycle.

Data is handled where it arrives: each Zenoh callback takes the lock and runs the agent's
dispatch (tendril.dispatch) on Zenoh's own thread, and what an agent sends to another of
the same process is handed over under the same lock once the handler that sent it has
returned (`Runtime.run`), never by one agent reaching into another. The main thread runs
the timers (`@every`), and every LOOK_EVERY_S looks for new members and for ticks waited
on too long. The lifecycle: open the session; declare everything but the agent tokens;
take in the liveliness history; set each agent up, open its journal (replaying it with
--resume), say it is live; serve until one stops; say each leaves (unless it failed or is
to be resumed), tear it down, close the session. The exit code is the worst of the
agents'; a failure is logged, and EXIT_FATAL when a restart cannot help.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tendril import bus, keys
from tendril.agent import EXIT_FATAL, LAUNCHED_ENV, Agent, Fatal, NameTaken, holder
from tendril.dispatch import TICK_DONE
from tendril.files import DiskError
from tendril.journal import JournalError
from tendril.messages import Log, encode
from tendril.wire import Wire

LOOK_EVERY_S = 0.02
"""How often the main thread looks for new members and for ticks waited on too long, and
the longest it sleeps (a stop asked by a signal or a handler is seen within it)."""
NAMESAKE_WAIT_S = 15.0
"""--resume: how long a restarted agent waits for its predecessor's token to go (a machine
that vanished is noticed after Zenoh's lease, 10 s)."""

Local = tuple[Agent, int, str, "bytes | int", bytes]
"""(agent, input slot, relative key, payload or its size, attachment) to hand over."""


class Runtime:
    """The agents of one process, their lock, and what they hand each other."""

    def __init__(self, agents: Sequence[Agent]) -> None:
        self.agents = agents
        self.composed = len(agents) > 1
        self.lock = threading.RLock()
        self._busy = False
        """A dispatch runs (on the thread holding the lock): what it sends to the others
        of the process waits in `_local` until it returns."""
        self._local: deque[Local] = deque()
        self._started = False
        self._early: list[tuple[Agent, Callable, tuple]] = []
        """What came before every agent was set up, in order."""
        self._routes: dict[tuple[str, str], list[tuple[Agent, tuple[int, ...]]]] = {}

    def stopping(self) -> bool:
        return any(a.stopping for a in self.agents)

    def run(self, agent: Agent, fn: Callable, *args: Any) -> None:
        """`fn(*args)` for `agent` under the lock, from any thread, then what it handed to
        the others of the process; a failure stops `agent` (`guarded`). Before the agents
        are set up it is kept for then; once they stop, let go."""
        with self.lock:
            if not self._started:
                self._early.append((agent, fn, args))
                return
            if self._busy:  # within a dispatch of this thread, which guards it
                fn(*args)
                return
            if self.stopping():
                return
            self._busy = True
            try:
                guarded(agent, fn, *args)
                while self._local and not self.stopping():
                    peer, slot, key, payload, attachment = self._local.popleft()
                    guarded(peer, peer.dispatch.receive, slot, key, payload, attachment)
            finally:
                self._busy = False

    def route(self, sender: Agent, expr: str, full_key: str, payload: bytes,
              attachment: bytes) -> None:
        """Hand a message `sender` put on Zenoh to the agents of this process that take it."""
        if expr == sender.dispatch.stage.outbox.done_key:
            routes = [(peer, (TICK_DONE,)) for peer in self.agents
                      if peer is not sender and sender.name in peer.dispatch.wire.followed]
        elif (routes := self._routes.get((sender.name, expr))) is None:
            routes = self._routes[sender.name, expr] = self._subscribers(sender, full_key)
        if not routes:
            return
        size = len(payload)
        heard = size if size > sender.cfg.network.max_payload_bytes else payload
        relative = full_key[len(keys.prefix(sender.arm)) + 1:]
        self.run(sender, self._local.extend, [(peer, slot, relative, heard, attachment)
                                              for peer, slots in routes for slot in slots])

    def _subscribers(self, sender: Agent, full_key: str) -> list[tuple[Agent, tuple[int, ...]]]:
        """The other agents of this process that subscribe to `full_key`, with the inputs
        it matches."""
        import zenoh

        sent = zenoh.KeyExpr(full_key)
        routes = [(peer, tuple(spec.slot for spec in peer.declared.inputs
                               if zenoh.KeyExpr(spec.key.on(peer.arm)).intersects(sent)))
                  for peer in self.agents if peer is not sender]
        return [(peer, slots) for peer, slots in routes if slots]

    def begin(self) -> None:
        """Every agent is set up: what came meanwhile is handled, in order, and from now on
        what comes as it comes."""
        with self.lock:
            self._started = True
            early, self._early = self._early, []
            for agent, fn, args in early:
                self.run(agent, fn, *args)

    def loop(self) -> None:
        """The main thread until an agent stops: the timers, and the looks."""
        timers = [(agent, timer) for agent in self.agents for timer in agent.declared.timers]
        start = time.monotonic()
        due = [start + timer.period_s for _, timer in timers]
        looked_at = -math.inf
        while not self.stopping():
            now = time.monotonic()
            wake = min([*due, looked_at + LOOK_EVERY_S])
            if wake > now:
                time.sleep(min(wake - now, LOOK_EVERY_S))
                continue
            if now >= looked_at + LOOK_EVERY_S:
                looked_at = now
                for agent in self.agents:
                    self.run(agent, _look, agent, now)
            for i, (agent, timer) in enumerate(timers):
                if now >= due[i] and not agent.stopping:
                    due[i] = max(due[i] + timer.period_s, now)
                    self.run(agent, agent.dispatch.timer, timer.handler, timer.out)


def _look(agent: Agent, now: float) -> None:
    agent.dispatch.members()  # follows the TickDones of a member that just came
    agent.dispatch.warn_if_waiting(now)


def serve(agents: Sequence[Agent], composed: bool = False) -> int:
    """Run `agents` in this process until one stops, on one Zenoh session (module
    docstring): one agent (`Agent.run`), or several (tendril.compose), which hand each
    other their messages at once and put them on Zenoh for every other process. With one
    failed, the others do not leave the lockstep (the launcher restarts them together,
    resumed). The log lines of `composed` agents carry their names."""
    first = agents[0]
    for agent in agents:
        setup_logging(agent, named=composed)
    runtime = Runtime(agents)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: [a.stop() for a in agents])
    signal.signal(signal.SIGHUP, lambda *_: [_orphan(a) for a in agents])
    try:
        session = bus.open_session(first.endpoint, first.args.mode or first.cfg.network.mode,
                                   first.cfg.security, first.name)
    except bus.BusError as e:
        first.log.error("%s", e)
        return 1
    for agent in agents:
        agent.session = session
        agent.dispatch.wire = Wire(agent, session, runtime)
    try:
        if _each(agents, lambda a: a.dispatch.wire.declare()):
            # the liveliness history (who publishes what) in before the first tick: a stage
            # that ran a tick without knowing of a member would not have waited for it (nor
            # could it tell a namesake); done once no token came for a while
            bus.await_history(lambda: [a.dispatch.membership.changes for a in agents],
                              lambda: any(a.stopping for a in agents))
            if _each(agents, _start):
                _await_peers(agents)
                runtime.begin()
                runtime.loop()
        with runtime.lock:
            if any(a.exit_code for a in agents):
                for agent in agents:
                    agent.orphaned |= not agent.exit_code
            _each(agents, _finish, all_of_them=True)
        return max(a.exit_code for a in agents)
    finally:
        for agent in agents:
            if agent.dispatch.journal is not None:
                agent.dispatch.journal.close()
        session.close()


def _start(agent: Agent) -> None:
    """From a session with the liveliness history in: set up, open the journal, and say
    the agent is live (only once set up: a failed start is not a crash)."""
    agent.dispatch.members()
    _refuse_a_namesake(agent)
    agent.setup()
    agent.dispatch.open_journal(Path(agent.args.run_dir), agent.args.resume)
    if not agent.exit_code:
        agent.dispatch.wire.live()
        agent.log.info("%s live on %s (pid %d)", agent.name, agent.endpoint, os.getpid())


def _finish(agent: Agent) -> None:
    """On the way out: say the agent leaves the lockstep (unless it failed, or is to be
    resumed), then its teardown."""
    if not agent.exit_code and not agent.orphaned:
        agent.dispatch.leave()
    agent.teardown()


def _orphan(agent: Agent) -> None:
    agent.orphaned = True
    agent.stop()


def _refuse_a_namesake(agent: Agent) -> None:
    """NameTaken when an agent of this name is live on the arm already (with --resume,
    still live after NAMESAKE_WAIT_S: a predecessor's token goes with it)."""
    end = time.monotonic() + (NAMESAKE_WAIT_S if agent.args.resume else 0.0)
    while agent.name in agent.dispatch.membership.agents:
        if time.monotonic() >= end:
            raise NameTaken(f"an agent named {agent.name} is live on arm {agent.arm} "
                            f"already: {holder(agent.session, agent.arm, agent.name)}; stop "
                            f"it, or run this one under another --name (or --arm)")
        time.sleep(0.2)


def _each(agents: Sequence[Agent], step: Callable[[Agent], None], *,
          all_of_them: bool = False) -> bool:
    """`step` of every agent in turn, until one fails (`all_of_them`: every agent's all the
    same); whether none failed."""
    for agent in agents:
        if not guarded(agent, step, agent) and not all_of_them:
            return False
    return not any(a.exit_code for a in agents)


def guarded(agent: Agent, fn: Callable, *args: Any) -> bool:
    """`fn(*args)`; False, with the agent stopped with its exit code, if it raised: a
    failure is logged, EXIT_FATAL when a restart cannot help."""
    try:
        fn(*args)
        return True
    except (DiskError, JournalError, NameTaken, Fatal) as e:
        agent.log.error("%s", e)
        agent.exit_code = EXIT_FATAL
    except Exception:
        agent.log.critical("stopped by an error:\n%s", traceback.format_exc())
        agent.exit_code = 1
    agent.stop()
    return False


def _await_peers(agents: Sequence[Agent]) -> None:
    """Until every agent of the process has heard the others' tokens, which come on Zenoh's
    threads: the first tick handled is then one whose every member is known."""
    end = time.monotonic() + bus.HISTORY_WAIT_S
    while any(b.name not in a.dispatch.membership.agents for a in agents for b in agents
              if b is not a):
        if time.monotonic() > end or any(a.stopping for a in agents):
            return
        time.sleep(0.001)


def setup_logging(agent: Agent, named: bool) -> None:
    """Log lines on stderr and on `log/<name>`. Under the launcher, which prefixes each
    line with its process's name and keeps it in logs/<name>.log of the dated run folder,
    a line holds the time of day and the agent's name only when the process holds composed
    agents (`named`)."""
    level = agent.args.log_level or agent.cfg.logging.level
    agent.log.setLevel(level)
    agent.log.propagate = False
    stderr = logging.StreamHandler(sys.stderr)
    launched = os.environ.get(LAUNCHED_ENV) == "1"
    name = "%(name)s: " if named or not launched else ""
    stderr.setFormatter(logging.Formatter(
        f"%(asctime)s{'.%(msecs)03d' if launched else ''} %(levelname)s {name}%(message)s",
        "%H:%M:%S" if launched else None))
    agent.log.addHandler(stderr)
    agent.log.addHandler(_NetworkLog(agent))


class _NetworkLog(logging.Handler):
    """Publishes the agent's log records on `log/<name>`, once its wire is declared and
    while its session is open."""

    def __init__(self, agent: Agent) -> None:
        super().__init__()
        self.agent = agent
        self.key = keys.log(agent.name)
        agent.declared.outputs[self.key.expr] = self.key

    def emit(self, record: logging.LogRecord) -> None:
        wire, session = self.agent.dispatch.wire, self.agent.session
        if wire is None or self.key.expr not in wire.full_keys or session is None \
                or session.is_closed():
            return
        msg = Log(t=record.created, level=record.levelname, msg=record.getMessage())
        wire.send(self.key.expr, encode(msg))
