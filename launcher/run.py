"""`python launch.py`: a Zenoh router, every agent of a mode as a child process, one
episode or several, each with its summary (docs/protocol.md, Launch). The launcher is the
top floor: it plans the episodes (launcher.plan), supervises their agents
(launcher.supervise), hears the network (launcher.hearing) and sums each up
(launcher.summary)."""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence

import zenoh

from launcher.hearing import Hearing
from launcher.options import LaunchError, composition, parse_args, select, split_names
from launcher.plan import Episode, Plan
from launcher.roles import role
from launcher.summary import (
    EPISODES,
    EXIT_EPISODE_FAILED,
    Figures,
    closing_line,
    no_result,
    write_summary,
)
from launcher.supervise import POLL_S, Child, Supervisor
from tendril import bus, config, episodes, recording
from tendril.files import DiskError, disk_error, write_atomic
from tendril.messages import EpisodeResult
from tendril.process import holder
from tendril.remotes import Awaited, Remotes
from tendril.zygote import Zygote

COMPOSED = "composed"
"""The name of the process of the composed agents (--compose), and of its log file."""
LIVE_QUIET_S = 1.0
"""Before the name check of a launcher that joins another's router, the live agents'
tokens come in until none came for this long (a loaded machine's history comes late)."""
CALIBRATE_S = 60.0
"""--emulate: how long the calibration of the emulated servos may take."""
GONE_S = 10.0
"""Between episodes: how long the stopped agents' tokens may take to go."""
NETWORK = "network.mcap"
"""--record: the recording of the arm's network in the episode's folder."""


