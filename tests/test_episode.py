"""Whole episodes through `python launch.py --sim`: real router, every agent a process."""

import json
import subprocess
import sys

import pytest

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
                            "final_distance_mm", "ticks", "wall_s"}
    assert summary["strategy"] == "proportional"
    assert summary["final_distance_mm"] <= 10.0, stdout
    assert summary["reached"] is (summary["final_distance_mm"] <= 5.0)
    assert summary["best_sensed_mm"] is not None
    assert summary["ticks"] > 1800  # the whole circumnutation, then the reaching


def test_an_unobservable_target_ends_not_reached(tmp_path):
    summary, _ = episode(tmp_path, "unobservable", "--scenario", "unobservable")
    assert summary["reached"] is False
    assert summary["best_sensed_mm"] is None
    assert summary["final_distance_mm"] > 50.0


@pytest.mark.parametrize("strategy", ["constant"])
def test_the_same_seed_gives_the_same_episode(tmp_path, strategy):
    first, _ = episode(tmp_path, "a", "--seed", "5", "--strategy", strategy)
    second, _ = episode(tmp_path, "b", "--seed", "5", "--strategy", strategy)
    for summary in (first, second):
        summary.pop("wall_s")
    assert first == second
