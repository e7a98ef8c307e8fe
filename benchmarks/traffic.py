"""The traffic of a lockstep episode, recorded, and the raw zenoh-python replay of it: the most
the same processes could go through the same messages per tick on this machine
(docs/benchmarks.md, Raw replay)."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import zenoh

from tendril import bus, keys
from tendril.cli.agents import list_agents

ROOT = Path(__file__).resolve().parent.parent
LAUNCHER = "launcher"
"""The launcher heard as an agent: it takes the clock, the logs and the result."""
LAUNCHER_SUBSCRIBES = (keys.CLOCK.expr, keys.LOG_ANY.expr, keys.EPISODE_RESULT.expr)
AGAIN = b"#again"


@dataclass
class Sent:
    key: str
    size: int
    attachment: bytes
    tick: int


@dataclass
class Agent:
    subscribes: list[str]
    """Relative key expressions it subscribes to."""
    waits: list[str]
    """Those it waits for in lockstep (its inputs but the immediate ones)."""
    publishes: list[str]


@dataclass
class Traffic:
    agents: dict[str, Agent]
    sent: list[Sent] = field(default_factory=list)
    ticks: int = 0

    def save(self, path: Path) -> None:
        path.write_bytes(msgpack.packb({
            "agents": {n: [a.subscribes, a.waits, a.publishes] for n, a in self.agents.items()},
            "sent": [[s.key, s.size, s.attachment, s.tick] for s in self.sent],
            "ticks": self.ticks}))

    @classmethod
    def load(cls, path: Path) -> Traffic:
        raw = msgpack.unpackb(path.read_bytes())
        return cls({n: Agent(*a) for n, a in raw["agents"].items()},
                   [Sent(*s) for s in raw["sent"]], raw["ticks"])

    def per_tick(self) -> float:
        """Messages sent per tick, copies sent again included."""
        return len(self.sent) / max(self.ticks, 1)

    def stage(self, name: str) -> dict:
        """What the raw process of agent `name` (benchmarks/raw_stage.py) does in its
        agent's place: subscribe to the same keys, and for each tick put the same messages
        (same keys, sizes and attachments, the payload's first four bytes its tick) once it
        has heard what the lockstep rule makes its agent wait for (the members' messages of
        the tick on the keys it waits for, and the TickDone of a member that sent it none).
        The raw processes do nothing else: no decoding, no journal, no behaviour, their
        callbacks on Zenoh's thread."""
        me = self.agents[name]
        members = {}
        for other, agent in self.agents.items():
            waited = [k for k in agent.publishes if any(matches(w, k) for w in me.waits)]
            if other != name and waited:
                members[other] = waited
        subscribes = list(me.subscribes) + [keys.tick_done(m).expr for m in members]
        heard: dict[int, dict[str, list[Sent]]] = defaultdict(lambda: defaultdict(list))
        outputs: dict[int, list[list]] = defaultdict(list)
        for s in self.sent:
            sender = s.attachment.split(b"#", 1)[0].decode()
            if sender == name:
                outputs[s.tick].append([s.key, s.size, s.attachment])
            elif sender in members and not s.attachment.endswith(AGAIN) and any(
                    matches(e, s.key) for e in subscribes):
                heard[s.tick][sender].append(s)
        needs: dict[int, dict[str, int]] = {}
        for tick, by_sender in heard.items():
            need: Counter = Counter()
            for sender, got in by_sender.items():
                data = [s for s in got if not s.key.startswith("tick/")]
                waited = [s for s in data if s.key in members[sender]]
                for s in waited if data else [s for s in got if s.key.startswith("tick/")]:
                    need[f"{sender} {s.key}"] += 1
            needs[tick] = dict(need)
        return {"subscribes": subscribes, "outputs": dict(outputs), "needs": needs,
                "lag": 1 if name == "sim" else 0, "ticks": self.ticks}


def matches(expr: str, key: str) -> bool:
    return zenoh.KeyExpr(f"x/{expr}").intersects(zenoh.KeyExpr(f"x/{key}"))


def record(endpoint: str, *flags: str) -> Traffic:
    """The traffic of one `launch.py --sim` episode on the router at `endpoint`, heard by a
    subscriber of every key of the arm: each message's key, size, attachment (whose first
    field names the agent that sent it) and the tick its payload carries; and each agent's
    subscriptions and keys from its info."""
    session = bus.open_session(endpoint, "client")
    arm = "arm0"
    prefix_len = len(keys.prefix(arm)) + 1
    sent: list[Sent] = []
    lock = threading.Lock()

    def heard(sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else b""
        payload = sample.payload.to_bytes()
        try:
            tick = msgpack.unpackb(payload).get("tick", -1)
        except Exception:
            tick = -1
        with lock:
            sent.append(Sent(str(sample.key_expr)[prefix_len:], len(payload), attachment,
                             int(tick)))

    infos: dict[str, Agent] = {}

    def ask_agents(stop: threading.Event) -> None:
        while not stop.wait(0.5):
            for info in list_agents(session, arm, 1.0):
                if info.pid >= 0:
                    waits = [e for e in info.subscribes if e not in (
                        keys.ESTOP.expr, keys.SIM_DISTURB.expr, keys.PARAM_SET.expr)]
                    infos[info.name] = Agent(list(info.subscribes), waits, list(info.publishes))

    subscriber = session.declare_subscriber(f"{keys.prefix(arm)}/**",
                                            zenoh.handlers.Callback(heard, indirect=False))
    stop = threading.Event()
    asker = threading.Thread(target=ask_agents, args=(stop,), daemon=True)
    asker.start()
    with tempfile.TemporaryDirectory() as folder:
        run = subprocess.run(
            [sys.executable, "launch.py", "--sim", "--connect", endpoint, "--out",
             f"{folder}/run", "--quiet", "--timeout", "600", *flags], cwd=ROOT,
            capture_output=True, text=True)
        if run.returncode != 0:
            raise RuntimeError(f"launch.py {' '.join(flags)} failed:\n{run.stdout[-3000:]}")
        ticks = json.loads(Path(f"{folder}/run/summary.json").read_text())["ticks"]
    stop.set()
    asker.join()
    subscriber.undeclare()
    session.close()
    agents = {n: a for n, a in infos.items() if n != "rerun_bridge"}
    agents["rerun_bridge"] = Agent(["**"], [], [])
    agents[LAUNCHER] = Agent(list(LAUNCHER_SUBSCRIBES), [], [])
    lockstep = [s for s in sent if 0 <= s.tick < ticks + 1 and s.attachment]
    return Traffic(agents, lockstep, ticks)


def replay(endpoint: str, traffic: Traffic, timeout_s: float = 600.0) -> float:
    """Ticks per second of the raw replay of `traffic` on the router at `endpoint`: one
    process per agent (benchmarks/raw_stage.py), started, linked, then let go at tick 0."""
    with tempfile.TemporaryDirectory() as folder:
        procs = []
        for name in traffic.agents:
            spec = Path(folder) / f"{name}.msgpack"
            spec.write_bytes(msgpack.packb(traffic.stage(name), use_bin_type=True))
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "benchmarks.raw_stage", endpoint, str(spec), name],
                cwd=ROOT, stdout=subprocess.PIPE, text=True))
        try:
            session = bus.open_session(endpoint, "client")
            ready = set()
            live = session.liveliness().declare_subscriber(
                "rawbench/ready/*", lambda s: ready.add(str(s.key_expr)), history=True)
            end = time.monotonic() + 60
            while len(ready) < len(procs) and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(1.0)  # every process's routes to every other
            session.put("rawbench/go", b"")
            out, _ = procs[list(traffic.agents).index("sim")].communicate(timeout=timeout_s)
            live.undeclare()
            session.close()
        finally:
            for proc in procs:
                proc.terminate()
            for proc in procs:
                proc.wait(10)
    return float(out.split()[-1])
