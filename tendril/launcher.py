"""`python launch.py`: a Zenoh router, every agent of a mode as a child process,
supervision, one episode, a summary (docs/protocol.md, Launch).

Children run in their own process group, so Ctrl-C reaches only the launcher,
which then stops them in order: SIGTERM, then SIGKILL after the grace period.
They also get SIGTERM from the kernel if the launcher itself dies, so no agent
is left orphaned.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh

from sim.i2c_link import SOCKET_ENV
from sim.recorded_world import DIVERGED
from sim.scenarios import ScenarioError, load_scenario
from sim.twin import SOCKET, TTY
from sim.world import placed_targets, placement_of
from tendril import bus, config, episodes, keys, recording, software
from tendril.agent import EXIT_FATAL, LAUNCHED_ENV, holder
from tendril.files import DiskError, disk_error, write_atomic
from tendril.launch_options import (
    NOT_SECURE,
    LaunchError,
    composition,
    is_int,
    parse_args,
    select,
    settings_of,
    split_names,
)
from tendril.messages import Clock, EpisodeResult, Estop, Log, as_dict, decode
from tendril.remotes import Awaited, Remotes
from tendril.zygote import FORKED, Zygote, die_with_parent

COMPOSED = "composed"
"""The name of the process of the composed agents (--compose), and of its log file."""
POLL_S = 0.05
LIVE_QUIET_S = 1.0
"""Before the name check of a launcher that joins another's router, the live agents'
tokens come in until none came for this long (a loaded machine's history comes late)."""
TAIL_LINES = 20
TWIN_START_S = 60.0
"""--emulate: how long the digital twin may take to come live."""
CALIBRATE_S = 60.0
"""--emulate: how long the calibration of the emulated servos may take."""
EXIT_EPISODE_FAILED = 3
"""The exit code when an episode could not be carried out (its summary says why)."""
GONE_S = 10.0
"""Between episodes: how long the stopped agents' tokens may take to go."""
NETWORK = "network.mcap"
"""--record: the recording of the arm's network in the episode's folder."""
EPISODES = "episodes.jsonl"
"""In the run folder of several episodes, each one's summary as a line of JSON."""
DIVERGED_AT = re.compile(rf"{DIVERGED} at tick (\d+):")
"""The simulator's warning that a replay's goals left the recording's, and where."""


@dataclass
class Child:
    """One supervised agent process."""

    name: str
    module: str
    argv: list[str]
    log_path: Path
    env: dict[str, str] = field(default_factory=dict)
    """Variables added to the launcher's environment for this agent."""
    agents: tuple[str, ...] = ()
    """The agents it runs: its own name, or those composed into it (tendril.compose)."""
    proc: subprocess.Popen | None = None
    pump: threading.Thread | None = None
    starts: int = 0
    restarts: collections.deque = field(default_factory=collections.deque)
    restart_at: float | None = None
    was_live: bool = False
    tail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=TAIL_LINES))

    def __post_init__(self) -> None:
        self.agents = self.agents or (self.name,)


@dataclass(frozen=True)
class Replay:
    """--replay: the recording, and the config recorded with it (None: not recorded)."""

    path: Path
    cfg: config.Config | None


@dataclass(frozen=True)
class Episode:
    """One episode of a launcher's run: its number from 0, its folder, its config."""

    number: int
    out: Path
    cfg: config.Config


