"""Kill any agent mid-episode and the episode still ends right (docs/protocol.md, Recovery):
each agent in turn is killed with SIGKILL in the middle of a lockstep episode, the launcher
restarts it with --resume, it replays its journal, the others wait for it, and the episode
is the one it would have been: the same summary, the same goals tick for tick, the same
knowledge base byte for byte. Real router, real processes, real kills."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from launcher.summary import EXIT_EPISODE_FAILED
from tendril import bus, keys
from tendril.figure import folder_figure
from tendril.messages import Estop, encode
from tests.conftest import Launch, free_endpoint, wait_for

pytestmark = pytest.mark.timeout(900)

SHORT = ("--seed", "5", "--set", "controller.rotations=2", "--quiet", "--timeout", "300",
         "--no-figure")
"""600 ticks of exploration (2 rotations), then the reaching: about 790 ticks."""
EXPLORED = 600


class Episode:
    """One launcher running an episode on its own router, and a client session that hears
    every tick's `motor/goal` and the newest `clock`."""

    def __init__(self, out: Path, *args: str) -> None:
        self.out = out
        self.endpoint = endpoint = free_endpoint()
        self.launcher = Launch("--sim", "--listen", endpoint, "--out", str(out), *SHORT, *args)
        self.launcher.wait_line("router on", timeout_s=30)
        self.session = bus.open_session(endpoint, "client")
        self.goals: dict[int, set[bytes]] = {}
        self.tick = -1
        self.lock = threading.Lock()
        self.subscribers = [
            self.session.declare_subscriber(keys.MOTOR_GOAL.on("arm0"), zenoh.handlers.Callback(
                self._goal, indirect=False)),
            self.session.declare_subscriber(keys.CLOCK.on("arm0"), zenoh.handlers.Callback(
                self._clock, indirect=False)),
        ]

    def _goal(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            self.goals.setdefault(msgpack.unpackb(payload)["tick"], set()).add(payload)

    def _clock(self, sample: zenoh.Sample) -> None:
        self.tick = max(self.tick, msgpack.unpackb(sample.payload.to_bytes())["tick"])

    def pid(self, agent: str) -> int:
        """The pid of the newest start of `agent`, from the launcher's lines."""
        line = self.launcher.wait_line(f"started {agent}", timeout_s=60)
        starts = [ln for ln in self.launcher.lines if f"started {agent}" in ln] or [line]
        return int(re.search(r"pid (\d+)", starts[-1]).group(1))

    def at_tick(self, tick: int, timeout_s: float = 120) -> None:
        wait_for(lambda: self.tick >= tick, timeout_s, f"tick {tick}; got:\n" +
                 self.launcher.output())

    def finish(self) -> tuple[dict, str, bytes]:
        """(summary without wall_s, digest of the goals, the knowledge file)."""
        code = self.launcher.wait(300)
        assert code == 0, self.launcher.output()
        for s in self.subscribers:
            s.undeclare()
        self.session.close()
        summary = json.loads((self.out / "summary.json").read_text())
        summary.pop("wall_s")
        h = hashlib.sha256()
        for tick in range(summary["ticks"]):
            assert len(self.goals.get(tick, ())) == 1, (tick, self.goals.get(tick))
            h.update(next(iter(self.goals[tick])))
        return summary, h.hexdigest(), (self.out / "knowledge.arm0.msgpack").read_bytes()


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> tuple[dict, str, bytes]:
    """The episode without a kill."""
    return Episode(tmp_path_factory.mktemp("clean") / "run", "--without", "rerun_bridge").finish()


KILLS = [("sim", 80), ("knowledge", 160), ("circumnutation", 240), ("arbiter", 320),
         ("bend", 400), ("rerun_bridge", 480), ("reach", EXPLORED + 30),
         ("resist", EXPLORED + 90)]
"""Each agent, and the tick after which it is killed: in the exploration, or in the
reaching for the agents whose state matters there most."""


def test_each_agent_killed_in_turn_resumes_into_the_same_episode(baseline, tmp_path):
    """One episode, every agent killed with SIGKILL in turn: each comes back with --resume,
    replays its journal, and the episode is the clean one, byte for byte. The bridge is
    no stage of the loop (it journals nothing): its restart changes no goal."""
    episode = Episode(tmp_path / "run")
    for agent, tick in KILLS:
        pid = episode.pid(agent)
        episode.at_tick(tick)
        os.kill(pid, signal.SIGKILL)
        episode.launcher.wait_line(f"started {agent} (restart 1)", timeout_s=30)
    summary, goals, knowledge = episode.finish()
    logs = tmp_path / "run" / "logs"
    for agent, _ in KILLS:
        if agent != "rerun_bridge":
            log = (logs / f"{agent}.log").read_text()
            assert re.search(r"resumed from .*journal.* entries replayed", log), (agent, log)
    assert (tmp_path / "run" / "recording.1.rrd").exists()  # the bridge's second recording
    assert summary == baseline[0]
    assert goals == baseline[1]
    assert knowledge == baseline[2]
    assert not (tmp_path / "run" / "journal").exists()  # the episode over, none is needed


def cut_peer_links(pid: int, router: str) -> int:
    """Close every TCP connection of process `pid` but its router's (`ss -K`, as a reset
    by the network would): its links to the other agents. How many were cut."""
    if shutil.which("ss") is None:
        pytest.skip("`ss` is missing: install iproute2")
    router_port = ":" + router.rsplit(":", 1)[1]
    listed = subprocess.run(["ss", "-tnpH", "state", "established"], capture_output=True,
                            text=True, check=True).stdout.splitlines()
    links = [(mine, theirs) for mine, theirs in
             (line.split()[2:4] for line in listed if f"pid={pid}," in line)
             if not mine.endswith(router_port) and not theirs.endswith(router_port)]
    for mine, theirs in links:
        subprocess.run(["ss", "-K", "-tn", "src", mine, "dst", theirs], capture_output=True)
    left = subprocess.run(["ss", "-tnH", "state", "established"], capture_output=True,
                          text=True, check=True).stdout.split("\n")
    if any(line.split()[2:4] == [mine, theirs] for line in left if line
           for mine, theirs in links):
        pytest.skip("`ss -K` cannot close sockets here (it needs iproute2, root and a kernel "
                    "with CONFIG_INET_DIAG_DESTROY)")
    return len(links)


def test_a_knowledge_agent_paused_for_8_s_then_cut_off_from_its_peers_changes_nothing(
        baseline, tmp_path):
    """SIGSTOP for 8 s in the exploration (four lockstep time-outs, so the stages send their
    ticks again meanwhile): the simulator waits for its records, and reach's question comes
    after. Later every link of the knowledge agent to another agent is reset, its router's
    kept: the links are made again (tendril.bus, multihop gossip), what was on them is sent
    again, and the episode is the clean one."""
    episode = Episode(tmp_path / "run", "--without", "rerun_bridge")
    pid = episode.pid("knowledge")
    episode.at_tick(400)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.5)  # the ticks already on their way
    paused_at = episode.tick
    time.sleep(7.5)
    assert episode.tick == paused_at, "the world moved on without the knowledge base"
    os.kill(pid, signal.SIGCONT)
    episode.at_tick(500)
    assert cut_peer_links(pid, episode.endpoint) >= 5  # one to each other stage
    summary, goals, knowledge = episode.finish()
    assert (summary, goals, knowledge) == baseline


