"""Same seed, same episode: whatever the machine's load, the order messages come in, or a
message lost on the way (docs/protocol.md, Lockstep). Real router, every agent a process;
each episode's per-tick `motor/goal` stream is hashed and compared byte for byte."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import re
import subprocess
import sys
import threading

import msgpack
import pytest
import zenoh

from tendril import bus, keys
from tendril.knowledge_store import load
from tendril.messages import EpisodeResult, MotorGoal, encode
from tests.conftest import ROOT, cpu_hog, free_endpoint

pytestmark = pytest.mark.timeout(900)

SHORT = ("--seed", "5", "--set", "controller.rotations=1", "--without", "rerun_bridge")
"""A shorter episode (1 rotation, 300 ticks of exploration, then the reaching)."""
EXPLORED = 300


class Goals:
    """Every `motor/goal` payload heard, per tick."""

    def __init__(self, session) -> None:
        self.per_tick: dict[int, set[bytes]] = {}
        self.lock = threading.Lock()
        self.subscriber = session.declare_subscriber(
            keys.MOTOR_GOAL.on("arm0"), zenoh.handlers.Callback(self.keep, indirect=False))

    def keep(self, sample) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            self.per_tick.setdefault(msgpack.unpackb(payload)["tick"], set()).add(payload)

    def digest(self, ticks: int) -> str:
        """sha256 of the goals of the episode's ticks 0..ticks-1 (the state of its last tick
        came of the goal before), in order; each tick must have had exactly one goal
        (copies sent again are the same bytes)."""
        self.subscriber.undeclare()
        h = hashlib.sha256()
        for tick in range(ticks):
            payloads = self.per_tick.get(tick, set())
            assert len(payloads) == 1, f"tick {tick}: {len(payloads)} different goals"
            h.update(next(iter(payloads)))
        return h.hexdigest()


def episode(network, tmp_path, name: str, *args: str, hog: bool = False,
            clean: bool = True) -> tuple[dict, str, str]:
    """(summary without wall_s, digest of the goal stream, launcher output) of one episode.
    A `clean` one (nothing lost, no stray message) needs no tick sent again, and no stage
    ever drops a message for coming after its tick: each knew all its members from the
    first tick."""
    endpoint, client = network
    goals = Goals(client)
    out = tmp_path / name
    cmd = [sys.executable, "launch.py", "--sim", "--connect", endpoint, "--out", str(out),
           "--timeout", "600", "--quiet", "--no-figure", *args]
    with cpu_hog() if hog else contextlib.nullcontext():
        run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=700)
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((out / "summary.json").read_text())
    summary.pop("wall_s")
    if clean:
        logs = {p.stem: p.read_text() for p in (out / "logs").glob("*.log")}
        assert "sending it again" not in "".join(logs.values()), logs
        for agent, text in logs.items():
            assert "dropped payload" not in text, (agent, text)
    return summary, goals.digest(summary["ticks"]), run.stdout


BASELINES: dict[str, tuple[dict, str]] = {}


@pytest.mark.parametrize("strategy", ["off", "constant", "proportional"])
def test_the_same_seed_gives_byte_identical_goals_quiet_and_beside_a_cpu_hog(
        network, tmp_path, strategy):
    quiet, quiet_goals, _ = episode(network, tmp_path, "quiet", *SHORT, "--strategy", strategy)
    loaded, loaded_goals, _ = episode(network, tmp_path, "hog", *SHORT, "--strategy", strategy,
                                      hog=True)
    assert quiet["ticks"] > EXPLORED and quiet["best_sensed_mm"] is not None
    assert loaded == quiet
    assert loaded_goals == quiet_goals
    BASELINES[strategy] = (quiet, quiet_goals)


def test_composed_agents_give_the_goals_of_separate_processes_byte_for_byte(network,
                                                                         tmp_path):
    """`--compose all`: the simulator and the six behaviours in one process, handing each
    other their messages at once; the same episode as one process per agent, quiet and
    beside a CPU hog. The goals are heard on Zenoh: composed agents still publish there."""
    if "proportional" not in BASELINES:
        BASELINES["proportional"] = episode(network, tmp_path, "separate", *SHORT)[:2]
    separate, separate_goals = BASELINES["proportional"]
    for hog in (False, True):
        composed, composed_goals, out = episode(network, tmp_path, f"composed-{hog}", *SHORT,
                                                "--compose", "all", hog=hog)
        assert "started composed (circumnutation, bend, resist, knowledge, reach, arbiter, " \
               "sim)" in out
        assert composed == separate
        assert composed_goals == separate_goals


LOSSES = ",".join([
    "arbiter:motor/goal@50",              # the loop's goal: the simulator sends tick 50 again
    "sim:sensor/proximity@100",           # a reading
    "bend:pull/bend@150",                 # a behaviour's pull
    "reach:tick/reach@200",               # a stage's word that it sent nothing
    "circumnutation:bend/cmd@250",        # an exploration command
    f"circumnutation:phase@{EXPLORED}",   # the end of the exploration
    f"reach:resist/mode@{EXPLORED + 1}",  # the resistance switched on
    f"resist:pull/resist@{EXPLORED + 50}",  # the antagonists' pull
])


def test_messages_lost_on_the_way_heal_into_the_same_episode(network, tmp_path):
    """Each chosen message's first sending is left out (launch.py --drop): the stages wait,
    the simulator sends its tick again, every stage sends again what it sent, and the
    episode is the same, byte for byte, as the loss-free one."""
    if "proportional" not in BASELINES:
        BASELINES["proportional"] = episode(network, tmp_path, "clean", *SHORT)[:2]
    clean, clean_goals = BASELINES["proportional"]
    lossy, lossy_goals, _ = episode(
        network, tmp_path, "lossy", *SHORT, "--set", "arbiter.lockstep_timeout_s=0.3",
        "--drop", LOSSES, clean=False)
    logs = (tmp_path / "lossy" / "logs")
    assert "sending it again" in (logs / "sim.log").read_text()  # the losses were made
    for stage, what in (("resist", "reach on resist/mode"), ("reach", "circumnutation on phase"),
                        ("bend", "reach on bend/cmd (nothing yet)")):
        assert re.search(rf"WARNING tick \d+: waiting .*{re.escape(what)}",
                         (logs / f"{stage}.log").read_text()), (stage, what)
    assert lossy == clean
    assert lossy_goals == clean_goals


README_AGENT = re.compile(r"```python\n(from tendril import keys\n.*?class Wiggle.*?)```",
                          re.DOTALL)


def test_the_readme_wiggle_joins_from_a_second_launcher_and_pulls_every_tick(network,
                                                                             tmp_path):
    """The README's example, copied verbatim, run by a second launcher with --connect: a
    whole episode at the normal rate, its 1 mm in the pulls behind every tick's goal."""
    endpoint, _ = network
    (tmp_path / "mylab").mkdir()
    (tmp_path / "mylab" / "__init__.py").write_text("")
    code = README_AGENT.search((ROOT / "README.md").read_text()).group(1)
    (tmp_path / "mylab" / "wiggle.py").write_text(code)
    second = subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "--sim", "--connect",
                               endpoint, "--only", "", "--add", "mylab.wiggle",
                               "--episodes", "0", "--out", str(tmp_path / "second")],
                              cwd=tmp_path, text=True, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT)
    try:
        summary, _, stdout = episode(network, tmp_path, "first", *SHORT, "--wait-for", "wiggle")
        records = load(tmp_path / "first" / "knowledge.arm0.msgpack", logging.getLogger("test"))
    finally:
        second.terminate()
        second_out = second.communicate(timeout=30)[0]
    assert summary["ticks"] > EXPLORED and summary["best_sensed_mm"] is not None, stdout
    assert "waiting" not in (tmp_path / "first" / "logs" / "arbiter.log").read_text()
    assert len(records) >= summary["ticks"]
    for record in records[1:summary["ticks"]]:  # record n: the pulls of tick n-1
        pulls = dict(zip(record.pull_names, record.pull_mm, strict=True))
        assert pulls["wiggle"] == (1.0,) + (0.0,) * 8, (record.tick, second_out)
    assert set(pulls) == {"bend", "resist", "wiggle"}


