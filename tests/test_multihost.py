"""Across machines (issue 12): three hosts made as Linux network namespaces (tests/netns.py).
R runs the router, the simulator and every behaviour but the knowledge agent, which K runs;
W runs an extra behaviour (tests.fixtures.wiggle). A lockstep episode across them is the
episode of the same seed on one host: the same summary, the same knowledge file byte for
byte; also when R's launcher is killed mid-episode and started again with --resume."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from tendril.frames import read_frames, unseal
from tests import netns
from tests.conftest import ROOT, Launch, free_endpoint

pytestmark = pytest.mark.timeout(600)

EPISODE = ("--seed", "5", "--set", "controller.rotations=2", "--quiet", "--timeout", "300")
"""Every launcher's flags: the same shorter episode (2 rotations, then the reaching)."""
WIGGLE = "tests.fixtures.wiggle"
KNOWLEDGE = "knowledge.arm0.msgpack"
"""The knowledge agent's file, in the run folder of the launcher that runs it: every record of
every tick, a fingerprint of the episode."""
PORT = 7447
KILL_AFTER_TICK = 300
"""R's launcher is killed once K's knowledge file has a record past this tick (exploring)."""


def summary(out: Path) -> dict:
    """A run folder's summary.json without wall_s."""
    result = json.loads((out / "summary.json").read_text())
    result.pop("wall_s")
    return result


def records(data: bytes) -> list[dict]:
    """The whole records of a knowledge file's bytes (a torn tail, still being written, is
    left out), each frame unsealed (tendril.frames)."""
    return read_frames(data, lambda frame: msgpack.unpackb(unseal(frame))).values


def newest_tick(knowledge: Path) -> int:
    """The tick of the newest whole record of a knowledge file being written; -1 before."""
    done = records(knowledge.read_bytes()) if knowledge.exists() else []
    return done[-1]["tick"] if done else -1


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[dict, bytes]:
    """(summary, knowledge file) of the episode with every agent, wiggle too, on one host."""
    with netns.hosts(1):  # where no host can be made, the module skips before the episode
        pass
    out = tmp_path_factory.mktemp("reference") / "run"
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--listen", free_endpoint(),
                          "--out", str(out), *EPISODE, "--without", "rerun_bridge",
                          "--add", WIGGLE], cwd=ROOT, capture_output=True, text=True,
                         timeout=400)
    assert run.returncode == 0, run.stdout + run.stderr
    return summary(out), (out / KNOWLEDGE).read_bytes()


def router_host(r: netns.Host, out: Path, *extra: str) -> Launch:
    """R's launcher: the router for the others, the simulator, every behaviour but the
    knowledge agent; tick 0 waits for K's knowledge agent and W's wiggle."""
    return Launch("--sim", "--listen", f"tcp/{r.address}:{PORT}", "--out", str(out / "R"),
                    *EPISODE, "--without", "rerun_bridge,knowledge",
                  "--wait-for", "knowledge,wiggle", *extra, popen=r.popen)


def start_episode(r: netns.Host, k: netns.Host, w: netns.Host,
                  out: Path) -> list[Launch]:
    """R's launcher, then, once its router is up, K's and W's joining it."""
    first = router_host(r, out)
    first.wait_line("tendril: router on", timeout_s=60)
    router = f"tcp/{r.address}:{PORT}"
    return [first,
            Launch("--sim", "--connect", router, "--only", "knowledge", "--out",
                   str(out / "K"), *EPISODE, popen=k.popen),
            Launch("--sim", "--connect", router, "--only", "", "--add", WIGGLE,
                   "--out", str(out / "W"), *EPISODE, popen=w.popen)]


def assert_the_reference_episode(reference: tuple[dict, bytes], out: Path,
                                 launchers: list[Launch]) -> None:
    """Every launcher ends with the reference's summary; K's knowledge file is the
    reference's, byte for byte, its last record the tick before the result's (however soon
    after the result each launcher stops its agents)."""
    expected, knowledge = reference
    assert records(knowledge)[-1]["tick"] == expected["tick"] - 1  # not the result's tick
    for host, launcher in zip("RKW", launchers, strict=True):
        code = launcher.wait(360)
        assert code == 0, f"{host}'s launcher exited {code}:\n{launcher.output()}"
        assert summary(out / host) == expected, host
    got = (out / "K" / KNOWLEDGE).read_bytes()
    if got != knowledge:
        mine, theirs = records(got), records(knowledge)
        pairs = enumerate(zip(mine, theirs, strict=False))
        first = next((i for i, (a, b) in pairs if a != b), None)
        pytest.fail(f"K's knowledge file differs from the reference's: {len(mine)} records, "
                    f"the reference {len(theirs)}" + ("" if first is None else
                    f"; first at record {first}:\n{mine[first]}\n{theirs[first]}"))


def test_a_remote_knowledge_agent_and_behaviour_give_the_single_host_episode(reference,
                                                                            tmp_path):
    with netns.hosts(3) as (r, k, w):
        launchers = start_episode(r, k, w, tmp_path)
        assert_the_reference_episode(reference, tmp_path, launchers)


def test_the_router_host_killed_and_restarted_mid_episode_resumes_it(reference, tmp_path):
    """SIGKILL of R's launcher past tick 300 (its agents die with it, told by the kernel),
    then the same command with --resume: K's and W's agents, still up, join the restarted
    router, and the episode goes on to the reference's end."""
    with netns.hosts(3) as (r, k, w):
        first, *others = start_episode(r, k, w, tmp_path)
        end = time.monotonic() + 300
        while newest_tick(tmp_path / "K" / KNOWLEDGE) <= KILL_AFTER_TICK:
            assert first.proc.poll() is None, first.output()
            assert time.monotonic() < end, f"no tick {KILL_AFTER_TICK} after 300 s"
            time.sleep(0.25)
        first.proc.kill()
        first.proc.wait()
        again = router_host(r, tmp_path, "--resume")
        assert_the_reference_episode(reference, tmp_path, [again, *others])
