"""The process: one Zenoh session for its agents (one, or several composed), one lock
their handlers run under, their timers, signals, logging and lifecycle."""

from __future__ import annotations

import argparse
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
from typing import TYPE_CHECKING, Any

import zenoh

from tendril import bus, config, keys
from tendril.behaviour import Fatal, Timer
from tendril.dispatch import TICK_DONE
from tendril.files import DiskError
from tendril.journal import JournalError
from tendril.lockstep import Joining
from tendril.messages import BadPayload, EpisodeBegin, JoinAsk, Log, decode, encode
from tendril.process import EXIT_FATAL, NameTaken, holder
from tendril.wire import Wire, ask_join

if TYPE_CHECKING:
    from tendril.agent import Agent

LOOK_EVERY_S = 0.02
"""How often the main thread looks for new members and for ticks waited on too long, and
the longest it sleeps (a stop asked by a signal or a handler is seen within it)."""
JOIN_ASKS = 5
"""How many times an agent asks to join the lockstep before it gives up."""
JOIN_TIMEOUT_S = 2.0
"""How long a join's ask waits for the answers."""
NAMESAKE_WAIT_S = 15.0
"""--resume: how long a restarted agent waits for its predecessor's token to go (a machine
that vanished is noticed after Zenoh's lease, 10 s)."""

