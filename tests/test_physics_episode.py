"""Whole episodes on the physical simulator (`launch.py --sim --physics mujoco`): real
router, the Rerun bridge saving. The default episode reaches the default target; the same
seed gives the same goals and knowledge base byte for byte, composed and quiet, and with
every agent a process beside a CPU hog with the simulator killed mid-episode (it resumes
its MuJoCo world from its journal); the bridge draws the MuJoCo arm as it draws the
kinematic one."""

from __future__ import annotations

import os
import re
import signal

import pytest

from agents import rerun_bridge as rb
from tests.agents.test_rerun_bridge import read
from tests.conftest import cpu_hog
from tests.test_faults import Episode

pytestmark = pytest.mark.timeout(900)

PHYSICAL = ("--physics", "mujoco", "--seed", "0", "--set", "controller.rotations=6")
"""The default episode (over tests.test_faults.SHORT): seed 0, 6 rotations (1800 ticks of
exploration), then the reaching."""
LINKS = 6 * 2
"""The MuJoCo arm's links at the defaults: 2 per activation unit (mujoco.links_per_unit)."""


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> tuple[tuple[dict, str, bytes], dict]:
    """The episode undisturbed, its agents composed: (summary, goals' digest, knowledge
    base), and the bridge's recording read back."""
    out = tmp_path_factory.mktemp("physical") / "clean"
    result = Episode(out, *PHYSICAL, "--compose", "all").finish()
    return result, read(out / rb.RECORDING)


def test_a_physical_episode_reaches_the_default_target_and_is_drawn_as_the_kinematic_one(clean):
    """The default episode reaches the default target (the arm's surface within
    controller.contact_mm of it, in MuJoCo's truth), and the bridge's recording has the arm's
    backbone as the MuJoCo links' 13 points with its 7 plates, the target, the sensors' rays
    and cones."""
    (summary, _, _), rows = clean
    print(f"physical episode: {summary}")
    assert summary["ticks"] > 1800 and summary["failure"] == ""
    assert summary["best_sensed_mm"] is not None
    assert summary["reached"] is True and summary["final_distance_mm"] <= 5.0, summary
    drawn = {rb.TRUTH_BACKBONE, rb.TRUTH_DISCS, rb.MODEL_BACKBONE, rb.MODEL_DISCS, rb.TARGETS,
             rb.RAYS, rb.CONES, rb.TIP_TRUTH, rb.DISTANCE}
    assert drawn <= rows.keys(), sorted(drawn - rows.keys())
    backbone = next(r for r in rows[rb.TRUTH_BACKBONE] if "tick" in r)["LineStrips3D:strips"]
    assert len(backbone[0]) == LINKS + 1
    plates = next(r for r in rows[rb.TRUTH_DISCS] if "tick" in r)["LineStrips3D:strips"]
    assert len(plates) == 7


def test_the_physical_simulator_killed_beside_a_cpu_hog_resumes_into_the_same_episode(
        clean, tmp_path):
    """Every agent a process, beside a CPU hog (tests.conftest), SIGKILL to the simulator at
    tick 500: restarted with --resume, it replays its journal through a new MuJoCo world
    (the same goals, step for step, so the same state), and the episode is the clean,
    quiet, composed one byte for byte."""
    with cpu_hog():
        killed = Episode(tmp_path / "killed", *PHYSICAL)
        pid = killed.pid("sim")
        killed.at_tick(500)
        os.kill(pid, signal.SIGKILL)
        killed.launcher.wait_line("started sim (restart 1)", timeout_s=30)
        resumed = killed.finish()
    log = (tmp_path / "killed" / "logs" / "sim.log").read_text()
    assert re.search(r"resumed from .*journal.* entries replayed", log), log
    assert resumed == clean[0]