def test_no_answer_from_knowledge_is_a_failed_episode_not_a_result(tmp_path):
    """Without a knowledge agent reach gets no answer, asks again, and the episode ends as
    failed: exit 3, summary.json with the failure, and no claim about reaching."""
    out = tmp_path / "run"
    launcher = Launch("--sim", "--listen", free_endpoint(), "--out", str(out), *SHORT,
                      "--without", "rerun_bridge,knowledge")
    assert launcher.wait(300) == 3, launcher.output()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failure"].startswith("knowledge unavailable: agents/knowledge/info")
    assert summary["reached"] is False and summary["best_sensed_mm"] is None
    assert "episode FAILED: knowledge unavailable" in launcher.output()
    assert "ask 3 of 3" in (out / "logs" / "reach.log").read_text()


def test_a_second_launcher_of_the_same_arm_is_refused_naming_who_holds_it(tmp_path):
    episode = Episode(tmp_path / "first", "--without", "rerun_bridge", "--episodes", "0")
    episode.launcher.wait_line("agents live", timeout_s=60)
    endpoint = re.search(r"router on (\S+),", episode.launcher.lines[0]).group(1)
    second = Launch("--sim", "--connect", endpoint, "--out", str(tmp_path / "second"),
                    "--only", "knowledge,bend", "--quiet")
    assert second.wait(60) == 1
    out = second.output()
    assert re.search(r"already has these agents live: bend: pid \d+ on host \S+; "
                     r"knowledge: pid \d+ on host", out), out
    by_hand = subprocess.run([sys.executable, "-m", "agents.bend", "--connect", endpoint],
                             capture_output=True, text=True, timeout=60)
    assert by_hand.returncode == 2
    assert re.search(r"an agent named bend is live on arm arm0 already: pid \d+ on host",
                     by_hand.stderr), by_hand.stderr
    episode.launcher.stop()