class Runtime:
    """The agents of one process, their lock, and the work waiting for it: samples that
    came, what the agents hand each other, and the timers. Data is handled where it arrives:
    each Zenoh callback runs the agent's dispatch on Zenoh's own thread, under the lock;
    what an agent sends to another of the process is handed over under the same lock once
    the handler that sent it has returned, never by one agent reaching into another. A
    thread that finds the lock taken leaves its work to the thread holding it, which does
    all that waits in the order it came (`pump`), and the timers as they fall due: no thread
    waits for another, and a lockstep whose every stage is in this process still runs its
    timers and hears an estop. The main thread sleeps until a timer is due, and every
    LOOK_EVERY_S looks for new members and for ticks waited on too long (`loop`)."""

    def __init__(self, agents: Sequence[Agent], composed: bool = False) -> None:
        self.agents = list(agents)
        self.composed = composed or len(agents) > 1
        self.session: zenoh.Session | None = None
        self.lock = threading.Lock()
        self._work: deque[tuple[Agent, Callable, tuple]] = deque()
        """(agent, fn, args) to run under the lock, oldest first."""
        self._started = False
        self.begun = False
        """Set once every agent is set up and the work that waits is done (`begin`)."""
        self.stopped = False
        """Set as soon as one of the agents stops (`Agent.stop`)."""
        self._routes: dict[tuple[str, str], list[tuple[Agent, tuple[int, ...]]]] = {}
        self._timers: list[tuple[Agent, Timer]] = []
        self._due: list[float] = []
        self._looked_at = -math.inf
        self._episodes: deque[tuple[str, zenoh.Query]] = deque()
        """The `agents/<name>/episode` queries come, for the main thread (`_renew`)."""

    def hosts(self, name: str) -> bool:
        """Whether agent `name` is one of this process's."""
        return any(a.name == name for a in self.agents)

    def run(self, agent: Agent, fn: Callable, *args: Any) -> None:
        """`fn(*args)` for `agent` under the lock, from any thread: now, or by the thread
        that holds the lock, after what came before it; a failure stops `agent`
        (`guarded`). Before every agent is set up it is kept for then."""
        self._work.append((agent, fn, args))
        self.pump()

    def pump(self) -> None:
        """Do the work waiting, unless another thread holds the lock (it does it then)."""
        while self._started and self.lock.acquire(blocking=False):
            try:
                self._drain()
            finally:
                self.lock.release()
            if not self._work or self.stopped:
                return

    def _drain(self) -> None:
        """The work waiting, in order, and the timers as they fall due between: what waits
        when a timer is due is done first, so that a slow timer (a bus cycle) acts on the
        newest messages, not on those of the cycle before."""
        work = self._work
        next_due = min(self._due, default=math.inf)
        while not self.stopped:
            if time.monotonic() >= min(next_due, self._looked_at + LOOK_EVERY_S):
                for _ in range(len(work)):
                    if self.stopped:
                        return
                    agent, fn, args = work.popleft()
                    guarded(agent, fn, *args)
                self._run_due(time.monotonic())
                next_due = min(self._due, default=math.inf)
            if not work:
                return
            agent, fn, args = work.popleft()
            guarded(agent, fn, *args)

    def _run_due(self, now: float) -> None:
        if now >= self._looked_at + LOOK_EVERY_S:
            self._looked_at = now
            for agent in self.agents:
                guarded(agent, _look, agent, now)
        for i, (agent, timer) in enumerate(self._timers):
            if now >= self._due[i] and not agent.stopping:
                self._due[i] = max(self._due[i] + timer.period_s, now)
                guarded(agent, agent.dispatch.timer, timer.handler, timer.out)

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
        for peer, slots in routes:
            for slot in slots:
                self._work.append((peer, peer.dispatch.receive,
                                   (slot, relative, heard, attachment)))
        self.pump()

    def _subscribers(self, sender: Agent, full_key: str) -> list[tuple[Agent, tuple[int, ...]]]:
        """The other agents of this process that subscribe to `full_key`, with the inputs
        it matches."""
        sent = zenoh.KeyExpr(full_key)
        routes = [(peer, tuple(spec.slot for spec in peer.declared.inputs
                               if zenoh.KeyExpr(spec.key.on(peer.arm)).intersects(sent)))
                  for peer in self.agents if peer is not sender]
        return [(peer, slots) for peer, slots in routes if slots]

    def begin(self) -> None:
        """Every agent is set up: what came meanwhile is done, in order, and from now on
        what comes as it comes; the timers start."""
        now = time.monotonic()
        self._timers = [(agent, timer) for agent in self.agents
                        for timer in agent.declared.timers]
        self._due = [now + timer.period_s for _, timer in self._timers]
        self.stopped |= any(a.stopping for a in self.agents)  # asked before the wires were
        self._started = self.begun = True
        self.pump()

    def declare_episodes(self) -> None:
        """Each agent's `agents/<name>/episode` queryable, for the process's lifetime; none
        in secure mode, whose access control does not tell the launcher from any other
        identity that may query."""
        for agent in self.agents:
            if agent.cfg.security.enabled:
                continue
            self.session.declare_queryable(
                keys.agent_episode(agent.name).on(agent.arm),
                lambda query, name=agent.name: self._episodes.append((name, query)))

    def _renew(self) -> None:
        """The agents asked to begin a new episode (`agents/<name>/episode`): each torn
        down and its journal closed, then made anew from the episode's config, with its
        files in the episode's folder, on the same wire: its declarations and tokens stay
        (it never looks gone, nor lets a namesake in), and so does what it knows of who is
        live. Each query is answered with the new agent's info once it is live, or why it
        is not."""
        asked: dict[str, tuple[Agent, config.Config, EpisodeBegin, zenoh.Query]] = {}
        while self._episodes:
            name, query = self._episodes.popleft()
            old = next(a for a in self.agents if a.name == name)
            try:
                begin = decode(EpisodeBegin, query.payload.to_bytes() if query.payload else b"")
                cfg = config.loads(begin.config, f"episode {begin.episode}'s config")
            except (BadPayload, config.ConfigError) as e:
                query.reply_err(f"{name}: no new episode: {e}")
                query.drop()
                continue
            asked[name] = (old, cfg, begin, query)
        if not asked:
            return
        with self.lock:
            self._started = False
            retired = [old for old, _, _, _ in asked.values()]
            for old in retired:
                guarded(old, old.teardown)
                if old.dispatch.journal is not None:
                    old.dispatch.journal.close()
                for handler in list(old.log.handlers):
                    old.log.removeHandler(handler)
            self._work = deque(w for w in self._work if w[0] not in retired)
            for old in retired:
                old.dispatch.wire.inbox.clear()  # what waited for it is let go
            self._routes.clear()
            fresh = []
            for old, cfg, begin, _ in asked.values():
                args = argparse.Namespace(**{**vars(old.args), "run_dir": begin.run_dir,
                                             "resume": False})
                new = type(old)(cfg, args)
                self.agents[self.agents.index(old)] = new
                setup_logging(new, named=self.composed)
                new.session = self.session
                old.dispatch.wire.renew(new)
                if guarded(new, _start, new, False):
                    fresh.append(new)
        for new in fresh:
            _, _, begin, query = asked[new.name]
            query.reply(keys.agent_episode(new.name).on(new.arm), encode(new.info()))
            query.drop()
            new.log.info("episode %d in %s", begin.episode, begin.run_dir)
        for name, (_, _, _, query) in asked.items():
            if not any(a.name == name for a in fresh):
                query.reply_err(f"{name}: could not begin the episode; see its log")
                query.drop()
        self.begin()

    def loop(self) -> None:
        """The main thread until an agent stops: the timers, and the looks, as they fall
        due, unless another thread holding the lock does them meanwhile; and whether the
        router is still there."""
        router = bus.RouterWatch(self.session)
        while not self.stopped:
            if self._episodes:
                self._renew()
            _say_router(router, self.agents[0])
            wake = min([*self._due, self._looked_at + LOOK_EVERY_S])
            if (wait := wake - time.monotonic()) > 0:
                time.sleep(min(wait, LOOK_EVERY_S))
            # waits while another thread holds the lock (which runs what falls due
            # meanwhile): a loop that tried again at once would take the GIL from it
            if self.lock.acquire(timeout=LOOK_EVERY_S):
                try:
                    self._drain()
                finally:
                    self.lock.release()
            self.pump()


