"""Primitive behaviour (ii), resistance to bending, and abstract behaviour (ii),
enabling/disabling it (paper III.A-B, Fig. 2): the antagonists of the current bend pulled,
by a constant or a proportional restoring length."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agents.bend import bend_pattern, bend_vector
from tendril import keys, kinematics
from tendril.agent import Agent, each_tick, on
from tendril.config import Robot
from tendril.messages import MotorState, Pull, ResistMode, ResistModeName

BENT_MM = 1e-9
"""A section whose bend vector is longer than this is bent, and has antagonists."""


def antagonist_shortening(agonist: np.ndarray, mode: ResistModeName, restore_mm: float,
                          alpha: np.ndarray, route_angle_rad: Sequence[float]) -> np.ndarray:
    """(..., S, 3) restoring shortenings of the antagonists of the agonist shortenings
    (..., S, 3): each bent section's restoring length times the pattern of its opposite
    direction, alpha (..., S).

    The antagonist configuration of a section is the bending primitive's pattern of the
    opposite direction (`agents.bend.bend_pattern`): at the six principal directions the
    routes the bend leaves unpulled, equally; in between, a blend that may share a route
    with the agonists, so that the restoring bend is exactly opposite to the agonists' and
    the bend keeps its direction. The restoring length is `restore_mm` when constant, and
    `alpha_j * agonist` when proportional, with agonist the section's bend amplitude (the
    length of its bend vector, the largest agonist shortening at a principal direction).
    With alpha = 0 nothing is restored; with alpha = 1 the section shortens instead of
    bending. A section that is not bent has no antagonists and is left alone."""
    bend = bend_vector(agonist, route_angle_rad)
    amplitude = np.hypot(bend[..., 0], bend[..., 1])
    if mode == "constant":
        restore = np.full_like(amplitude, restore_mm)
    elif mode == "proportional":
        restore = alpha * amplitude
    else:
        restore = np.zeros_like(amplitude)
    opposite = bend_pattern(np.arctan2(-bend[..., 1], -bend[..., 0]), route_angle_rad)
    return np.where((amplitude > BENT_MM)[..., None], restore[..., None] * opposite, 0.0)


def antagonist_pulls(agonist_pull_mm: np.ndarray, present_pull_mm: np.ndarray,
                     mode: ResistModeName, restore_mm: float, robot: Robot) -> np.ndarray:
    """(..., 9) antagonist motor pulls for the agonist pulls of pull/bend, alpha from the
    present pulls (the arm's proprioception): `alpha_j = clip(kappa_j / kappa_max_j, 0, 1)`,
    kappa_j the curvature of section j from its own tendon lengths, equation (1)
    (docs/protocol.md, Conventions)."""
    length = robot.section_length_mm
    agonist = length - kinematics.segment_lengths(agonist_pull_mm, robot)
    alpha = kinematics.alpha(present_pull_mm, robot)
    restore = antagonist_shortening(agonist, mode, restore_mm, alpha, robot.route_angle_rad)
    return kinematics.pulls_for_segments(length - restore, robot)


SETTLE_ROUNDS = 30
"""Rounds of the fixed point in `resisted_pulls`: each contracts it by about alpha (at
most 0.22 within the reach's bends), so that 30 leave no measurable residue."""


def resisted_pulls(agonist_pull_mm: np.ndarray, mode: ResistModeName, restore_mm: float,
                   robot: Robot, max_pull_mm: float) -> np.ndarray:
    """(..., 9) the goal the arm comes to rest at under `agonist_pull_mm` and its resistance:
    the fixed point p = clip(agonist + antagonist(agonist, p), 0, max_pull_mm), alpha
    taken from the arm's own pulls p as `Resist` takes it from motor/state, and the sum
    clipped as the arbiter clips it."""
    pull = np.asarray(agonist_pull_mm, float)
    for _ in range(SETTLE_ROUNDS):
        restore = antagonist_pulls(agonist_pull_mm, pull, mode, restore_mm, robot)
        pull = np.clip(agonist_pull_mm + restore, 0.0, max_pull_mm)
    return pull


class Resist(Agent):
    """Primitive + abstract: pull the antagonists of the current bend (pull/resist)."""

    mode: ResistModeName = "off"
    restore_mm = 0.0

    @on(keys.RESIST_MODE)
    def switch(self, msg: ResistMode) -> None:
        self.mode, self.restore_mm = msg.mode, msg.restore_mm
        self.log.info("resistance %s (restore %.1f mm)", self.mode, self.restore_mm)

    @each_tick(keys.pull("bend"), keys.MOTOR_STATE, out=keys.pull("resist"))
    def restore(self, bend: Pull, state: MotorState) -> Pull:
        """The antagonists of the tick's bend: "For each configuration in (i), there will
        always be an antagonistic tendon configuration available whose activation will tend
        to bend the system in a direction opposite to (i)." The mode comes on `resist/mode`,
        alpha from `motor/state`."""
        pulls = antagonist_pulls(np.asarray(bend.pull_mm), np.asarray(state.pull_mm),
                                 self.mode, self.restore_mm, self.cfg.robot)
        return Pull(pull_mm=pulls)


if __name__ == "__main__":
    Resist.main()
