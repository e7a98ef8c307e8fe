"""Whole episodes on the physical simulator (`launch.py --sim --physics mujoco`): real
router, every agent a process, the Rerun bridge saving; the same seed gives the same goals
byte for byte, quiet and beside a CPU hog; the bridge draws the MuJoCo arm as it draws the
kinematic one."""

from __future__ import annotations

import pytest

from agents import rerun_bridge as rb
from tests.agents.test_rerun_bridge import read
from tests.test_lockstep import episode, network  # noqa: F401  (the module's router)

pytestmark = pytest.mark.timeout(900)

PHYSICAL = ("--physics", "mujoco", "--seed", "3")
LINKS = 6 * 2
"""The MuJoCo arm's links at the defaults: 2 per activation unit (mujoco.links_per_unit)."""


def test_a_physical_episode_is_byte_identical_quiet_and_beside_a_cpu_hog(network, tmp_path):  # noqa: F811
    """The full default episode: the whole circumnutation, then the reaching. Its goals are
    the same bytes beside a busy loop on every core; it ends near the target (the reached
    flag as the 5 mm criterion says, docs/physics.md reports the distance); the bridge's
    recording has the arm's backbone as the MuJoCo links' 13 points with its 7 plates, the
    target, the sensors' rays and cones, as for the kinematic arm."""
    quiet, quiet_goals, _ = episode(network, tmp_path, "quiet", *PHYSICAL)
    loaded, loaded_goals, _ = episode(network, tmp_path, "hog", *PHYSICAL, hog=True)
    print(f"physical episode: {quiet}")
    assert loaded == quiet
    assert loaded_goals == quiet_goals
    assert quiet["ticks"] > 1800 and quiet["failure"] == ""
    assert quiet["best_sensed_mm"] is not None
    assert quiet["final_distance_mm"] < 10.0
    assert quiet["reached"] is (quiet["final_distance_mm"] <= 5.0)
    rows = read(tmp_path / "quiet" / rb.RECORDING)
    drawn = {rb.TRUTH_BACKBONE, rb.TRUTH_DISCS, rb.MODEL_BACKBONE, rb.MODEL_DISCS, rb.TARGETS,
             rb.RAYS, rb.CONES, rb.TIP_TRUTH, rb.DISTANCE}
    assert drawn <= rows.keys(), sorted(drawn - rows.keys())
    backbone = next(r for r in rows[rb.TRUTH_BACKBONE] if "tick" in r)["LineStrips3D:strips"]
    assert len(backbone[0]) == LINKS + 1
    plates = next(r for r in rows[rb.TRUTH_DISCS] if "tick" in r)["LineStrips3D:strips"]
    assert len(plates) == 7