def _say_router(router: bus.RouterWatch, agent: Agent) -> None:
    """Say in the log when the process's router is gone, and when it is back: its agents
    wait for it meanwhile, for its launcher may be resumed (docs/protocol.md, Recovery,
    8)."""
    change = router.look(time.monotonic())
    if change == router.GONE:
        agent.log.warning("the router at %s is gone; waiting for it to come back (the arm's "
                          "launcher may be started again with --resume), or stop this one "
                          "with Ctrl-C", agent.endpoint)
    elif change == router.BACK:
        agent.log.info("the router at %s is back, after %.0f s", agent.endpoint,
                       router.away_s)


def _look(agent: Agent, now: float) -> None:
    agent.dispatch.members()  # follows the TickDones of a member that just came
    agent.dispatch.warn_if_waiting(now)
    agent.dispatch.wire.report_overflow()


def serve(agents: Sequence[Agent], composed: bool = False) -> int:
    """Run `agents` in this process until one stops, on one Zenoh session: one agent
    (`Agent.run`), or several (tendril.compose), which hand each other their messages at
    once and put them on Zenoh for every other process. The lifecycle: open the session;
    declare everything but the agent tokens; take in the liveliness history; set each agent
    up, open its journal (replaying it with --resume), say it is live; serve until one
    stops; say each leaves (unless it failed or is to be resumed), tear it down, close the
    session. With one failed, the others do not leave the lockstep (the launcher restarts
    them together, resumed). The exit code is the worst of the agents'; a failure is logged,
    and EXIT_FATAL when a restart cannot help. The log lines of `composed` agents carry
    their names."""
    first = agents[0]
    for agent in agents:
        setup_logging(agent, named=composed)
    runtime = Runtime(agents, composed)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: [a.stop() for a in runtime.agents])
    signal.signal(signal.SIGHUP, lambda *_: [_orphan(a) for a in runtime.agents])
    try:
        session = bus.open_session(first.endpoint, first.args.mode or first.cfg.network.mode,
                                   first.cfg.security, first.name)
    except bus.BusError as e:
        first.log.error("%s", e)
        return 1
    runtime.session = session
    for agent in agents:
        agent.session = session
        agent.dispatch.wire = Wire(agent, session, runtime)
    try:
        if _each(agents, lambda a: a.dispatch.wire.declare()):
            # the liveliness history (who publishes what) in before the first tick: a stage
            # that ran a tick without knowing of a member would not have waited for it (nor
            # could it tell a namesake); done once no token came for a while: a new peer
            # session hears of the others' tokens as its links to them come up, one by one
            bus.await_history(lambda: [a.dispatch.membership.changes for a in agents],
                              lambda: any(a.stopping for a in agents))
        if not any(a.exit_code for a in agents) and _each(
                agents, lambda a: _start(a, colocated=[b for b in agents if b is not a])):
            _await_peers(agents)
            runtime.declare_episodes()
            runtime.begin()
            runtime.loop()
        agents = runtime.agents
        with runtime.lock:  # what is left waiting is let go
            if any(a.exit_code for a in agents):
                for agent in agents:
                    agent.orphaned |= not agent.exit_code
            _each(agents, _finish, all_of_them=True)
        return max(a.exit_code for a in agents)
    finally:
        for agent in runtime.agents:
            if agent.dispatch.journal is not None:
                agent.dispatch.journal.close()
        session.close()