class Launcher:
    """One `python launch.py`: its flags checked before anything starts, then `run`."""

    def __init__(self, args: argparse.Namespace, zygote: Zygote | None = None) -> None:
        self.args = args
        self.emulate = args.emulate
        if self.emulate and args.mode != "hardware":
            raise LaunchError("--emulate is a dry run of the hardware configuration: use it "
                              "with --hardware (python launch.py --hardware --emulate)")
        if args.episodes < 0:
            raise LaunchError(f"--episodes {args.episodes}: give a count, or 0 to run episodes "
                              "until Ctrl-C")
        self.agents = select("emulate" if self.emulate else args.mode, args.only, args.without,
                             args.add, args.foxglove)
        self.names = set(self.agents)
        self.several = args.episodes != 1 and any(role(n).starts_episode for n in self.names)
        """Episodes one after another, each in its folder: a launcher that runs the arm or
        the simulator. One that only adds agents to another's network (--connect) keeps
        them running, until --episodes results (0: Ctrl-C)."""
        self.plan = Plan(args, self.several)
        self.root = self.plan.root
        base = self.plan.base
        self.arm = args.arm or base.network.arm
        self.secure = base.security.enabled
        if self.secure and (refused := sorted(n for n in self.agents if not role(n).secure)):
            raise LaunchError(f"{', '.join(refused)}: no identity of secure mode's access "
                              "control (docs/security.md); run it without --secure")
        self.listen = args.listen or ("tls" if self.secure else "tcp") + "/127.0.0.1:7447"
        self.endpoint = args.connect or _local(self.listen)
        lockstep = args.mode == "sim" and base.sim.lockstep
        self.clock_agent = next((n for n in self.agents if role(n).clock), None) \
            if lockstep else None
        self.last_agent = next((n for n in self.agents if role(n).starts_episode
                                and (lockstep or not role(n).clock)), None)
        """Started once every other agent is live (`Role.starts_episode`)."""
        self.composed = composition(args.compose, self.agents, self.last_agent, self.secure)
        self.wait_for = set(split_names(args.wait_for))
        self.awaited = Awaited(self.wait_for, args.stall)
        self.renewing = self.several and args.mode == "sim" and not self.secure
        """The simulator's episodes after the first are begun by the agents running already
        (tendril.episodes): no process is started anew. On the arm, and in secure mode
        (whose access control lets no one but an agent answer its queries), each episode's
        agents are started afresh."""
        self.console = True
        """False once the console is gone (a closed pipe: `| tee` stopped by Ctrl-C)."""
        self.print_lock = threading.Lock()
        """The children's pumps say their lines from threads of their own."""
        self.supervisor = Supervisor(args, self.say, zygote)
        self.figures = Figures(self.say)
        self.hearing: Hearing | None = None
        """What is heard of the network, once the launcher's session is open (`run`)."""
        self.outcomes: list[EpisodeResult] = []
        """The result of every episode run so far."""
        self._first_episode_number = self.plan.first_episode()
        self._begin(self.plan.episode(self._first_episode_number))

    def _begin(self, episode: Episode) -> None:
        """Everything of one episode: its agents as children (unless they run already and
        begin it themselves), and what is heard of it."""
        self.episode = episode
        self.out, self.cfg = episode.out, episode.cfg
        self.supervisor.run_dir = self.out
        self.supervisor.config_path = (self.out / "config.toml").resolve()
        if self.renewing and episode.number > self._first_episode_number:
            for child in self.supervisor.children:
                child.log_path = self.out / "logs" / f"{child.name}.log"
        else:
            self.supervisor.children = self._children()
        if self.hearing is not None:
            self.hearing.new_episode(self.cfg.arbiter.lockstep_window)
        self.lost: list[dict[str, object]] = []
        """The members dropped from the lockstep (--drop-lost): agent, and tick."""
        self.summarised = False

    def _children(self) -> list[Child]:
        """The agents' processes: one each, and one of the composed ones (--compose)."""
        common = ["--arm", self.arm, "--connect", self.endpoint]
        if self.args.log_level:
            common += ["--log-level", self.args.log_level]
        if self.args.drop:
            common += ["--drop", self.args.drop]
        own, env = {}, {}
        for name in self.agents:
            own[name] = role(name).flags(self.args)
            if self.emulate and (emulated := role(name).emulated) is not None:
                flags, env[name] = emulated(self.out)
                own[name] += flags
        children = [
            Child(name, module, [sys.executable, "-m", module, *common, *own[name]],
                  self.out / "logs" / f"{name}.log", env.get(name, {}))
            for name, module in self.agents.items() if name not in self.composed
        ]
        if self.composed:
            flags = [flag for name in self.composed for flag in own[name]]
            children.append(Child(
                COMPOSED, "tendril.compose",
                [sys.executable, "-m", "tendril.compose", *self.composed.values(), *common,
                 *flags],
                self.out / "logs" / f"{COMPOSED}.log", agents=tuple(self.composed)))
        return children

    def say(self, line: str) -> None:
        """A line on the console, while there is one: once its pipe is closed (`| tee`
        stopped by Ctrl-C) the launcher goes on without, its agents' logs still written."""
        with self.print_lock:
            if not self.console:
                return
            try:
                print(line, flush=True)
            except OSError:
                self.console = False
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())

    def run(self) -> int:
        """The router and the launcher's session, then the episodes one after another, each
        with its agents started and stopped; the exit code: 0, 1 (a launch error), or
        EXIT_EPISODE_FAILED when an episode could not be carried out."""
        self._check_root()
        self._write_folder()
        supervisor = self.supervisor
        supervisor.zygote = supervisor.zygote or Zygote()  # importing what agents import
        sec = self.cfg.security
        router = None if self.args.connect else bus.open_router(self.listen, sec, self.arm)
        # a peer, like the agents: it hears the episode's result over their direct links
        # also while the router is down (secure mode makes it a client of the router)
        session = self.session = bus.open_session(self.endpoint, "peer", sec)
        self.remotes = Remotes(session, self.arm, self.names)
        self.router = bus.RouterWatch(session)
        """Whether the router this launcher joined (--connect) is there."""
        where = (f"joined {self.args.connect}" if self.args.connect
                 else f"router on {self.listen}")
        how = f", secure as {sec.user} from {sec.dir}" if self.secure else ""
        self.say(f"tendril: {where}, arm {self.arm}{how}, run folder {self.root}")
        hearing = self.hearing = Hearing(session, self.arm, self.remotes, self.say,
                                         self.cfg.arbiter.lockstep_window)
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._on_stop_signal)
        code = 0
        try:
            if self.args.connect and not self.args.resume:  # a router of our own is new
                self._refuse_namesakes(session)
            while True:
                code = max(code, self._run_episode())
                number = self.episode.number + 1
                if supervisor.stopping.is_set() or not self.several \
                        or number == self.args.episodes:
                    return code
                if not self.renewing:
                    self._await_gone()
                supervisor.resuming = False
                self._begin(self.plan.episode(number))
                self._write_folder()
        except (LaunchError, DiskError) as e:
            self.say(f"tendril: {e}")
            return 1
        finally:
            supervisor.stop_all()
            self.figures.reap()
            supervisor.close()
            hearing.close()
            session.close()
            if router is not None:
                router.close()
            if self.several and self.outcomes:
                self.say(closing_line(self.outcomes, self.root))

    def _check_root(self) -> None:
        """The run folder may be used: a new or empty one, or the one of `--resume`."""
        if self.several and self.args.resume and self.episode.number >= self.args.episodes > 0:
            raise LaunchError(f"--resume: every one of the {self.args.episodes} episodes in "
                              f"{self.root} has its summary; nothing to resume")
        if self.args.resume and not (self.out / "config.toml").exists():
            if not self.episode.number:
                raise LaunchError(f"--resume: {self.out} holds no run to resume (no "
                                  f"config.toml); name the run folder of the episode with --out")
            self.supervisor.resuming = False  # the episode before was over: this one is new
        if self.root.exists() and any(self.root.iterdir()) and not self.args.resume:
            if not self.args.overwrite:
                raise LaunchError(f"the run folder {self.root} holds a previous run (its "
                                  f"knowledge base would carry over); pass another --out, or "
                                  f"--overwrite")
            try:
                shutil.rmtree(self.root)
            except OSError as e:
                raise disk_error(e, self.root, "empty the run folder") from None

    def _run_episode(self) -> int:
        """One episode, its folder written: its agents run, and with --record every message
        of theirs recorded (from before the first starts to after the last stopped)."""
        if self.several:
            self.say(f"tendril: episode {self.episode.number}: "
                     f"{self.plan.conditions_line(self.episode)} in {self.out}")
        recorder = recording.Recorder(self.session, self.arm, self.out / NETWORK, self.cfg,
                                      config_text=config.dump(self.cfg)) \
            if self.args.record else None
        try:
            if self.renewing and self.episode.number > self._first_episode_number:
                return self._run_renewed()
            return self._run_agents()
        finally:
            if recorder is not None:
                recorder.close()
                self.say(f"tendril: recorded {recorder.counts.total()} messages on "
                         f"{len(recorder.counts)} keys -> {recorder.path}")

    def _run_agents(self) -> int:
        """The episode's agents started (those started first, and the calibration, before
        the others; the last once the others are live), supervised until its result,
        stopped."""
        supervisor, stopping = self.supervisor, self.supervisor.stopping
        first = [c for c in supervisor.children if role(c.name).first]
        for child in first:
            supervisor.start(child)
            supervisor.await_live(child, self.hearing.live)
        if self.emulate and any(role(n).calibrated for n in self.names) \
                and not stopping.is_set():
            self._calibrate_emulated()
        for child in supervisor.children:
            if self.last_agent not in child.agents and child not in first \
                    and not stopping.is_set():
                supervisor.start(child)
        code = self._supervise()
        if not self.renewing:
            supervisor.stop_all()
        self._done_with_journals()
        return code

    def _run_renewed(self) -> int:
        """An episode the agents running already begin (tendril.episodes): every other
        agent (those of --wait-for too) first, then the last; supervised until its
        result."""
        others = sorted((self.names | self.wait_for) - {self.last_agent})
        text = config.dump(self.cfg)
        try:
            for names in (others, [self.last_agent] if self.last_agent else []):
                episodes.begin(self.session, self.arm, names, self.episode.number, text,
                               str(self.out.resolve()))
        except episodes.EpisodeError as e:
            raise LaunchError(f"episode {self.episode.number} could not begin: {e}") from None
        self.hearing.clock = (-1, time.monotonic())
        code = self._supervise()
        self._done_with_journals()
        return code

    def _done_with_journals(self) -> None:
        if self.summarised:  # the journals are for resuming: an episode over needs none
            shutil.rmtree(self.out / "journal", ignore_errors=True)

    def _write_folder(self) -> None:
        """The episode's folder, its logs/ and its config.toml, for its agents."""
        try:
            (self.out / "logs").mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise disk_error(e, self.out / "logs", "create") from None
        write_atomic(self.supervisor.config_path, config.dump(self.cfg))

    def _await_gone(self) -> None:
        """Between episodes: the stopped agents' tokens gone, so that the next episode's
        agents are not taken for live before they are."""
        end = time.monotonic() + GONE_S
        live = self.hearing.live
        while live & self.names and not self.supervisor.stopping.is_set():
            if time.monotonic() > end:
                raise LaunchError(f"agents {', '.join(sorted(live & self.names))} still "
                                  f"live {GONE_S:g} s after they were stopped; is another "
                                  f"launcher running them? (tendril agents)")
            time.sleep(POLL_S)

    def _on_stop_signal(self, *_: object) -> None:
        """Ctrl-C, SIGTERM or SIGHUP (the terminal closed): stop in order, the recording
        closed; a second one: kill the agents at once."""
        self.supervisor.forced = self.supervisor.stopping.is_set()
        self.supervisor.stopping.set()

    def _refuse_namesakes(self, session: zenoh.Session) -> None:
        """LaunchError when an agent of this launcher's is live on the arm already (a
        second launcher of the same arm), naming who holds each; once the liveliness
        history has come in."""
        bus.await_history(lambda: self.hearing.live_changes, quiet_s=LIVE_QUIET_S,
                          wait_s=3 * LIVE_QUIET_S)
        if taken := sorted(self.hearing.live & self.names):
            held = "; ".join(f"{n}: {holder(session, self.arm, n)}" for n in taken)
            raise LaunchError(f"arm {self.arm} already has these agents live: {held}. Stop "
                              f"them, or run this launcher for another arm (--arm), or only "
                              f"the other agents (--without {','.join(taken)})")

    def _calibrate_emulated(self) -> None:
        """--emulate: the calibration step a user runs once on the real arm, here on the
        twin's servos (at their rest), into the run folder's own calibration file."""
        argv = [sys.executable, "-m", "drivers.dynamixel", "--calibrate", "--config",
                str(self.supervisor.config_path)]
        command = " ".join(["python", *argv[1:]])
        step = Child("calibrate", "drivers.dynamixel", argv, self.out / "logs" / "calibrate.log")
        self.say(f"tendril: calibrating the emulated servos: {command}")
        code = self.supervisor.run_step(step, CALIBRATE_S)
        if code != 0:
            how = f"exit code {code}" if code is not None else f"no end in {CALIBRATE_S:g} s"
            raise LaunchError(f"the calibration of the emulated servos failed ({command}: "
                              f"{how}); its last lines:\n{step.last_lines()}")
        self.say(f"tendril: calibrated the emulated servos into "
                 f"{self.cfg.motors.calibration_file}")

    def _supervise(self) -> int:
        supervisor, hearing = self.supervisor, self.hearing
        deadline = time.monotonic() + self.args.timeout if self.args.timeout else None
        all_live_said = False
        while not supervisor.stopping.is_set():
            if supervisor.disk_failure is not None:
                raise supervisor.disk_failure
            now = time.monotonic()
            for child in supervisor.children:
                child.was_live |= set(child.agents) <= hearing.live
                if child.proc is None:
                    self._start_last_when_all_live(child)
                else:
                    supervisor.check(child, now)
            if not all_live_said and self.names <= hearing.live:
                all_live_said = True
                self.say(f"tendril: all {len(self.names)} agents live" if len(self.names) > 1
                         else f"tendril: {next(iter(self.names))} live")
            if len(hearing.results) >= (1 if self.several else self.args.episodes or math.inf):
                result = no_result(hearing.results[-1], hearing.estops, hearing.diverged_at)
                self._check_result(result)
                self._summarise(result)
                return EXIT_EPISODE_FAILED if result.failure else 0
            if deadline is not None and now > deadline:
                raise LaunchError(f"no episode result within {self.args.timeout:g} s; "
                                  f"see the agents' logs in {self.out / 'logs'}")
            self._check_stall(now)
            self._check_router(now)
            time.sleep(POLL_S)
        self.say("tendril: stopping")
        return 0

    def _start_last_when_all_live(self, last: Child) -> None:
        """The agent that starts the episode starts once every other agent (and every one
        of --wait-for) is live, so that its first tick or reading finds the whole network
        listening."""
        live = self.hearing.live
        others = {a for c in self.supervisor.children if c is not last
                  for a in c.agents} | self.wait_for
        if others <= live:
            self.supervisor.start(last)
            self.hearing.clock = (-1, time.monotonic())
            return
        now = time.monotonic()
        if line := self.awaited.line(live, now):
            self.say(line)
        if self.awaited.outlasted(now):
            raise LaunchError(
                f"tick 0 waited {self.args.stall:g} s (--stall) for "
                f"{', '.join(self.awaited.missing(live))} (--wait-for), never live: check "
                f"each name (`tendril agents --connect {self.endpoint}` lists the live ones) "
                f"and that its launcher runs with --connect {self.endpoint}")

    def _check_stall(self, now: float) -> None:
        """A lockstep that stopped ticking is an error naming what its stages wait for."""
        hearing = self.hearing
        clock = next((c for c in self.supervisor.children if self.clock_agent in c.agents),
                     None)
        tick, since = hearing.clock
        if clock is None or clock.proc is None or now - since < self.args.stall:
            return
        lost = self.remotes.lost(hearing.live, hearing.waiting.values())
        if lost and self.args.drop_lost:
            for name in lost:
                took = self.remotes.drop(name)
                self.lost.append({"agent": name, "tick": tick})
                self.say(f"tendril: {name} dropped from the lockstep at tick {tick} "
                         f"(--drop-lost), gone without a word; let go by "
                         f"{', '.join(took) or 'no stage'}")
            hearing.clock, hearing.waiting = (tick, now), {}
            return
        waits = "; ".join(f"{agent}: {msg}" for agent, msg in sorted(hearing.waiting.items()))
        resume = "".join(f"; {self.remotes.how_to_resume(name)}" for name in lost)
        raise LaunchError(f"the lockstep stalled: no tick for {self.args.stall:g} s after tick "
                          f"{tick}; " + (waits or "no stage said what it waits for") + resume +
                          f". See the agents' logs in {self.out / 'logs'}")

    def _check_router(self, now: float) -> None:
        """A launcher that joined another's router (--connect) says when it is gone, and
        gives up when it is not back within --stall seconds (its launcher may come back,
        resumed, meanwhile)."""
        if not self.args.connect:
            return
        change = self.router.look(now)
        if change == self.router.BACK:
            self.say(f"tendril: the router at {self.args.connect} is back")
        elif change == self.router.GONE:
            self.say(f"tendril: the router at {self.args.connect} is gone; waiting "
                     f"{self.args.stall:g} s for it to come back (its launcher resumed)")
        elif self.router.gone_at is not None and now - self.router.gone_at > self.args.stall:
            raise LaunchError(f"the router at {self.args.connect} has been gone for "
                              f"{self.args.stall:g} s: is the arm's launcher still running "
                              f"there? Start this one again once it is")

    def _check_result(self, result: EpisodeResult) -> None:
        """A lockstep episode that ran no tick has no result to report."""
        if self.clock_agent is not None and result.ticks <= 0:
            raise LaunchError(f"the episode ended after {result.ticks} lockstep ticks: no "
                              f"valid result ({result.strategy}); see the agents' logs in "
                              f"{self.out / 'logs'}")

    def _summarise(self, result: EpisodeResult) -> None:
        """The episode's summary and figure (launcher.summary), and its line."""
        hearing = self.hearing
        extra = {"lost_members": self.lost, "estops": hearing.estops,
                 "replay_diverged_at": hearing.diverged_at}
        path = write_summary(self.out, result, self.plan.conditions(self.episode, self.arm),
                             extra, self.root / EPISODES if self.several else None)
        self.summarised = True
        self.outcomes.append(result)
        if not self.args.no_figure:
            self.figures.draw(self.out, self.arm)
        which = f"episode {self.episode.number}" if self.several else "episode"
        done = "FAILED:" if result.failure else "done:"
        self.say(f"tendril: {which} {done} {result.describe().removeprefix('FAILED: ')} -> "
                 f"{path}")


def _local(listen: str) -> str:
    """The endpoint local children connect to, for a router listening on `listen`."""
    return listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


def main(argv: Sequence[str] | None = None, zygote: Zygote | None = None) -> int:
    """The launcher's command; `zygote`, one started already (launch.py starts it before it
    imports the launcher), else the launcher starts its own."""
    try:
        args = parse_args(argv)
        return Launcher(args, zygote).run()
    except (LaunchError, DiskError, config.ConfigError, bus.BusError) as e:
        print(f"tendril: {e}", file=sys.stderr)
        return 1
    finally:
        if zygote is not None:
            zygote.close()
