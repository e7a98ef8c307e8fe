"""Primitive behaviour (i), bending in a principal direction (paper III.A): a command
(direction, amplitude) becomes the agonist pulls of that bend, in every section."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from tendril import keys, kinematics
from tendril.agent import Agent, on
from tendril.config import Robot
from tendril.messages import BendCmd, Pull

PEAK = 1.5
"""max_k cos(phi - beta_k) - min_k cos(phi - beta_k) at a principal direction of one
tendon (1 - (-1/2)) and of two (1/2 - (-1)): the amplitude is the largest shortening."""


def bend_pattern(direction_rad: ArrayLike, route_angle_rad: Sequence[float]) -> np.ndarray:
    """(..., 3) shortenings of the three routes that bend toward `direction_rad` with a bend
    vector of length 1 (`bend_vector`), no route lengthened and one left as it is:
    `(cos(direction - beta_k) - min_k cos(direction - beta_k)) / PEAK`, the pure bend of that
    direction with no antagonist pulled. At a route's angle that is one tendon; at the
    bisector of two routes, those two, equally; in between it blends continuously."""
    cosines = np.cos(np.asarray(direction_rad)[..., None] - np.asarray(route_angle_rad))
    return (cosines - cosines.min(axis=-1, keepdims=True)) / PEAK


def bend_vector(shortening_mm: np.ndarray, route_angle_rad: Sequence[float]) -> np.ndarray:
    """(..., 2) the bend of route shortenings s_k (..., 3): sum_k s_k (cos beta_k, sin beta_k),
    amplitude times (cos phi, sin phi) for `bend_pattern`; a shortening of every route
    alike compresses the section and adds nothing."""
    beta = np.asarray(route_angle_rad)
    return shortening_mm @ np.stack([np.cos(beta), np.sin(beta)], axis=1)


def agonist_shortening(direction_rad: ArrayLike, amplitude_mm: ArrayLike, robot: Robot
                       ) -> np.ndarray:
    """(..., S, 3) segment shortenings of the bend `direction_rad` whose proximal agonist
    segment shortens by `amplitude_mm` at the principal directions; the two broadcast
    together to the leading shape. Distal sections shorten in proportion to their tendon
    offset, so that every section bends through the same angle."""
    scale = np.asarray(robot.tendon_offset_mm) / robot.tendon_offset_mm[0]
    pattern = bend_pattern(direction_rad, robot.route_angle_rad)
    amplitude = np.maximum(amplitude_mm, 0.0)[..., None, None]
    return amplitude * scale[:, None] * pattern[..., None, :]


def agonist_pulls(direction_rad: ArrayLike, amplitude_mm: ArrayLike, robot: Robot
                  ) -> np.ndarray:
    """(..., 9) motor pulls of the bend: the shortenings routed through the sections."""
    shortening = agonist_shortening(direction_rad, amplitude_mm, robot)
    return kinematics.pulls_for_segments(robot.section_length_mm - shortening, robot)


def proximal_bend_of(pull_mm: np.ndarray, robot: Robot) -> tuple[float, float]:
    """(direction_rad, amplitude_mm) of the bend whose agonist pulls are `pull_mm`: the
    inverse of `agonist_pulls`, read off the proximal section, where the shortenings
    s_k sum, along their routes, to the amplitude in the bend's direction:
    sum_k s_k (cos beta_k, sin beta_k) = amplitude (cos phi, sin phi)."""
    shortening = robot.section_length_mm - kinematics.segment_lengths(pull_mm, robot)[0]
    x, y = bend_vector(shortening, robot.route_angle_rad)
    return float(np.arctan2(y, x)) % (2.0 * np.pi), float(np.hypot(x, y))


TIP_FIT_ITERATIONS = 12
TIP_FIT_STEP = 1e-4
"""Finite-difference step of the tip fit, in rad and mm."""
TIP_FIT_DONE = 1e-9


def bend_of(pull_mm: np.ndarray, robot: Robot) -> tuple[float, float]:
    """(direction_rad, amplitude_mm) of the bend that puts the tip where `pull_mm` puts it,
    in the arm model: the configuration the arm was in, as the bending primitive can
    command it again. Pulls of a bend give that bend back. Pulls the servos were still
    following, the distal sections behind the proximal one as the sweep turned, give the
    bend of where the tip, and the sensors with it, actually were; the proximal section
    alone (`proximal_bend_of`, the starting point of the Gauss-Newton fit) would put the
    tip up to 30 mm away."""
    tip = kinematics.forward(pull_mm, robot).tip_mm
    direction, amplitude = proximal_bend_of(pull_mm, robot)
    for _ in range(TIP_FIT_ITERATIONS):
        trials = ((direction, amplitude), (direction + TIP_FIT_STEP, amplitude),
                  (direction, amplitude + TIP_FIT_STEP))
        tips = kinematics.forward(np.array([agonist_pulls(d, a, robot) for d, a in trials]),
                                  robot).tip_mm
        jacobian = (tips[1:] - tips[0]).T / TIP_FIT_STEP
        step = np.linalg.lstsq(jacobian, tip - tips[0], rcond=1e-6)[0]
        direction, amplitude = direction + step[0], max(amplitude + step[1], 0.0)
        if np.abs(step).max() < TIP_FIT_DONE:
            break
    return float(direction) % (2.0 * np.pi), float(amplitude)


class Bend(Agent):
    """Primitive: turn each bend/cmd into the agonist pulls of that bend (pull/bend)."""

    @on(keys.BEND_CMD, out=keys.pull("bend"))
    def bend(self, cmd: BendCmd) -> Pull:
        """The bend's agonists, every section's: "A triad of radially arranged flexible
        actuators can generate six principal directions of bending ... activating a single
        tendon in the proximal modular section, as well as, the corresponding tendons of the
        remaining distal modular sections that share a common actuation route, or ... two
        adjacent tendons." The routing model turns segment shortenings into motor pulls
        (`tendril.kinematics`)."""
        return Pull(pull_mm=agonist_pulls(cmd.direction_rad, cmd.amplitude_mm, self.cfg.robot))


if __name__ == "__main__":
    Bend.main()
