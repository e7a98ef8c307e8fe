"""The arm's workspace, sampled with the real model, and the scenario tags it implies: every
scenario's tags checked against the model (exit 1 when one is stale), or with --retag
rewritten in sim/scenarios/*.toml."""

from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import NDArray

from agents.bend import agonist_pulls
from agents.resist import resisted_pulls
from sim.scenarios import SCENARIO_DIR, Tags, available_scenarios, load_scenario, tag_placement
from tendril import kinematics
from tendril.config import Config
from tendril.messages import ResistModeName, Target

POINTS_PER_SECTION = 10


@dataclass(frozen=True)
class Workspace:
    body_points: NDArray[np.float64]
    """(N, P, 3) backbone points of every sampled configuration."""
    sensor_origins: NDArray[np.float64]
    sensor_axes: NDArray[np.float64]

    def tags(self, targets: tuple[Target, ...], cfg: Config) -> Tags:
        radius_mm = kinematics.body_radius_mm(cfg.robot, POINTS_PER_SECTION)
        return tag_placement(targets, self.body_points, radius_mm,
                             self.sensor_origins, self.sensor_axes,
                             math.radians(cfg.sensors.cone_deg) / 2,
                             cfg.controller.contact_mm, cfg.sensors.max_range_mm)


def sample_pulls(cfg: Config, directions: int = 120, amplitudes: int = 29,
                 strategy: ResistModeName = "off") -> NDArray[np.float64]:
    """(directions * amplitudes, 9) the pulls of bends toward `directions` azimuths at
    `amplitudes` levels from 0 to the reach's largest, the azimuth the slower index, under
    the resistance of `strategy`. A configuration of the workspace is a bend of the bending
    primitive (any direction, amplitudes up to `controller.reach_amplitude_max_mm`, no
    resistance); a reaching strategy's holds the same bends with that strategy's
    resistance, at rest (`agents.resist.resisted_pulls`): proportional resistance
    straightens and shortens the arm the more it bends, and so reaches less far."""
    levels = np.linspace(0.0, cfg.controller.reach_amplitude_max_mm, amplitudes)
    azimuths = 2 * math.pi * np.arange(directions) / directions
    bends = agonist_pulls(azimuths[:, None], levels[None, :], cfg.robot).reshape(-1, 9)
    if strategy == "off":
        return bends
    c = cfg.controller
    return resisted_pulls(bends, strategy, c.restore_mm, cfg.robot, cfg.motors.max_pull_mm)


@cache
def sample(cfg: Config, directions: int = 120, amplitudes: int = 29,
           strategy: ResistModeName = "off") -> Workspace:
    """The arm in the bends of `sample_pulls`, solved by `tendril.kinematics.forward`; the
    tags follow from `tag_placement` (`Workspace.tags`)."""
    pulls = sample_pulls(cfg, directions, amplitudes, strategy)
    arm = kinematics.forward(pulls, cfg.robot, cfg.sensors, POINTS_PER_SECTION)
    return Workspace(arm.backbone_mm, arm.sensor_origin_mm, arm.sensor_axis)


def retag(name: str, cfg: Config) -> list[str]:
    """Rewrite the tags of scenario `name` from the workspace; the placements changed."""
    scenario = load_scenario(name)
    text = scenario.path.read_text()
    changed = []
    blocks = re.split(r"(?m)^(?=\[\[placements\]\])", text)
    head, rest = blocks[0], blocks[1:]
    for i, (block, placement) in enumerate(zip(rest, scenario.placements, strict=True)):
        tags = sample(cfg).tags(placement.targets, cfg)
        if tags != (placement.reachable, placement.observable):
            changed.append(f"{placement.name}: reachable {tags.reachable}, "
                           f"observable {tags.observable}")
        for key, value in tags._asdict().items():
            block = re.sub(rf"(?m)^{key} = \w+", f"{key} = {str(value).lower()}", block)
        rest[i] = block
    scenario.path.write_text(head + "".join(rest))
    return changed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.workspace", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--retag", action="store_true", help=f"rewrite the tags in {SCENARIO_DIR}")
    args = p.parse_args(argv)
    cfg, stale = Config(), 0
    for name in available_scenarios():
        if args.retag:
            for line in retag(name, cfg):
                print(f"{name}: retagged {line}")
            continue
        for placement in load_scenario(name).placements:
            tags = sample(cfg).tags(placement.targets, cfg)
            ok = tags == (placement.reachable, placement.observable)
            stale += not ok
            print(f"{name:<12} {placement.name:<18} reachable {tags.reachable!s:<5} "
                  f"observable {tags.observable!s:<5} {'ok' if ok else 'STALE: run --retag'}")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