class Launcher:
    def __init__(self, args: argparse.Namespace, zygote: Zygote | None = None) -> None:
        self.args = args
        self.zygote = zygote
        """Forks the agents' processes (tendril.zygote); None: each starts on its own."""
        self.emulate = args.emulate
        if self.emulate and args.mode != "hardware":
            raise LaunchError("--emulate is a dry run of the hardware configuration: use it "
                              "with --hardware (python launch.py --hardware --emulate)")
        if args.episodes < 0:
            raise LaunchError(f"--episodes {args.episodes}: give a count, or 0 to run episodes "
                              "until Ctrl-C")
        run_id = time.strftime("%Y%m%d-%H%M%S") + f"-{args.mode}"
        self.root = Path(args.out or Path("runs") / run_id)
        """The run folder; with several episodes each has its folder in it (`episode`)."""
        self.agents = select("emulate" if self.emulate else args.mode, args.only, args.without,
                             args.add, args.foxglove)
        self.names = set(self.agents)
        self.several = args.episodes != 1 and bool({"sim", "proximity"} & self.names)
        """Episodes one after another, each in its folder: a launcher that runs the arm or
        the simulator. One that only adds agents to another's network (--connect) keeps
        them running, until --episodes results (0: Ctrl-C)."""
        self.replay = self._replay()
        self.settings = settings_of(args)
        if self.replay is not None:
            self.settings["sim.replay"] = str(self.replay.path)
        base = config.override(self._config(), self.settings)
        self.placements, index = self._scenario(base)
        if index is not None:  # --placement by name: the index the agents' configs take
            self.settings["sim.placement"] = index
        self.arm = args.arm or base.network.arm
        self.secure = base.security.enabled
        if self.secure and (refused := sorted(set(NOT_SECURE) & set(self.agents))):
            raise LaunchError(f"{', '.join(refused)}: no identity of secure mode's access "
                              "control (docs/security.md); run it without --secure")
        self.listen = args.listen or ("tls" if self.secure else "tcp") + "/127.0.0.1:7447"
        self.endpoint = args.connect or _local(self.listen)
        lockstep_sim = args.mode == "sim" and base.sim.lockstep
        self.clock_agent = "sim" if lockstep_sim and "sim" in self.agents else None
        self.last_agent = "proximity" if "proximity" in self.agents else self.clock_agent
        """Started once every other agent is live: the lockstep's clock, or on the arm the
        proximity driver, whose first reading starts the exploration (an agent not yet live
        would miss its `phase`, a driver not yet live its first goals)."""
        self.composed = composition(args.compose, self.agents, self.last_agent, self.secure)
        self.wait_for = set(split_names(args.wait_for))
        self.awaited = Awaited(self.wait_for, args.stall)
        self.renewing = self.several and args.mode == "sim" and not self.secure
        """The simulator's episodes after the first are begun by the agents running already
        (tendril.episodes): no process is started anew. On the arm, and in secure mode
        (whose access control lets no one but an agent answer its queries), each episode's
        agents are started afresh."""
        self.live: set[str] = set()
        self.live_changes = 0
        self.stopping = threading.Event()
        self.forced = False
        """A second Ctrl-C (or SIGTERM): the agents are killed at once, no grace."""
        self.print_lock = threading.Lock()
        self.console = True
        """False once the console is gone (a closed pipe: `| tee` stopped by Ctrl-C)."""
        self.outcomes: list[EpisodeResult] = []
        """The result of every episode run so far."""
        self.drawings: list[subprocess.Popen] = []
        """The processes drawing episodes' figures (`_draw`)."""
        self.resuming = args.resume
        """Only the first episode this launcher runs is resumed."""
        self._first_episode_number = self._first_episode() if args.resume else 0
        self._begin(self._episode(self._first_episode_number))

    def _first_episode(self) -> int:
        """--resume of several episodes: the first whose folder holds no summary yet."""
        if not self.several:
            return 0
        return next(n for n in itertools.count()
                    if not (self._episode(n).out / "summary.json").exists())

    def _replay(self) -> Replay | None:
        """--replay: the recording and the config it holds, once both are known good."""
        if self.args.replay is None:
            return None
        if self.args.mode != "sim":
            raise LaunchError("--replay plays a recording back in the simulator's place: use "
                              "it with --sim")
        if self.several:
            raise LaunchError("--replay plays back one recorded episode: leave --episodes out")
        path = Path(self.args.replay).resolve()
        try:
            text = recording.config_text(path)
            cfg = config.loads(text, f"{path} (its {recording.CONFIG})") if text else None
        except recording.RecordingError as e:
            raise LaunchError(str(e)) from None
        if cfg is None and self.args.config is None:
            raise LaunchError(f"--replay: {path} holds no config (not recorded by a launcher); "
                              f"give the run's config with --config")
        return Replay(path, cfg)

    def _config(self) -> config.Config:
        """The config the settings go over: --config, else a replayed recording's, else the
        paper's defaults."""
        if self.args.config is None and self.replay is not None:
            return self.replay.cfg
        return config.load(self.args.config)

    def _scenario(self, base: config.Config) -> tuple[int, int | None]:
        """How many placements the episode's scenario has (0 on the real arm), and the
        index of the placement `--placement` names (None if it gave none, or an index);
        LaunchError, before any agent starts, for a scenario or placement not there."""
        if self.args.mode != "sim" and not self.emulate:
            return 0, None
        try:
            scenario = load_scenario(base.sim.scenario)
            if isinstance(name := self.args.placement, str) and not is_int(name):
                return len(scenario.placements), scenario.placements.index(
                    scenario.placement(name))
            placement_of(base)
        except ScenarioError as e:
            raise LaunchError(str(e)) from None
        return len(scenario.placements), None

    def _episode(self, number: int) -> Episode:
        """Episode `number`'s folder and config: the run folder for a run of one episode,
        else `episode-NNN` in it, whose placement or seed follows sim.vary."""
        out = self.root / f"episode-{number:03d}" if self.several else self.root
        settings = dict(self.settings)
        if self.emulate:  # the twin's devices, and a calibration of their own
            settings |= {"motors.port": str((out / TTY).resolve()),
                         "motors.calibration_file": str((out / "servos.toml").resolve())}
        cfg = config.override(self._config(), settings)
        if number and self.placements:
            sim = cfg.sim
            if sim.vary == "placement":
                turn = sim.placement + number
                varied = {"sim.placement": turn % self.placements,
                          "sim.seed": sim.seed + turn // self.placements}
            else:
                varied = {"sim.seed": sim.seed + number}
            cfg = config.override(cfg, varied)
        return Episode(number, out, cfg)

    def _begin(self, episode: Episode) -> None:
        """Everything of one episode: its agents as children (unless they run already and
        begin it themselves), and what is heard of it."""
        self.episode = episode
        self.out, self.cfg = episode.out, episode.cfg
        self.config_path = (self.out / "config.toml").resolve()
        if self.renewing and episode.number > self._first_episode_number:
            for child in self.children:
                child.log_path = self.out / "logs" / f"{child.name}.log"
        else:
            self.children = self._children()
        self.results: list[EpisodeResult] = []
        self.clock = (-1, time.monotonic())
        """The newest lockstep tick, and when it came."""
        self.diverged_at: int | None = None
        """--replay: the first tick whose goal was not the recording's, as the simulator
        said."""
        self.waiting: dict[str, str] = {}
        """Per agent, its newest warning that a tick waits for something."""
        self.lost: list[dict[str, object]] = []
        """The members dropped from the lockstep (--drop-lost): agent, and tick."""
        self.estops: list[dict[str, object]] = []
        """The estops engaged during the episode: reason, and the newest tick then."""
        self.summarised = False
        self.disk_failure: DiskError | None = None
        """The first agent log that could not be written: it ends the run (`_supervise`)."""

    def _children(self) -> list[Child]:
        """The agents' processes: one each, and one of the composed ones (--compose). Each
        is started with the current episode's folder and config (`_start`)."""
        common = ["--arm", self.arm, "--connect", self.endpoint]
        if self.args.log_level:
            common += ["--log-level", self.args.log_level]
        if self.args.drop:
            common += ["--drop", self.args.drop]
        bridge = []  # flags for the Rerun bridge only
        if self.args.rerun:
            bridge += ["--rerun", self.args.rerun]
        if self.args.rerun_url:
            bridge += ["--rerun-url", self.args.rerun_url]
        if self.args.rerun_web_port:
            bridge += ["--web-port", str(self.args.rerun_web_port)]
        own = {"rerun_bridge": bridge,  # flags for one agent only
               "foxglove_bridge": ["--port", str(self.args.foxglove_port)]
               if self.args.foxglove_port else []}
        env = {}
        if self.emulate:
            own["proximity"] = ["--bus-factory", "sim.i2c_link:connect"]
            env["proximity"] = {SOCKET_ENV: str(self.out / SOCKET)}
        children = [
            Child(name, module, [sys.executable, "-m", module, *common, *own.get(name, [])],
                  self.out / "logs" / f"{name}.log", env.get(name, {}))
            for name, module in self.agents.items() if name not in self.composed
        ]
        if self.composed:
            flags = [flag for name in self.composed for flag in own.get(name, [])]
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
        self.zygote = self.zygote or Zygote()  # importing meanwhile what agents import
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
        watchers = [
            session.liveliness().declare_subscriber(
                f"{keys.prefix(self.arm)}/{keys.AGENTS_ANY}", self._on_liveliness, history=True),
            session.declare_subscriber(keys.EPISODE_RESULT.on(self.arm), self._on_result),
            session.declare_subscriber(keys.ESTOP.on(self.arm), self._on_estop),
            session.declare_subscriber(keys.CLOCK.on(self.arm), self._on_clock),
            session.declare_subscriber(keys.LOG_ANY.on(self.arm), self._on_log),
        ]
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._on_stop_signal)
        code = 0
        try:
            if self.args.connect and not self.args.resume:  # a router of our own is new
                self._refuse_namesakes(session)
            while True:
                code = max(code, self._run_episode())
                number = self.episode.number + 1
                if self.stopping.is_set() or not self.several or number == self.args.episodes:
                    return code
                if not self.renewing:
                    self._await_gone()
                self.resuming = False
                self._begin(self._episode(number))
                self._write_folder()
        except (LaunchError, DiskError) as e:
            self.say(f"tendril: {e}")
            return 1
        finally:
            self._stop_all()
            self._drawn()
            if self.zygote is not None:
                self.zygote.close()
                self.zygote = None
            for w in watchers:
                w.undeclare()
            session.close()
            if router is not None:
                router.close()
            if self.several and self.outcomes:
                reached = sum(r.reached for r in self.outcomes)
                failed = sum(bool(r.failure) for r in self.outcomes)
                n = len(self.outcomes)
                self.say(f"tendril: {n} episode{'s' * (n != 1)}, reached {reached}, failed "
                         f"{failed} -> {self.root / EPISODES}")

    def _check_root(self) -> None:
        """The run folder may be used: a new or empty one, or the one of `--resume`."""
        if self.several and self.args.resume and self.episode.number >= self.args.episodes > 0:
            raise LaunchError(f"--resume: every one of the {self.args.episodes} episodes in "
                              f"{self.root} has its summary; nothing to resume")
        if self.args.resume and not (self.out / "config.toml").exists():
            if not self.episode.number:
                raise LaunchError(f"--resume: {self.out} holds no run to resume (no "
                                  f"config.toml); name the run folder of the episode with --out")
            self.resuming = False  # the episode before was over: this one starts afresh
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
            self.say(f"tendril: episode {self.episode.number}: {self._conditions_line()} in "
                     f"{self.out}")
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
        """The episode's agents started (the twin and the calibration first in a dry run,
        the last agent once the others are live), supervised until its result, stopped."""
        first = [c for c in self.children if c.name == "twin"] if self.emulate else []
        for child in first:
            self._start(child)
            self._await_live(child)
        if self.emulate and "dynamixel" in self.names and not self.stopping.is_set():
            self._calibrate_emulated()
        for child in self.children:
            if self.last_agent not in child.agents and child not in first \
                    and not self.stopping.is_set():
                self._start(child)
        code = self._supervise()
        if not self.renewing:
            self._stop_all()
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
        self.clock = (-1, time.monotonic())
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
        write_atomic(self.config_path, config.dump(self.cfg))

    def _await_gone(self) -> None:
        """Between episodes: the stopped agents' tokens gone, so that the next episode's
        agents are not taken for live before they are."""
        end = time.monotonic() + GONE_S
        while self.live & self.names and not self.stopping.is_set():
            if time.monotonic() > end:
                raise LaunchError(f"agents {', '.join(sorted(self.live & self.names))} still "
                                  f"live {GONE_S:g} s after they were stopped; is another "
                                  f"launcher running them? (tendril agents)")
            time.sleep(POLL_S)

    def _on_stop_signal(self, *_: object) -> None:
        """Ctrl-C, SIGTERM or SIGHUP (the terminal closed): stop in order, the recording
        closed; a second one: kill the agents at once."""
        self.forced = self.stopping.is_set()
        self.stopping.set()

    def _refuse_namesakes(self, session: zenoh.Session) -> None:
        """LaunchError when an agent of this launcher's is live on the arm already (a
        second launcher of the same arm), naming who holds each; once the liveliness
        history has come in."""
        bus.await_history(lambda: self.live_changes, quiet_s=LIVE_QUIET_S,
                          wait_s=3 * LIVE_QUIET_S)
        if taken := sorted(self.live & self.names):
            held = "; ".join(f"{n}: {holder(session, self.arm, n)}" for n in taken)
            raise LaunchError(f"arm {self.arm} already has these agents live: {held}. Stop "
                              f"them, or run this launcher for another arm (--arm), or only "
                              f"the other agents (--without {','.join(taken)})")

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        name = keys.agent_in(str(sample.key_expr))
        self.live_changes += 1
        if sample.kind == zenoh.SampleKind.PUT:
            self.live.add(name)
            self.remotes.live(name)
        else:
            self.live.discard(name)

    def _on_clock(self, sample: zenoh.Sample) -> None:
        """The newest tick, for the stall check; a tick beyond the lockstep window of the
        newest is a stranger's (docs/protocol.md, Lockstep, 9), not the simulator's."""
        with contextlib.suppress(ValueError):
            tick = decode(Clock, sample.payload.to_bytes()).tick
            if self.clock[0] < tick <= max(self.clock[0], 0) + self.cfg.arbiter.lockstep_window:
                self.clock = (tick, time.monotonic())

    def _on_log(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            log = decode(Log, sample.payload.to_bytes())
            if log.level == "WARNING" and ": waiting " in log.msg:
                self.waiting[str(sample.key_expr).rsplit("/", 1)[-1]] = log.msg
            elif log.level == "WARNING" and (diverged := DIVERGED_AT.match(log.msg)):
                self.diverged_at = int(diverged[1])

    def _on_result(self, sample: zenoh.Sample) -> None:
        try:
            self.results.append(decode(EpisodeResult, sample.payload.to_bytes()))
        except ValueError as e:
            self.say(f"tendril: ignored a malformed episode/result: {e}")

    def _on_estop(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            estop = decode(Estop, sample.payload.to_bytes())
            if not estop.clear:
                self.estops.append({"reason": estop.reason, "tick": self.clock[0]})

    def _start(self, child: Child) -> None:
        child.starts += 1
        child.was_live = False
        resume = ["--resume"] if child.starts > 1 or self.resuming else []
        restarts = ["--restarts", str(child.starts - 1)] if child.starts > 1 else []
        episode = ["--run-dir", str(self.out), "--config", str(self.config_path)]
        argv = [*child.argv, *episode, *resume, *restarts]
        env = {LAUNCHED_ENV: "1", **child.env}
        child.proc = None
        if self.zygote is not None and child.module in FORKED:
            try:
                child.proc = self.zygote.spawn(child.module, argv[3:], env, Path.cwd())
            except RuntimeError as e:
                self.say(f"tendril: {e}; starting {child.name} as a process of its own")
                self.zygote = None
        if child.proc is None:
            child.proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=die_with_parent,
                text=True, bufsize=1, env={**os.environ, **env})
        child.pump = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.pump.start()
        again = f" (restart {child.starts - 1})" if child.starts > 1 else ""
        holds = f" ({', '.join(child.agents)})" if child.agents != (child.name,) else ""
        self.say(f"tendril: started {child.name}{holds}{again}, pid {child.proc.pid}")

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        """Copy a child's output lines to its log file and, prefixed, to the console. A log
        file that cannot be written (a full or read-only disk) is given up and the failure
        kept in `disk_failure` for `_supervise` to end the run; the output is still read to
        its end, since a child whose output is not read blocks."""
        width = max(len(c.name) for c in self.children)
        log, path = None, child.log_path
        try:
            log = path.open("a")
        except OSError as e:
            self._log_failed(e, child)
        for line in proc.stdout:
            line = line.rstrip("\n")
            child.tail.append(line)
            if child.log_path != path and log is not None:  # a new episode's folder
                log.close()
                log, path = None, child.log_path
                try:
                    log = path.open("a")
                except OSError as e:
                    self._log_failed(e, child)
            if log is not None:
                try:
                    log.write(line + "\n")
                    log.flush()
                except OSError as e:
                    self._log_failed(e, child)
                    with contextlib.suppress(OSError):  # close flushes what could not be
                        log.close()
                    log = None
            if not self.args.quiet:
                self.say(f"[{child.name:>{width}}] {line}")
        if log is not None:
            log.close()

    def _log_failed(self, e: OSError, child: Child) -> None:
        """Keep the first log file that could not be written, to end the run with."""
        if self.disk_failure is None:
            self.disk_failure = disk_error(e, child.log_path, "write")

    def _await_live(self, child: Child) -> None:
        """--emulate: wait until the twin is live (its devices open), before the calibration
        and the drivers that open them."""
        end = time.monotonic() + TWIN_START_S
        while child.name not in self.live and not self.stopping.is_set():
            if (code := child.proc.poll()) is not None:
                child.pump.join(1.0)
                tail = "\n".join(f"    {line}" for line in child.tail)
                raise LaunchError(f"agent {child.name} ({child.module}) could not start "
                                  f"(exit code {code}); its last lines:\n{tail}")
            if time.monotonic() > end:
                raise LaunchError(f"agent {child.name} ({child.module}) did not come live "
                                  f"within {TWIN_START_S:g} s; see {child.log_path}")
            time.sleep(POLL_S)

    def _calibrate_emulated(self) -> None:
        """--emulate: the calibration step a user runs once on the real arm, here on the
        twin's servos (at their rest), into the run folder's own calibration file."""
        argv = [sys.executable, "-m", "drivers.dynamixel", "--calibrate", "--config",
                str(self.config_path)]
        command = " ".join(["python", *argv[1:]])
        step = Child("calibrate", "drivers.dynamixel", argv, self.out / "logs" / "calibrate.log")
        self.say(f"tendril: calibrating the emulated servos: {command}")
        self._start(step)
        try:
            code = step.proc.wait(CALIBRATE_S)
        except subprocess.TimeoutExpired:
            _signal(step.proc, signal.SIGKILL)
            step.proc.wait()
            code = None
        step.pump.join(1.0)
        if code != 0:
            tail = "\n".join(f"    {line}" for line in step.tail)
            how = f"exit code {code}" if code is not None else f"no end in {CALIBRATE_S:g} s"
            raise LaunchError(f"the calibration of the emulated servos failed ({command}: "
                              f"{how}); its last lines:\n{tail}")
        self.say(f"tendril: calibrated the emulated servos into "
                 f"{self.cfg.motors.calibration_file}")

    def _supervise(self) -> int:
        deadline = time.monotonic() + self.args.timeout if self.args.timeout else None
        all_live_said = False
        while not self.stopping.is_set():
            if self.disk_failure is not None:
                raise self.disk_failure
            now = time.monotonic()
            for child in self.children:
                child.was_live |= set(child.agents) <= self.live
                if child.proc is None:
                    self._start_last_when_all_live(child)
                else:
                    self._check(child, now)
            if not all_live_said and self.names <= self.live:
                all_live_said = True
                self.say(f"tendril: all {len(self.names)} agents live" if len(self.names) > 1
                         else f"tendril: {next(iter(self.names))} live")
            if len(self.results) >= (1 if self.several else self.args.episodes or math.inf):
                result = self._no_result(self.results[-1])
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
        """In lockstep the simulator starts last, once every other agent (and every one of
        --wait-for) is live, so that tick 0 finds the whole network listening; in a dry run
        on the arm the proximity driver, so that its first reading does."""
        others = {a for c in self.children if c is not last for a in c.agents} | self.wait_for
        if others <= self.live:
            self._start(last)
            self.clock = (-1, time.monotonic())
            return
        now = time.monotonic()
        if line := self.awaited.line(self.live, now):
            self.say(line)
        if self.awaited.outlasted(now):
            raise LaunchError(
                f"tick 0 waited {self.args.stall:g} s (--stall) for "
                f"{', '.join(self.awaited.missing(self.live))} (--wait-for), never live: check "
                f"each name (`tendril agents --connect {self.endpoint}` lists the live ones) "
                f"and that its launcher runs with --connect {self.endpoint}")

    def _check_stall(self, now: float) -> None:
        """A lockstep that stopped ticking is an error naming what its stages wait for."""
        clock = next((c for c in self.children if self.clock_agent in c.agents), None)
        tick, since = self.clock
        if clock is None or clock.proc is None or now - since < self.args.stall:
            return
        lost = self.remotes.lost(self.live, self.waiting.values())
        if lost and self.args.drop_lost:
            for name in lost:
                took = self.remotes.drop(name)
                self.lost.append({"agent": name, "tick": tick})
                self.say(f"tendril: {name} dropped from the lockstep at tick {tick} "
                         f"(--drop-lost), gone without a word; let go by "
                         f"{', '.join(took) or 'no stage'}")
            self.clock, self.waiting = (tick, now), {}
            return
        waits = "; ".join(f"{agent}: {msg}" for agent, msg in sorted(self.waiting.items()))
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

    def _check(self, child: Child, now: float) -> None:
        if child.restart_at is not None:
            if now >= child.restart_at:
                child.restart_at = None
                self._start(child)
            return
        code = child.proc.poll()
        if code is None or self.stopping.is_set():
            return
        if code == 0:
            self.say(f"tendril: {child.name} finished")
            child.restart_at = float("inf")
            return
        time.sleep(POLL_S)  # let the pump take the last lines
        tail = "\n".join(f"    {line}" for line in child.tail)
        if code == EXIT_FATAL:
            raise LaunchError(f"agent {child.name} ({child.module}) stopped with exit code "
                              f"{code}: a restart cannot help; its last lines:\n{tail}")
        if not child.was_live and child.starts == 1:
            raise LaunchError(f"agent {child.name} ({child.module}) could not start "
                              f"(exit code {code}); its last lines:\n{tail}")
        while child.restarts and now - child.restarts[0] > self.args.restart_window:
            child.restarts.popleft()
        if len(child.restarts) >= self.args.max_restarts:
            raise LaunchError(f"agent {child.name} died {len(child.restarts) + 1} times within "
                              f"{self.args.restart_window:g} s; giving up. Its last lines:\n{tail}")
        child.restarts.append(now)
        backoff = 0.1 * 2 ** (len(child.restarts) - 1)
        self.say(f"tendril: {child.name} exited with code {code}; restarting in {backoff:.1f} s")
        child.restart_at = now + backoff

    def _no_result(self, result: EpisodeResult) -> EpisodeResult:
        """An episode an estop stopped, or a replay whose goals left the recording's (its
        truth, and so its final distance, is the recording's), is no result about
        reaching: failed, saying so."""
        if result.failure:
            return result
        if self.estops:
            first = self.estops[0]
            return msgspec.structs.replace(
                result, failure=f"estopped at tick {first['tick']}: {first['reason']}")
        if self.diverged_at is not None:
            return msgspec.structs.replace(
                result, failure=f"replay diverged at tick {self.diverged_at}: the goals from "
                                "there are not the recording's, whose truth the result is")
        return result

    def _summarise(self, result: EpisodeResult) -> None:
        """summary.json in the episode's folder: the result and what it was a result of;
        with several episodes also a line of the run folder's episodes.jsonl."""
        summary = {**as_dict(result), **self._conditions()}
        if self.lost:
            summary["lost_members"] = self.lost
        if self.estops:
            summary["estops"] = self.estops
        if self.diverged_at is not None:
            summary["replay_diverged_at"] = self.diverged_at
        summary["software"] = software.versions()
        write_atomic(self.out / "summary.json", json.dumps(summary, indent=2) + "\n")
        if self.several:
            try:
                with (self.root / EPISODES).open("a") as lines:
                    lines.write(json.dumps(summary) + "\n")
            except OSError as e:
                raise disk_error(e, self.root / EPISODES, "write") from None
        self.summarised = True
        self.outcomes.append(result)
        if not self.args.no_figure:
            self._draw()
        which = f"episode {self.episode.number}" if self.several else "episode"
        done = "FAILED:" if result.failure else "done:"
        self.say(f"tendril: {which} {done} {result.describe().removeprefix('FAILED: ')} -> "
                 f"{self.out / 'summary.json'}")

    def _draw(self) -> None:
        """episode.png beside the summary, drawn by a process of its own (tendril.figure)
        while the run goes on; those drawn already are reaped (`_drawn`)."""
        self._drawn(wait=False)
        self.drawings.append(subprocess.Popen(
            [sys.executable, "-m", "tendril.figure", str(self.out), "--arm", self.arm],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))

    def _drawn(self, wait: bool = True) -> None:
        """The figures' processes ended (`wait`: all of them, else those done); one that
        could not draw its figure is said, and the run goes on."""
        for proc in [p for p in self.drawings if wait or p.poll() is not None]:
            _, said = proc.communicate()
            if proc.returncode != 0:
                self.say(f"tendril: {said.strip() or f'no figure: exit code {proc.returncode}'}")
            self.drawings.remove(proc)

    def _conditions(self) -> dict[str, object]:
        """What an episode's result is a result of, for its summary."""
        cfg = self.cfg
        backend = ("emulated hardware" if self.emulate else "hardware"
                   if self.args.mode == "hardware" else "replay" if self.replay is not None
                   else cfg.sim.physics)
        conditions: dict[str, object] = {
            "episode": self.episode.number, "mode": self.args.mode, "backend": backend,
            "lockstep": self.args.mode == "sim" and cfg.sim.lockstep, "arm": self.arm}
        if self.replay is not None:  # the truth, and so final_distance_mm, is the recording's
            conditions["replay"] = str(self.replay.path)
        if self.placements:
            placement = placement_of(cfg)
            conditions |= {"scenario": cfg.sim.scenario, "placement": placement.name,
                           "placement_index": cfg.sim.placement, "seed": cfg.sim.seed,
                           "targets": [as_dict(t) for t in placed_targets(cfg, placement)]}
        return conditions

    def _conditions_line(self) -> str:
        c = self._conditions()
        if not self.placements:
            return str(c["backend"])
        return f"scenario {c['scenario']}, placement {c['placement']}, seed {c['seed']}"

    def _stop_all(self) -> None:
        """Every agent stopped; the twin last, so that the drivers' way out (torque off)
        still finds its devices."""
        last = [c for c in self.children if c.name == "twin"] if self.emulate else []
        self._stop([c for c in self.children if c not in last])
        self._stop(last)

    def _stop(self, children: list[Child]) -> None:
        running = [c.proc for c in children if c.proc and c.proc.poll() is None]
        for proc in running:
            _signal(proc, signal.SIGTERM)
        end = time.monotonic() + self.args.grace
        while time.monotonic() < end and any(p.poll() is None for p in running) \
                and not self.forced:
            time.sleep(0.02)
        for proc in running:
            if proc.poll() is None:
                self.say(f"tendril: pid {proc.pid} ignored SIGTERM; killing it")
                _signal(proc, signal.SIGKILL)
            proc.wait()


def _signal(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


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
