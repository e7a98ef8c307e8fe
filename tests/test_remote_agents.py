"""Remote agents through a real router and real processes (docs/protocol.md, Lockstep, 4
and 8): the README's Wiggle, copied verbatim, started without `--wait-for` once the arm
runs, takes part from the tick every stage agreed on; the same join tick gives the same
goals, byte for byte, quiet and beside a CPU hog; stopped with Ctrl-C it leaves at a tick,
and the episode goes on without it. A source forged on an agent's own key changes nothing."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from benchmarks.delay_proxy import DelayProxy, parse_endpoint
from tendril import bus, keys
from tendril.knowledge_store import load
from tendril.lockstep import source_attachment
from tendril.messages import Pull, encode
from tests.conftest import (
    ROOT,
    Clock,
    cpu_hog,
    free_endpoint,
    rss_mb,
    started_pids,
    wait_for,
)
from tests.test_lockstep import README_AGENT, SHORT, Goals

pytestmark = pytest.mark.timeout(600)

WIGGLE_PULL_MM = (1.0,) + (0.0,) * 8
BLOCK = zenoh.CongestionControl.BLOCK


STARTED: list[subprocess.Popen] = []
"""Every Wiggle and second launcher a test starts: none outlives its test."""


@pytest.fixture(autouse=True)
def reaped():
    yield
    while STARTED:
        proc = STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)


@pytest.fixture(scope="module")
def mylab(tmp_path_factory) -> Path:
    """A folder with the README's Wiggle as `mylab.wiggle`, copied verbatim."""
    folder = tmp_path_factory.mktemp("lab")
    (folder / "mylab").mkdir()
    (folder / "mylab" / "__init__.py").write_text("")
    code = README_AGENT.search((ROOT / "README.md").read_text()).group(1)
    (folder / "mylab" / "wiggle.py").write_text(code)
    return folder


