"""The agents' processes supervised: started (forked by the zygote where it can), their
output copied to their logs and the console, restarted with a backoff when they die, and
stopped in order. Each runs in its own process group, so Ctrl-C reaches only the launcher,
and gets SIGTERM from the kernel if the launcher dies (docs/protocol.md, Launch)."""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from launcher.options import LaunchError
from launcher.roles import role
from tendril.files import DiskError, disk_error
from tendril.process import EXIT_FATAL
from tendril.zygote import FORKED, Zygote, die_with_parent

TAIL_LINES = 20
POLL_S = 0.05
TWIN_START_S = 60.0
"""--emulate: how long the digital twin may take to come live."""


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

    def last_lines(self) -> str:
        return "\n".join(f"    {line}" for line in self.tail)


class Supervisor:
    """The children of the episode under way, in its folder with its config."""

    def __init__(self, args: argparse.Namespace, say: Callable[[str], None],
                 zygote: Zygote | None) -> None:
        self.args = args
        self.say = say
        self.zygote = zygote
        """Forks the agents' processes (tendril.zygote); None: each starts on its own."""
        self.children: list[Child] = []
        self.run_dir = Path()
        self.config_path = Path()
        self.resuming = args.resume
        """Only the first episode a launcher runs is resumed."""
        self.stopping = threading.Event()
        self.forced = False
        """A second Ctrl-C (or SIGTERM): the agents are killed at once, no grace."""
        self.disk_failure: DiskError | None = None
        """The first agent log that could not be written: it ends the run."""

    def start(self, child: Child) -> None:
        child.starts += 1
        child.was_live = False
        resume = ["--resume"] if child.starts > 1 or self.resuming else []
        restarts = ["--restarts", str(child.starts - 1)] if child.starts > 1 else []
        episode = ["--run-dir", str(self.run_dir), "--config", str(self.config_path)]
        argv = [*child.argv, *episode, "--launched", *resume, *restarts]
        env = child.env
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
        kept in `disk_failure` to end the run; the output is still read to its end, since a
        child whose output is not read blocks."""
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

    def await_live(self, child: Child, live: set[str]) -> None:
        """Wait until the child's agent is live (the twin: its devices open), before the
        agents that need it; LaunchError if it exits or is not live within TWIN_START_S."""
        end = time.monotonic() + TWIN_START_S
        while child.name not in live and not self.stopping.is_set():
            if (code := child.proc.poll()) is not None:
                child.pump.join(1.0)
                raise LaunchError(f"agent {child.name} ({child.module}) could not start "
                                  f"(exit code {code}); its last lines:\n{child.last_lines()}")
            if time.monotonic() > end:
                raise LaunchError(f"agent {child.name} ({child.module}) did not come live "
                                  f"within {TWIN_START_S:g} s; see {child.log_path}")
            time.sleep(POLL_S)

    def run_step(self, child: Child, timeout_s: float) -> int | None:
        """A child that does one thing and exits (the emulated servos' calibration): its
        exit code, None if it had not ended within `timeout_s` (it is killed)."""
        self.start(child)
        try:
            code = child.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            _signal(child.proc, signal.SIGKILL)
            child.proc.wait()
            code = None
        child.pump.join(1.0)
        return code

    def check(self, child: Child, now: float) -> None:
        """Start a child whose restart is due; one that died is restarted with a backoff,
        unless it could never start, cannot be helped (EXIT_FATAL), or died --max-restarts
        times within --restart-window: LaunchError with its last lines."""
        if child.restart_at is not None:
            if now >= child.restart_at:
                child.restart_at = None
                self.start(child)
            return
        code = child.proc.poll()
        if code is None or self.stopping.is_set():
            return
        if code == 0:
            self.say(f"tendril: {child.name} finished")
            child.restart_at = float("inf")
            return
        time.sleep(POLL_S)  # let the pump take the last lines
        tail = child.last_lines()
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

    def stop_all(self) -> None:
        """Every child stopped; the one started first (the twin) last."""
        last = [c for c in self.children if role(c.name).first]
        self.stop([c for c in self.children if c not in last])
        self.stop(last)

    def stop(self, children: list[Child]) -> None:
        """SIGTERM, then SIGKILL after --grace seconds (at once when `forced`)."""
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

    def close(self) -> None:
        if self.zygote is not None:
            self.zygote.close()
            self.zygote = None


def _signal(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)
