"""Whole episodes through `python launch.py --sim`: real router, every agent a process."""

import json
import subprocess
import sys
from collections import Counter

import msgpack
import pytest
import zenoh

from tendril import keys
from tests.conftest import ROOT, free_endpoint

pytestmark = pytest.mark.timeout(600)  # whole episodes: a minute each on a loaded machine


def episode(tmp_path, name, *args):
    out = tmp_path / name
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--listen", free_endpoint(),
                          "--out", str(out), "--timeout", "240", "--quiet", *args],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert any(line.startswith("tendril: episode done") for line in run.stdout.splitlines())
    return json.loads((out / "summary.json").read_text()), run.stdout


def test_the_default_episode_reaches_the_target_with_proportional_resistance(tmp_path):
    summary, stdout = episode(tmp_path, "default")
    assert set(summary) == {"t", "tick", "strategy", "reached", "best_sensed_mm",
                            "final_distance_mm", "ticks", "wall_s", "failure", "episode",
                            "mode", "backend", "lockstep", "arm", "scenario",
                            "placement", "placement_index", "seed", "targets", "software"}
    assert {"python", "numpy", "scipy", "mujoco"} <= set(summary["software"])  # the builds
    assert summary["software"]["numpy"][0].isdigit()
    assert (summary["scenario"], summary["placement"], summary["seed"]) == (
        "default", "az040-r148-z251", 0)
    assert summary["strategy"] == "proportional" and summary["failure"] == ""
    assert summary["final_distance_mm"] <= 10.0, stdout
    assert summary["reached"] is (summary["final_distance_mm"] <= 5.0)
    assert summary["best_sensed_mm"] is not None
    assert summary["ticks"] > 1800  # the whole circumnutation, then the reaching


def test_an_unobservable_target_ends_not_reached(tmp_path):
    summary, _ = episode(tmp_path, "unobservable", "--scenario", "unobservable",
                         "--set", "controller.rotations=2")
    assert summary["reached"] is False
    assert summary["best_sensed_mm"] is None
    assert summary["final_distance_mm"] > 50.0


@pytest.mark.alone
def test_a_realtime_episode_explores_and_reaches_on_the_wall_clock(tmp_path):
    """As on the arm: every agent on events, the simulator stepping every 20 ms of wall
    time. Two rotations, from 67 mm away at rest."""
    summary, stdout = episode(tmp_path, "realtime", "--realtime",
                              "--set", "controller.rotations=2")
    assert summary["ticks"] == 0 and "realtime in" in stdout
    assert summary["best_sensed_mm"] is not None
    assert summary["final_distance_mm"] < 30.0, stdout


def test_resent_ticks_heal_without_multiplying_into_a_storm(router, client, tmp_path):
    """Goals lost on the way and a lockstep timeout of 0.1 s make the simulator resend
    ticks, and every stage answer the copies: still one goal a tick or so, and the episode
    ends (a stage that answered every copy of every input multiplied them round the loop,
    tick after tick, into a storm)."""
    goals: Counter[int] = Counter()
    subscriber = client.declare_subscriber(
        f"{keys.prefix('arm0')}/{keys.MOTOR_GOAL.expr}",
        zenoh.handlers.Callback(lambda s: goals.update([msgpack.unpackb(
            s.payload.to_bytes())["tick"]]), indirect=False))
    out = tmp_path / "resent"
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--connect", router,
                          "--out", str(out), "--timeout", "240", "--quiet",
                          "--set", "controller.rotations=1",
                          "--set", "arbiter.lockstep_timeout_s=0.1", "--without", "rerun_bridge",
                          "--drop", ",".join(f"arbiter:motor/goal@{n}"
                                             for n in range(50, 550, 25))],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    subscriber.undeclare()
    assert run.returncode == 0, run.stdout + run.stderr
    ticks = json.loads((out / "summary.json").read_text())["ticks"]
    resent = sum(goals.values()) - len(goals)
    assert "sending it again" in (out / "logs" / "sim.log").read_text()  # the case is made
    assert len(goals) >= ticks - 1
    assert sum(goals.values()) <= 2 * ticks, (resent, goals.most_common(3))
    assert max(goals.values()) <= 25, goals.most_common(3)