def arm(network, out: Path, *args: str) -> subprocess.Popen:
    """The arm's launcher, without --wait-for: nobody but its own agents holds tick 0."""
    endpoint, _ = network
    return subprocess.Popen(
        [sys.executable, "launch.py", "--sim", "--connect", endpoint, "--out", str(out),
         "--timeout", "300", "--quiet", "--no-figure", *SHORT, *args], cwd=ROOT, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def wiggle(network, mylab: Path, run_dir: Path, *args: str, connect: str | None = None
           ) -> subprocess.Popen:
    """The README's Wiggle alone, as `python -m mylab.wiggle --connect ...` runs it (to the
    network's router, or to `connect`)."""
    endpoint, _ = network
    return second_machine(
        [sys.executable, "-m", "mylab.wiggle", "--connect", connect or endpoint, "--run-dir",
         str(run_dir), *args], mylab)


def second_machine(argv: list[str], mylab: Path) -> subprocess.Popen:
    """`argv` run as on the second machine: in the lab's folder, its output read by the test."""
    proc = subprocess.Popen(argv, cwd=mylab, text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONPATH": f"{mylab}:{ROOT}"})
    STARTED.append(proc)
    return proc


def ended(launcher: subprocess.Popen, out: Path) -> dict:
    """The arm's summary once its launcher has exited 0."""
    stdout = launcher.communicate(timeout=300)[0]
    assert launcher.returncode == 0, stdout
    return json.loads((out / "summary.json").read_text())


def undisturbed_and_disturbed(network, tmp_path: Path, disturb: Callable[[Path], None],
                              *args: str, at_tick: int = 50) -> tuple[str, str, Path]:
    """The goal digests of two episodes of the arm with launch.py `args`: undisturbed, then
    disturbed by `disturb(its run folder)` once tick `at_tick` has come; and the second's
    folder."""
    _, client = network
    digests = []
    for disturbed in (False, True):
        out = tmp_path / ("disturbed" if disturbed else "undisturbed")
        goals, clock = Goals(client), Clock(client)
        launcher = arm(network, out, *args)
        try:
            if disturbed:
                clock.reaches(at_tick)
                disturb(out)
            summary = ended(launcher, out)
        finally:
            clock.close()
            launcher.kill()
        digests.append(goals.digest(summary["ticks"]))
    return digests[0], digests[1], out


def stopped(proc: subprocess.Popen) -> str:
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGTERM)
    return proc.communicate(timeout=30)[0]


def wiggle_ticks(out: Path) -> list[int]:
    """The ticks whose goal took Wiggle's pull: record n holds the pulls of tick n-1."""
    records = load(out / "knowledge.arm0.msgpack", logging.getLogger("test"))
    ticks = []
    for record in records:
        pulls = dict(zip(record.pull_names, record.pull_mm, strict=True))
        if "wiggle" in pulls:
            assert pulls["wiggle"] == WIGGLE_PULL_MM, record.tick
            ticks.append(record.tick - 1)
    return ticks


def join_tick(log: str) -> int:
    found = re.search(r"joins the lockstep at tick (\d+)", log)
    assert found, log
    return int(found.group(1))


def test_the_readme_wiggle_joins_a_running_episode_at_the_tick_every_stage_agreed(
        network, mylab, tmp_path):
    """Started once tick 50 has been handled, without --wait-for and without --join-at: it
    asks every stage, joins some ticks ahead, and its pull is in every goal from then on;
    the episode ends as usual (exit 0, a summary)."""
    _, client = network
    clock = Clock(client)
    out = tmp_path / "arm"
    launcher = arm(network, out, "--set", "controller.rotations=2")
    try:
        clock.reaches(50)
        joiner = wiggle(network, mylab, tmp_path / "wiggle")
        summary = ended(launcher, out)
    finally:
        clock.close()
        launcher.kill()
    log = stopped(joiner)
    joined = join_tick(log)
    assert 50 < joined < summary["ticks"] - 1, log
    assert wiggle_ticks(out) == list(range(joined, summary["ticks"] - 1))
    assert "waiting" not in (out / "logs" / "arbiter.log").read_text()


def test_the_same_join_tick_gives_the_same_goals_quiet_and_beside_a_cpu_hog(
        network, mylab, tmp_path):
    """`--join-at 400`, asked while the arm runs its first ticks: the goals of the two
    episodes are the same bytes, Wiggle's pull in those from tick 400 on only; an ask for a
    tick the arm has handled already is refused, naming the stage and its tick."""
    _, client = network
    digests = []
    for hog in (False, True):
        out = tmp_path / f"hog-{hog}"
        goals = Goals(client)
        with cpu_hog() if hog else contextlib.nullcontext():
            launcher = arm(network, out)
            try:
                joiner = wiggle(network, mylab, tmp_path / f"wiggle-{hog}", "--join-at", "400")
                summary = ended(launcher, out)
            finally:
                launcher.kill()
        log = stopped(joiner)
        assert join_tick(log) == 400, log
        assert wiggle_ticks(out) == list(range(400, summary["ticks"] - 1))
        digests.append(goals.digest(summary["ticks"]))
    assert digests[0] == digests[1]

    clock = Clock(client)
    out = tmp_path / "late"
    launcher = arm(network, out)
    try:
        clock.reaches(100)
        late = wiggle(network, mylab, tmp_path / "wiggle-late", "--join-at", "20")
        log = late.communicate(timeout=60)[0]
        summary = ended(launcher, out)
    finally:
        clock.close()
        launcher.kill()
    assert late.returncode == 2, log
    assert re.search(r"cannot join the lockstep at tick 20 \(--join-at\): [a-z_, ]+ handled "
                     r"tick \d+ already", log), log
    assert wiggle_ticks(out) == [] and summary["ticks"] > 400


def test_a_wiggle_stopped_with_ctrl_c_leaves_and_the_episode_goes_on_without_it(
        network, mylab, tmp_path):
    """The README's second launcher (`--only "" --add mylab.wiggle`), stopped with one
    SIGINT, as Ctrl-C sends it, once Wiggle has taken part for 50 ticks: Wiggle says it
    leaves from the tick after its newest, the arm's goals take its pull up to there and
    never after, and the episode ends with exit 0."""
    endpoint, client = network
    clock = Clock(client)
    out = tmp_path / "arm"
    launcher = arm(network, out, "--set", "controller.rotations=2")
    second = None
    try:
        clock.reaches(50)
        second = second_machine(
            [sys.executable, str(ROOT / "launch.py"), "--sim", "--connect", endpoint, "--only",
             "", "--add", "mylab.wiggle", "--out", str(tmp_path / "second")], mylab)
        wiggle_log = tmp_path / "second" / "logs" / "wiggle.log"
        joined = join_tick_when_logged(wiggle_log)
        # clock tick n comes after the step on tick n-1's goal, which held Wiggle's pull of
        # n-1: at joined + 51 it has surely taken part in ticks joined..joined + 50
        clock.reaches(joined + 51)
        second.send_signal(signal.SIGINT)
        assert second.wait(30) == 0, second.communicate()[0]
        summary = ended(launcher, out)
    finally:
        clock.close()
        launcher.kill()
        if second is not None:
            second.kill()
    ticks = wiggle_ticks(out)
    assert ticks == list(range(joined, ticks[-1] + 1)), ticks
    assert joined + 50 <= ticks[-1] < summary["ticks"] - 100, (ticks[-1], summary["ticks"])


def join_tick_when_logged(log: Path, timeout_s: float = 60.0) -> int:
    wait_for(lambda: log.exists() and "joins the lockstep" in log.read_text(), timeout_s,
             f"the join in {log}")
    return join_tick(log.read_text())


def test_a_source_forged_on_a_remote_agents_own_key_changes_no_byte(network, tmp_path):
    """While Wiggle (from tick 0) takes part, a stranger puts on Wiggle's own `pull/wiggle`
    pulls of ticks 50-449 whose attachment names bend, as if bend had sent them there: a
    stage hears a member only on its own keys, so each is dropped and counted, bend's real
    pull takes its place, and the goals are those of the undisturbed episode."""
    _, client = network

    def forge(_: Path) -> None:
        for tick in range(50, 450):
            client.put(keys.pull("wiggle").on("arm0"),
                       encode(Pull(t=0.02 * tick, tick=tick, pull_mm=(9.0,) * 9)),
                       attachment=source_attachment("bend", 0, {"pull/bend": 1}))

    clean, forged, out = undisturbed_and_disturbed(
        network, tmp_path, forge, "--add", "tests.fixtures.wiggle", at_tick=0)
    assert forged == clean
    arbiter = (out / "logs" / "arbiter.log").read_text()
    assert "its source names bend, which sends nothing on it" in arbiter
    assert "waiting" not in arbiter


@pytest.mark.parametrize("drop_lost", [False, True])
def test_a_remote_agent_lost_without_a_word_is_named_or_dropped(network, mylab, tmp_path,
                                                                drop_lost):
    """The README's Wiggle, SIGKILLed 50 ticks after it joined and not resumed: the stages
    wait for it, and after --stall the launcher ends the run naming the agent, its host and
    the command that starts it again; with --drop-lost it has the stages let go of it, and
    the episode ends with exit 0, its summary naming the member lost and the tick."""
    _, client = network
    clock = Clock(client)
    out = tmp_path / "arm"
    flags = ("--stall", "3", "--set", "controller.rotations=2",
             *(("--drop-lost",) if drop_lost else ()))
    launcher = arm(network, out, *flags)
    try:
        clock.reaches(50)
        joiner = wiggle(network, mylab, tmp_path / "wiggle")
        joined = join_tick_when_logged_of(joiner)
        clock.reaches(joined + 50)
        joiner.kill()
        stdout = launcher.communicate(timeout=120)[0]
    finally:
        clock.close()
        launcher.kill()
    if not drop_lost:
        assert launcher.returncode == 1, stdout
        assert re.search(rf"the lockstep stalled: .*wiggle \(pid {joiner.pid} on host \S+\) is "
                         r"gone without a word: start it again there with `python -m "
                         r"mylab\.wiggle --connect \S+ --run-dir \S+ --resume`", stdout), stdout
        assert not (out / "summary.json").exists()
        return
    assert launcher.returncode == 0, stdout
    summary = json.loads((out / "summary.json").read_text())
    ((lost,),) = [summary["lost_members"]]
    assert lost["agent"] == "wiggle" and joined + 50 <= lost["tick"] < summary["ticks"], lost
    assert f"wiggle dropped from the lockstep at tick {lost['tick']} (--drop-lost)" in stdout
    ticks = wiggle_ticks(out)
    assert ticks == list(range(joined, lost["tick"])), (ticks[-3:], lost)


def join_tick_when_logged_of(proc: subprocess.Popen, timeout_s: float = 60.0) -> int:
    """The join tick a running agent logs, read from its output as it comes."""
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    wait_for(lambda: any("joins the lockstep" in line for line in lines), timeout_s,
             "the agent's join")
    return join_tick("".join(lines))


def test_a_joining_launcher_whose_router_is_gone_says_so_and_exits(mylab, tmp_path):
    """The arm's launcher, with its router, killed under a second launcher that joined it:
    the second says the router is gone, waits --stall seconds for it, then exits 1 saying
    what to check, its agent stopped."""
    endpoint = free_endpoint()
    first = subprocess.Popen(
        [sys.executable, "launch.py", "--sim", "--listen", endpoint, "--out",
         str(tmp_path / "arm"), "--quiet", "--no-figure", *SHORT, "--set",
         "controller.rotations=50"], cwd=ROOT, text=True, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT)
    second = second_machine(
        [sys.executable, str(ROOT / "launch.py"), "--sim", "--connect", endpoint, "--only",
         "", "--add", "mylab.wiggle", "--stall", "3", "--out", str(tmp_path / "second")], mylab)
    try:
        wait_for(lambda: (tmp_path / "second" / "logs" / "wiggle.log").exists() and "joins the "
                 "lockstep" in (tmp_path / "second" / "logs" / "wiggle.log").read_text(), 60,
                 "wiggle's join")
        first.kill()
        stdout = second.communicate(timeout=60)[0]
    finally:
        first.kill()
        second.kill()
    assert second.returncode == 1, stdout
    assert f"the router at {endpoint} is gone; waiting 3 s" in stdout
    assert f"the router at {endpoint} has been gone for 3 s" in stdout


def test_an_agent_whose_router_is_gone_says_so_and_when_it_is_back(mylab, tmp_path):
    """The README's Wiggle run on its own, joined to a router that then closes, and opens
    again on the same endpoint (as a resumed launcher's would): Wiggle says the router is
    gone and that it waits, then that it is back; Ctrl-C stops it with exit 0."""
    endpoint = free_endpoint()
    router = bus.open_router(endpoint)
    wiggle = second_machine([sys.executable, "-m", "mylab.wiggle", "--connect", endpoint,
                             "--run-dir", str(tmp_path)], mylab)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(wiggle.stdout), daemon=True).start()

    def said(text: str) -> Callable[[], bool]:
        return lambda: any(text in line for line in lines)

    try:
        wait_for(said("wiggle live on"), 60, "wiggle live")
        router.close()
        wait_for(said(f"the router at {endpoint} is gone; waiting for it to come back"), 30,
                 "wiggle saying the router is gone")
        router = bus.open_router(endpoint)
        wait_for(said(f"the router at {endpoint} is back"), 60, "wiggle saying it is back")
        wiggle.send_signal(signal.SIGINT)
        assert wiggle.wait(30) == 0, "".join(lines)
    finally:
        router.close()


