"""Tropism's growth (`controller.reach_goal = "best_record"`, `controller.growth`,
agents/reach.py): from the best record the bend steps toward the surface the exploration
sensed, each step bringing the arm model's body, held against the resistance, nearer to
it, until it touches or no neighbouring bend comes nearer. Seed 13 of the default
episode, where growing while the tip sensor's range fell left the arm 6.8 mm off (the
range fell as the tip turned toward the target while the body drew away). Through the
real launcher, router and agents in lockstep; run twice, once beside a CPU hog: the
knowledge bases are the same bytes."""

from __future__ import annotations

import itertools
import json
import logging
import math

import pytest

from agents.surface import PLAN_DIRECTIONS, SensedSurface, held_backbone, sensed_points
from tendril import config
from tendril.knowledge_store import knowledge_path, load
from tests.conftest import sim_episode

pytestmark = pytest.mark.timeout(600)

EPISODE = ("--seed", "13", "--set", "controller.reach_goal=best_record", "--compose", "all",
           "--without", "rerun_bridge", "--no-figure", "--quiet")


def test_growth_steps_the_body_nearer_the_sensed_surface_and_reaches(tmp_path):
    quiet = sim_episode(tmp_path / "quiet", *EPISODE)
    loaded = sim_episode(tmp_path / "hog", *EPISODE, hog=True)
    stored = knowledge_path(quiet, "arm0")
    assert stored.read_bytes() == knowledge_path(loaded, "arm0").read_bytes()
    summary = json.loads((quiet / "summary.json").read_text())
    cfg = config.load(quiet / "config.toml")
    c = cfg.controller
    assert summary["reached"] and summary["final_distance_mm"] <= c.contact_mm, summary

    records = load(stored, logging.getLogger("test"))
    surface = SensedSurface(sensed_points([r for r in records if r.phase == "explore"],
                                          cfg.robot, cfg.sensors), cfg.robot)
    reaching = [(r.direction_rad, r.amplitude_mm) for r in records if r.bend_source == "reach"]
    held = reaching[c.approach_steps:]  # the best record held, then grown
    bends = [b for i, b in enumerate(held) if i == 0 or b != held[i - 1]]
    assert len(bends) >= 3, bends  # two steps grown at least

    def clearance_mm(bend: tuple[float, float]) -> float:
        return float(surface.clearance_mm(held_backbone(*bend, cfg)))

    clearances = [clearance_mm(b) for b in bends]
    assert all(b < a for a, b in itertools.pairwise(clearances)), clearances
    for (d0, a0), (d1, a1) in itertools.pairwise(bends):  # one step at a time
        turned = abs(math.remainder(d1 - d0, 2 * math.pi)) * PLAN_DIRECTIONS / (2 * math.pi)
        grown = abs(a1 - a0) / c.growth_step_mm
        assert sorted((round(turned, 6), round(grown, 6))) == [0.0, 1.0]
    direction, amplitude = bends[-1]
    turn = 2 * math.pi / PLAN_DIRECTIONS
    neighbours = [(direction + turn, amplitude), (direction - turn, amplitude),
                  (direction, amplitude + c.growth_step_mm),
                  (direction, amplitude - c.growth_step_mm)]
    assert clearances[-1] <= 0.0 or min(map(clearance_mm, neighbours)) >= clearances[-1]