def test_an_estop_holds_the_arm_across_a_kill_of_the_arbiter_until_cleared(tmp_path):
    """estop at tick 300: the goals hold; the arbiter killed and restarted still holds
    them (its journal), and so does the simulator on its own; `--clear` lets them move."""
    episode = Episode(tmp_path / "run", "--without", "rerun_bridge", "--timeout", "600",
                      "--set", "controller.rotations=3")  # room for the estop's 600 ticks
    arbiter = episode.pid("arbiter")
    episode.at_tick(300)
    episode.session.put(keys.ESTOP.on("arm0"), encode(Estop(reason="test")))
    arbiter_log = tmp_path / "run" / "logs" / "arbiter.log"
    wait_for(lambda: "estop: test" in arbiter_log.read_text(), 10, "the arbiter's estop")
    held_from = episode.tick + 5
    episode.at_tick(held_from + 50)
    os.kill(arbiter, signal.SIGKILL)
    episode.launcher.wait_line("started arbiter (restart 1)", timeout_s=30)
    restarted_at = episode.tick
    episode.at_tick(restarted_at + 100)
    with episode.lock:
        held = {tuple(msgpack.unpackb(b)["pull_mm"]) for t, g in episode.goals.items()
                if held_from <= t <= restarted_at + 100 for b in g}
    assert len(held) == 1, f"the goals moved under the estop: {len(held)} different"
    episode.session.put(keys.ESTOP.on("arm0"), encode(Estop(reason="test over", clear=True)))
    cleared_at = episode.tick
    episode.at_tick(cleared_at + 100)
    with episode.lock:
        moved = {tuple(msgpack.unpackb(next(iter(g)))["pull_mm"])
                 for t, g in episode.goals.items() if t > cleared_at + 5}
    assert len(moved) > 10, "the goals did not move again after the clear"
    # The episode goes on to its end, but what it reports is no result about reaching:
    # failed, saying so (it looked like an ordinary "reached no", failure "").
    assert episode.launcher.wait(300) == EXIT_EPISODE_FAILED, episode.launcher.output()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert re.fullmatch(r"estopped at tick \d+: test", summary["failure"]), summary
    assert [e["reason"] for e in summary["estops"]] == ["test"]
    assert 290 <= summary["estops"][0]["tick"] <= held_from, summary["estops"]
    assert "FAILED: estopped at tick" in episode.launcher.output()
    title = folder_figure(tmp_path / "run", "arm0")._suptitle.get_text()
    assert re.search(r"estopped at tick \d+: test", title), title


def test_a_realtime_simulator_killed_ends_the_run_saying_why(tmp_path):
    """On the wall clock the world is not journaled: the restarted simulator refuses to
    pretend, and the launcher ends the run naming the reason (exit 1, no summary)."""
    out = tmp_path / "run"
    launcher = Launch("--sim", "--realtime", "--listen", free_endpoint(), "--out", str(out),
                      "--quiet", "--without", "rerun_bridge")
    launcher.wait_line("agents live", timeout_s=60)
    os.kill(int(re.search(r"started sim, pid (\d+)", launcher.output()).group(1)),
            signal.SIGKILL)
    assert launcher.wait(60) == 1
    assert "a realtime world is stepped by the wall clock" in launcher.output()
    assert "stopped with exit code 2: a restart cannot help" in launcher.output()
    assert not (out / "summary.json").exists()