FLOOD_S = 3.0


def test_a_flood_on_a_remote_agents_own_key_leaves_no_memory_behind_nor_a_byte_changed(
        network, tmp_path):
    """While Wiggle takes part, a stranger puts valid pulls of no tick on `pull/wiggle` as
    fast as one session can for 3 s (each delivered: congestion control BLOCK): every stage
    drops and counts them, and the goals are those of the undisturbed episode; the arbiter
    and the knowledge agent end within 20% of their memory before the flood. (Their inbox's
    bound is shown on a slow agent: tests/tendril/test_agent.py.)"""
    _, client = network
    memory: dict[str, dict[str, float]] = {}

    def flood(out: Path) -> None:
        pids = started_pids(out, ("arbiter", "knowledge"))
        memory["before"] = {name: rss_mb(pid) for name, pid in pids.items()}
        pull = encode(Pull(pull_mm=(2.0,) * 9))
        publisher = client.declare_publisher(keys.pull("wiggle").on("arm0"),
                                             congestion_control=BLOCK)
        end = time.monotonic() + FLOOD_S
        while time.monotonic() < end:
            for _ in range(1000):
                publisher.put(pull)
        publisher.undeclare()
        time.sleep(0.5)  # what was on the way
        memory["after"] = {name: rss_mb(pid) for name, pid in pids.items()}

    clean, flooded, out = undisturbed_and_disturbed(
        network, tmp_path, flood, "--add", "tests.fixtures.wiggle", "--set",
        "controller.rotations=2")
    assert flooded == clean
    for name in ("arbiter", "knowledge"):
        assert memory["after"][name] <= 1.2 * memory["before"][name], memory
    assert "drives no stage" in (out / "logs" / "arbiter.log").read_text()


