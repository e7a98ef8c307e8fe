"""Where a lockstep tick's time goes: the simulator and the six behaviours composed in this
process (tendril.compose) under cProfile, for one episode, the time per tick by part
(docs/benchmarks.md, Where a tick's time goes)."""

from __future__ import annotations

import argparse
import cProfile
import pstats
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import zenoh

from benchmarks.lockstep import ROOT
from tendril import bus, config, keys
from tendril.agent import Agent
from tendril.compose import agent_class
from tendril.messages import EpisodeResult, decode
from tendril.process import add_common_arguments
from tendril.roster import BEHAVIOURS, MODULES
from tendril.runtime import serve

PARTS = (
    ("behaviours (agents/)", ("/agents/",)),
    ("kinematics", ("tendril/kinematics/",)),
    ("simulator (sim/)", ("/sim/",)),
    ("lockstep and Agent base", ("tendril/lockstep.py", "tendril/agent.py", "tendril/dispatch.py",
                                 "tendril/runtime.py", "tendril/wire.py")),
    ("codec (msgspec)", ("tendril/messages.py", "msgspec", "Encoder", "Decoder")),
    ("journal", ("tendril/journal.py", "tendril/frames.py", "msgpack", "FileIO")),
    ("Zenoh puts", ("Publisher",)),
    ("waiting (queue, sleep)", ("SimpleQueue", "time.sleep")),
    ("start-up (Zenoh session)", ("zenoh.open",)),
    ("logging", ("/logging/",)),
)
"""A tick's parts, by source file. cProfile's own cost falls on every Python call, so the
shares are of a slowed tick: read them as proportions."""
OTHER = "other"


def part_of(where: str) -> str | None:
    for name, marks in PARTS:
        if any(m in where for m in marks):
            return name
    return None


def parts_of(stats: pstats.Stats) -> dict[str, float]:
    """Own time by part; a function of no part (numpy's, the standard library's) counts
    toward its callers' parts, in proportion to the time each call of theirs took."""
    parts: dict[str, float] = defaultdict(float)

    def charge(func: tuple, seconds: float, depth: int = 0) -> None:
        file, line, name = func
        part = part_of(f"{file}:{line}({name})")
        callers = stats.stats[func][4] if func in stats.stats else {}
        if part is not None or not callers or depth > 8:
            parts[part or OTHER] += seconds
            return
        total = sum(c[2] for c in callers.values()) or 1.0
        for caller, (_, _, own_s, _) in callers.items():
            charge(caller, seconds * own_s / total, depth + 1)

    for func, (_, _, own_s, _, _) in stats.stats.items():
        charge(func, own_s)
    return parts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.profile_tick",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--rotations", type=int, default=2, help="(default: %(default)s)")
    p.add_argument("--top", type=int, default=15,
                   help="also list the N functions of most own time (default: %(default)s)")
    args = p.parse_args(argv)
    endpoint = bus.free_endpoint()
    # a launcher of no agents of its own (`--only ""`) gives the router and waits for the
    # episode's result; this process runs the agents until it comes
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "run"
        launcher = subprocess.Popen(
            [sys.executable, "launch.py", "--sim", "--listen", endpoint, "--only", "",
             "--out", str(out), "--quiet", "--timeout", "600", "--set",
             f"controller.rotations={args.rotations}"], cwd=ROOT, stdout=subprocess.PIPE,
            text=True)
        while not (out / "config.toml").exists():
            time.sleep(0.05)
        cfg = config.load(out / "config.toml")
        parser = argparse.ArgumentParser()
        add_common_arguments(parser)
        agent_args = parser.parse_args(["--connect", endpoint, "--run-dir", str(out),
                                        "--config", str(out / "config.toml"),
                                        "--log-level", "WARNING"])
        agents = [agent_class(MODULES[n])(cfg, agent_args) for n in (*BEHAVIOURS, "sim")]
        watch = _ResultWatch(endpoint, agents)
        profile = cProfile.Profile()
        profile.enable()
        serve(agents)
        profile.disable()
        launcher.communicate(timeout=60)
    watch.close()
    result = watch.got
    if not result:
        print("no episode result came", file=sys.stderr)
        return 1
    ticks = result[0].ticks
    stats = pstats.Stats(profile)
    parts = parts_of(stats)
    total = sum(parts.values())
    print(f"{ticks} ticks, {total:.2f} s under cProfile: {total / ticks * 1e6:.0f} us a tick")
    print("| part | us per tick | share |\n|---|---:|---:|")
    for name, own_s in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {own_s / ticks * 1e6:.0f} | {own_s / total:.0%} |")
    print(f"\nThe {args.top} functions of most own time:")
    stats.sort_stats("tottime").print_stats(args.top)
    return 0


class _ResultWatch:
    """Stops `agents` when the episode's result is heard, keeping it in `got`."""

    def __init__(self, endpoint: str, agents: list[Agent]) -> None:
        self.agents = agents
        self.got: list[EpisodeResult] = []
        self.session = bus.open_session(endpoint, "client")
        self.subscriber = self.session.declare_subscriber(keys.EPISODE_RESULT.on("arm0"),
                                                          self._heard)

    def _heard(self, sample: zenoh.Sample) -> None:
        self.got.append(decode(EpisodeResult, sample.payload.to_bytes()))
        threading.Thread(target=lambda: [a.stop() for a in self.agents]).start()

    def close(self) -> None:
        """An open session holds up the process's exit."""
        self.subscriber.undeclare()
        self.session.close()


if __name__ == "__main__":
    sys.exit(main())