def test_an_agent_that_sends_only_from_a_timer_is_waited_for_by_nobody(tmp_path):
    """An agent that publishes pull/stuck only from a timer sends on no key in its ticks:
    it joins as a member of no stage, the episode runs to its end, and the arbiter drops
    and counts its pulls of no tick."""
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--listen", free_endpoint(),
                          "--out", str(tmp_path / "stuck"), "--quiet", "--stall", "5",
                          *SHORT, "--no-figure", "--add", "tests.fixtures.stuck"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout
    assert (tmp_path / "stuck" / "summary.json").exists()
    arbiter = (tmp_path / "stuck" / "logs" / "arbiter.log").read_text()
    assert "waiting" not in arbiter and "dropped payload" in arbiter


def test_a_goal_of_no_tick_never_drives_the_lockstep(network, tmp_path):
    """Goals of tick -1 (a tool, or a behaviour that forgot its tick) published all through
    an episode: the simulator never takes one, and the episode is the clean one."""
    _, client = network
    if "proportional" not in BASELINES:
        BASELINES["proportional"] = episode(network, tmp_path, "clean", *SHORT)[:2]
    clean, clean_goals = BASELINES["proportional"]
    stray = client.declare_publisher(keys.MOTOR_GOAL.on("arm0"))
    stop = threading.Event()

    def spam():
        while not stop.wait(0.01):
            stray.put(encode(MotorGoal(t=0.0, tick=-1, pull_mm=(30.0,) * 9)))

    thread = threading.Thread(target=spam, daemon=True)
    thread.start()
    try:
        summary, goals, _ = episode(network, tmp_path, "stray", *SHORT, clean=False)
    finally:
        stop.set()
        thread.join()
        stray.undeclare()
    assert summary == clean and goals == clean_goals


def test_a_result_of_no_tick_is_no_valid_episode(launch, tmp_path):
    """A lockstep episode whose result says 0 ticks (here sent from outside, as a reach
    that never got a tick would) is an error: exit 1, no summary."""
    endpoint = free_endpoint()
    launcher = launch("--sim", "--listen", endpoint, "--out", str(tmp_path / "none"),
                      "--without", "reach,rerun_bridge", "--quiet")
    launcher.wait_line("agents live", timeout_s=60)
    session = bus.open_session(endpoint, "client")
    try:
        session.put(keys.EPISODE_RESULT.on("arm0"), encode(EpisodeResult(
            strategy="proportional", reached=True, best_sensed_mm=None,
            final_distance_mm=None, ticks=0, wall_s=0.0)))
        assert launcher.wait(30) == 1
    finally:
        session.close()
    assert "the episode ended after 0 lockstep ticks: no valid result" in launcher.output()
    assert not (tmp_path / "none" / "summary.json").exists()
