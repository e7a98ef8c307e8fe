"""Whole lockstep episodes of `python launch.py --sim`: ticks per second, time to tick 0,
memory per agent (docs/benchmarks.md, Lockstep ticks/s)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from tendril import bus, keys

ROOT = Path(__file__).resolve().parent.parent
SHORT = ("--set", "controller.rotations=2")
"""2 rotations: 600 ticks of exploration, then the reaching (796 ticks in all)."""
RSS_EVERY_S = 0.1


@dataclass
class Episode:
    """What one episode measured; its ticks per second are its ticks over its wall_s."""

    ticks: int
    wall_s: float
    tick0_s: float | None
    """From starting the launcher to the first clock heard."""
    rss_mb: dict[str, float] = field(default_factory=dict)
    """The most resident memory seen of each process, by agent (or `launcher`), sampled
    from /proc while the episode runs."""
    cpu_s: dict[str, float] = field(default_factory=dict)
    """The CPU time (user and system) of each process from tick 0 to the episode's result:
    the lockstep's, without the start or the way out (the summary's figure)."""

    @property
    def ticks_per_s(self) -> float:
        return self.ticks / self.wall_s


def episode(endpoint: str, *flags: str, extra_agents: int = 0, extra_via: str | None = None
            ) -> Episode:
    """One episode on the router at `endpoint`, with these launch.py flags, and
    `extra_agents` user agents joined from outside the launcher (as clients of `extra_via`,
    a delay proxy to the router, if given; benchmarks/extra_agent.py, each a lockstep stage
    the arbiter waits for), as from another machine. With the Rerun bridge or without it,
    one process per agent or composed (`--compose all`), as the flags say."""
    clock = _FirstTick(endpoint)
    extras = [f"extra{i}" for i in range(extra_agents)]
    wait_for = ["--wait-for", ",".join(extras)] if extras else []
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "run"
        started = time.monotonic()
        launcher = subprocess.Popen(
            [sys.executable, "launch.py", "--sim", "--connect", endpoint, "--out", str(out),
             "--quiet", "--timeout", "600", *SHORT, *wait_for, *flags], cwd=ROOT,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        helpers = [subprocess.Popen(
            [sys.executable, "-m", "benchmarks.extra_agent", "--name", name, "--connect",
             extra_via or endpoint, *(("--mode", "client") if extra_via else ()), "--run-dir",
             folder, "--log-level", "WARNING"], cwd=ROOT,
            stdout=subprocess.DEVNULL) for name in extras]
        memory = _Memory(launcher.pid)
        clock.then, clock.ended = memory.mark, memory.mark_end
        output, _ = launcher.communicate(timeout=900)
        memory.stop()
        for helper in helpers:
            helper.terminate()
            helper.wait(10)
        if launcher.returncode != 0:
            raise RuntimeError(f"launch.py {' '.join(flags)} failed:\n{output[-3000:]}")
        summary = json.loads((out / "summary.json").read_text())
    clock.close()
    tick0 = None if clock.heard_at is None else clock.heard_at - started
    cpu_s = {name: cpu - memory.marked.get(name, 0.0) for name, cpu in memory.at_end.items()}
    return Episode(summary["ticks"], summary["wall_s"], tick0, memory.peak_mb, cpu_s)


TICK_0_LINE = "exploring: "
"""Circumnutation's line as it handles the first reading: tick 0 has come."""


def tick0_s(*flags: str) -> float:
    """From starting `python launch.py --sim` (its own router, as a user runs it) to tick
    0's first reading handled, as its console shows it."""
    with tempfile.TemporaryDirectory() as folder:
        started = time.monotonic()
        launcher = subprocess.Popen(
            [sys.executable, "launch.py", "--sim", "--listen", bus.free_endpoint(), "--out",
             f"{folder}/run", "--timeout", "120", *SHORT, *flags], cwd=ROOT,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        took = None
        for line in launcher.stdout:
            if took is None and TICK_0_LINE in line:
                took = time.monotonic() - started
                launcher.terminate()
        launcher.wait()
    if took is None:
        raise RuntimeError(f"launch.py {' '.join(flags)} showed no tick 0")
    return took


class _FirstTick:
    """When the first `clock` of arm0 is heard on the router, and its result."""

    def __init__(self, endpoint: str) -> None:
        self.heard_at: float | None = None
        self.then: Callable[[], None] = lambda: None
        """Called on Zenoh's thread when the first clock comes..."""
        self.ended: Callable[[], None] = lambda: None
        """...and when the result does."""
        self.session = bus.open_session(endpoint, "client")
        self.subscribers = [
            self.session.declare_subscriber(keys.CLOCK.on("arm0"), zenoh.handlers.Callback(
                self._heard, indirect=False)),
            self.session.declare_subscriber(keys.EPISODE_RESULT.on("arm0"),
                                            zenoh.handlers.Callback(lambda _: self.ended(),
                                                                    indirect=False))]

    def _heard(self, _: zenoh.Sample) -> None:
        if self.heard_at is None:
            self.heard_at = time.monotonic()
            self.then()

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()
        self.session.close()


class _Memory:
    """The peak resident memory of a process and its descendants, sampled from /proc, and
    their CPU times at two marks (tick 0, the result)."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.peak_mb: dict[str, float] = {}
        self.marked: dict[str, float] = {}
        self.at_end: dict[str, float] = {}
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.done.set()
        self.thread.join()

    def mark(self) -> None:
        """Take the CPU times now, for the episode's `cpu_s` to count from..."""
        self.marked = self._cpu_now()

    def mark_end(self) -> None:
        """...and to count to."""
        if not self.at_end:
            self.at_end = self._cpu_now()

    def _cpu_now(self) -> dict[str, float]:
        return {name: cpu for pid, name in _descendants(self.root).items()
                if (cpu := _cpu_s(pid)) is not None}

    def _sample(self) -> None:
        while not self.done.wait(RSS_EVERY_S):
            for pid, name in _descendants(self.root).items():
                if (mb := _rss_mb(pid)) is not None:
                    self.peak_mb[name] = max(self.peak_mb.get(name, 0.0), mb)


def _descendants(root: int) -> dict[int, str]:
    """pid -> agent name (the module's last part, or `launcher`) of `root` and its
    descendants."""
    parents: dict[int, int] = {}  # field 4 of /proc/<pid>/stat, the first after the name
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = {root}, [root]
    while frontier:
        pid = frontier.pop()
        for child, parent in parents.items():
            if parent == pid and child not in found:
                found.add(child)
                frontier.append(child)
    return {pid: name for pid in found if (name := _agent_of(pid))}


def _agent_of(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    words = [w for a in argv if a for w in a.decode().split()]  # a forked agent's title
    if "launch.py" in words:                                    # is one string: setproctitle
        return "launcher"
    if "-m" in words and words.index("-m") + 1 < len(words):
        module = words[words.index("-m") + 1]
        if module == "tendril.zygote":
            return None
        return "composed" if module == "tendril.compose" else module.rsplit(".", 1)[-1]
    return None


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _cpu_s(pid: int) -> float | None:
    """User and system time of `pid` (fields 14 and 15 of /proc/<pid>/stat)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
