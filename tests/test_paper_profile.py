"""The paper profile (`launch.py --profile paper`, tendril/profiles/paper.toml): the paper's
controller as written, through the real launcher, router and processes in lockstep. The
reaching applies the best explored record's bending configuration as stored, through the
bending primitive, and holds it: no arm model read-back, no growth. Run twice, once
beside a CPU hog: the knowledge bases are the same bytes."""

from __future__ import annotations

import json
import logging

import pytest

from agents.knowledge import best
from tendril import config
from tendril.knowledge_store import knowledge_path, load
from tests.conftest import sim_episode

pytestmark = pytest.mark.timeout(600)

PAPER = ("--profile", "paper", "--quiet", "--no-figure")
EPISODE = ("--seed", "5", "--set", "controller.rotations=2", "--without", "rerun_bridge")


def test_the_paper_profile_applies_the_stored_best_configuration_and_holds_it(tmp_path):
    quiet = sim_episode(tmp_path / "quiet", *PAPER, *EPISODE)
    loaded = sim_episode(tmp_path / "hog", *PAPER, *EPISODE, hog=True)
    stored = knowledge_path(quiet, "arm0")
    assert stored.read_bytes() == knowledge_path(loaded, "arm0").read_bytes()
    summaries = [json.loads((out / "summary.json").read_text()) for out in (quiet, loaded)]
    for summary in summaries:
        summary.pop("wall_s")
    assert summaries[0] == summaries[1]

    cfg = config.load(quiet / "config.toml")
    c = cfg.controller
    assert (c.reach_goal, c.read_back, c.growth) == ("best_record", False, False)
    assert cfg.robot.kappa_max_per_mm == (1.0, 1.0, 1.0)  # alpha = kappa, in 1/mm

    records = load(stored, logging.getLogger("test"))
    chosen = best(records, "explore")
    reaching = [(r.direction_rad, r.amplitude_mm) for r in records if r.bend_source == "reach"]
    assert len(reaching) > c.approach_steps + c.settle_ticks
    held = reaching[c.approach_steps:]
    assert set(held) == {(chosen.direction_rad, chosen.amplitude_mm)}  # bit for bit, held
    assert max(a for _, a in reaching) <= max(chosen.amplitude_mm,
                                              reaching[0][1])  # nothing grown past it
    assert "(as stored)" in (quiet / "logs" / "reach.log").read_text()


def test_from_straight_the_stored_bend_is_replayed_from_rest(tmp_path):
    """`controller.approach_from = "straight"` (the mechanism factorial's other approach):
    the reaching lets the explored bend go to straight, then bends from straight to the
    stored configuration and holds it, bit for bit."""
    out = sim_episode(tmp_path / "straight", *PAPER, "--compose", "all", *EPISODE, "--set",
                      "controller.approach_from=straight")
    c = config.load(out / "config.toml").controller
    records = load(knowledge_path(out, "arm0"), logging.getLogger("test"))
    chosen = best(records, "explore")
    reaching = [(r.direction_rad, r.amplitude_mm) for r in records if r.bend_source == "reach"]
    letting_go = [a for _, a in reaching[:c.approach_steps]]
    assert letting_go == sorted(letting_go, reverse=True) and letting_go[-1] == 0.0
    bending = reaching[c.approach_steps:2 * c.approach_steps]
    assert {d for d, _ in bending} == {chosen.direction_rad}  # from straight, toward it
    assert [a for _, a in bending] == sorted(a for _, a in bending)
    assert set(reaching[2 * c.approach_steps:]) == {(chosen.direction_rad,
                                                     chosen.amplitude_mm)}
