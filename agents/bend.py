"""Primitive behaviour (i), bending in a principal direction (paper III.A).

"A triad of radially arranged flexible actuators can generate six principal
directions of bending ... activating a single tendon in the proximal modular
section, as well as, the corresponding tendons of the remaining distal modular
sections that share a common actuation route, or ... two adjacent tendons."

A command (direction, amplitude) shortens, in every section, the segments of the
routes facing the direction, by `amplitude * (cos(direction - beta_k) - min_k cos(...))
/ 1.5`: the pure bend of that direction with no antagonist pulled. At a route's angle
that is one tendon; at the bisector of two routes, those two, equally; in between
it blends continuously. Distal sections shorten in proportion to their tendon
offset, so that every section bends through the same angle, and the routing model
turns segment shortenings into motor pulls (`tendril.kinematics`).
"""

from __future__ import annotations

import numpy as np

from tendril import keys, kinematics
from tendril.agent import Agent, on
from tendril.config import Robot
from tendril.messages import BendCmd, Pull

PEAK = 1.5
"""max_k cos(phi - beta_k) - min_k cos(phi - beta_k) at a principal direction of one
tendon (1 - (-1/2)) and of two (1/2 - (-1)): the amplitude is the largest shortening."""


def agonist_shortening(direction_rad: float, amplitude_mm: float, robot: Robot) -> np.ndarray:
    """(S, 3) segment shortenings of the bend `direction_rad` whose proximal agonist
    segment shortens by `amplitude_mm` at the principal directions."""
    cosines = np.cos(direction_rad - np.asarray(robot.route_angle_rad))
    pattern = (cosines - cosines.min()) / PEAK
    scale = np.asarray(robot.tendon_offset_mm) / robot.tendon_offset_mm[0]
    return max(amplitude_mm, 0.0) * scale[:, None] * pattern[None, :]


def agonist_pulls(direction_rad: float, amplitude_mm: float, robot: Robot) -> np.ndarray:
    """(9,) motor pulls of the bend: the shortenings routed through the sections."""
    shortening = agonist_shortening(direction_rad, amplitude_mm, robot)
    return kinematics.pulls_for_segments(robot.section_length_mm - shortening, robot)


def bend_of(pull_mm: np.ndarray, robot: Robot) -> tuple[float, float]:
    """(direction_rad, amplitude_mm) of the bend whose agonist pulls are `pull_mm`: the
    inverse of `agonist_pulls`, read off the proximal section, where the shortenings
    s_k sum, along their routes, to the amplitude in the bend's direction:
    sum_k s_k (cos beta_k, sin beta_k) = amplitude (cos phi, sin phi)."""
    shortening = robot.section_length_mm - kinematics.segment_lengths(pull_mm, robot)[0]
    beta = np.asarray(robot.route_angle_rad)
    x, y = shortening @ np.cos(beta), shortening @ np.sin(beta)
    return float(np.arctan2(y, x)) % (2.0 * np.pi), float(np.hypot(x, y))


class Bend(Agent):
    """Primitive: turn each bend/cmd into the agonist pulls of that bend (pull/bend)."""

    @on(keys.BEND_CMD, out=keys.pull("bend"))
    def bend(self, cmd: BendCmd) -> Pull:
        return Pull(pull_mm=agonist_pulls(cmd.direction_rad, cmd.amplitude_mm, self.cfg.robot))


if __name__ == "__main__":
    Bend.main()