def test_a_remote_agent_behind_a_slow_link_changes_no_byte(network, mylab, tmp_path):
    """The README's Wiggle as a client whose link to the router is delayed 5 ms each way
    (benchmarks/delay_proxy.py), held for from tick 0 (--wait-for): the episode is slower
    by what the delay dictates, and its goals are those of Wiggle on the loopback."""
    endpoint, client = network
    digests = []
    for delay_ms in (0.0, 5.0):
        proxy = DelayProxy(parse_endpoint(endpoint), delay_ms / 1000.0)
        out = tmp_path / f"delay-{delay_ms:g}"
        goals = Goals(client)
        joiner = wiggle(network, mylab, tmp_path / f"wiggle-{delay_ms:g}", "--mode", "client",
                        connect=proxy.endpoint)
        launcher = arm(network, out, "--wait-for", "wiggle")
        try:
            summary = ended(launcher, out)
        finally:
            launcher.kill()
            stopped(joiner)
            proxy.close()
        assert wiggle_ticks(out) == list(range(summary["ticks"] - 1))
        if delay_ms:  # a tick waits for a round trip to Wiggle: load only makes it slower
            assert summary["ticks"] / summary["wall_s"] <= 1000.0 / (2 * delay_ms), summary
        digests.append(goals.digest(summary["ticks"]))
    assert digests[0] == digests[1]


def test_tick_0_held_for_an_agent_that_never_comes_says_so_then_gives_up(network, tmp_path):
    """`--wait-for` with a name no agent has (mistyped, or its launcher never started): the
    launcher says every 10 s what tick 0 waits for and what is live, and after --stall
    seconds exits 1 naming it and how to look (it held tick 0 silently and for ever)."""
    launcher = arm(network, tmp_path / "out", "--wait-for", "wigle", "--stall", "14")
    output = launcher.communicate(timeout=120)[0]
    assert launcher.returncode == 1, output
    waits = [line for line in output.splitlines() if "tick 0 waits for wigle" in line]
    assert len(waits) == 1 and "(--wait-for), not live after 10 s; live: " in waits[0], output
    assert "circumnutation" in waits[0]
    assert "tick 0 waited 14 s (--stall) for wigle (--wait-for), never live" in output
    assert f"tendril agents --connect {network[0]}" in output