def _start(agent: Agent, first: bool = True, colocated: Sequence[Agent] = ()) -> None:
    """From a session with the liveliness history in: join the lockstep, set up, open the
    journal (replaying it with --resume), make it ready, and say the agent is live (only
    once set up: a failed start is not a crash). The `first` start of a process's agent
    refuses a namesake live already, and joins unless it resumes (its journal has its
    members); a new episode's agent is live already (its wire's token stays)."""
    agent.dispatch.members()
    if first:
        _refuse_a_namesake(agent)
        if not agent.args.resume:
            _join(agent, colocated)
    agent.setup()
    agent.dispatch.open_journal(Path(agent.args.run_dir), agent.args.resume)
    if not agent.exit_code:
        agent.ready()
    if not agent.exit_code and first:
        agent.dispatch.wire.live()
        agent.log.info("%s live on %s (pid %d)", agent.name, agent.endpoint, os.getpid())


def _join(agent: Agent, colocated: Sequence[Agent]) -> None:
    """Take part in the lockstep (docs/protocol.md, Lockstep, 8): ask every agent of the
    other processes to wait for this one from a tick until it is agreed (`Joining`); then
    wait for those that answered, from their own joins, and introduce this agent and those
    of its process to each other (they start together). Fatal, with the ask taken back,
    when it cannot."""
    dispatch = agent.dispatch
    published = dispatch.published
    if not published and not dispatch.membership.waited:
        return
    here = {agent.name, *(a.name for a in colocated)}
    joining = Joining(agent.args.join_at, agent.cfg.arbiter.join_ahead_ticks)
    for _ in range(JOIN_ASKS):
        answers, complete = ask_join(
            agent.session, agent.arm, JoinAsk(agent=agent.name, from_tick=joining.tick,
                                              keys=published), JOIN_TIMEOUT_S)
        live = () if complete else dispatch.membership.agents  # else one may be slow
        if joining.heard(answers, live, here) or joining.hopeless:
            break
    if not joining.agreed:
        ask_join(agent.session, agent.arm,
                 JoinAsk(agent=agent.name, from_tick=-1, keys=published), JOIN_TIMEOUT_S)
        raise Fatal(joining.failure(agent.name, JOIN_ASKS))
    for name, answer in answers.items():
        dispatch.membership.join(name, answer.since, answer.keys)
    for peer in colocated:
        peer.dispatch.membership.join(agent.name, joining.tick, published)
        dispatch.membership.join(peer.name, peer.dispatch.joined_at, peer.dispatch.published)
    dispatch.join_at(joining.tick)
    agent.log.info("joins the lockstep at tick %d", joining.tick)


def _finish(agent: Agent) -> None:
    """On the way out: say the agent leaves the lockstep (unless it failed, or is to be
    resumed), and what it dropped, then its teardown."""
    if not agent.exit_code and not agent.orphaned:
        agent.dispatch.leave()
    if agent.dropped:
        agent.log.info("dropped %d payloads in all (%s)", sum(agent.dropped.values()),
                       ", ".join(f"{n} on {key}" for key, n in agent.dropped.most_common()))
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
    launched = agent.args.launched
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
