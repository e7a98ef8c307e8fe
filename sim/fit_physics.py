"""Fit the physical arm's friction to the paper's characterisation (section IV.A, Fig. 4), and
report the rest (docs/physics.md).

Prints each trial, the fitted value, and what the paper's facts come to; exits 0."""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.bend import agonist_pulls
from sim.mujoco_arm import PhysicalArm
from tendril import config
from tendril.config import Config

TARGET_LOOP_FRACTION = 0.03
"""Assumption for "low hysteresis": the loop is 3% of the tip's travel wide (3.4 mm of the
114 mm the tip travels in x), a loop drawn in Fig. 4A would hardly show."""
PAPER_BEND_DEG = 60.0
"""The bending angle at the largest bend (paper IV.A)."""
SWEEP_STEPS = 10
HOLD_S = 1.0
RAMP_S = 0.1
BISECTIONS = 10
FRICTIONS = {"joint": ("mujoco.bend_friction_nm", "N m", 0.2),
             "hole": ("mujoco.hole_friction", "", 2.0)}
"""Each friction that opens the loop: its key, unit and the bisection's upper end (a loop
far wider than the target)."""


@dataclass(frozen=True)
class Sweep:
    amplitude_mm: NDArray[np.float64]
    """(steps + 1,) the amplitudes of the sweep, straight to the largest."""
    tip_up_mm: NDArray[np.float64]
    """(steps + 1, 3) the tip at each amplitude on the way up..."""
    tip_down_mm: NDArray[np.float64]
    """...and on the way down."""
    bend_up_deg: NDArray[np.float64]
    """(steps + 1,) the arm's bending angle (tip axis to z) on the way up..."""
    bend_down_deg: NDArray[np.float64]

    @property
    def loop_mm(self) -> float:
        """The loop's width: the largest tip distance, down against up, at one pull."""
        return float(np.linalg.norm(self.tip_down_mm - self.tip_up_mm, axis=1).max())

    @property
    def travel_mm(self) -> float:
        """How far the tip travels from straight to the largest bend, on the way up."""
        return float(np.linalg.norm(self.tip_up_mm[-1] - self.tip_up_mm[0]))

    @property
    def linearity_r2(self) -> float:
        """R^2 of a straight line through the bending angle against the amplitude (up)."""
        fit = np.polyval(np.polyfit(self.amplitude_mm, self.bend_up_deg, 1), self.amplitude_mm)
        residual = np.sum((self.bend_up_deg - fit) ** 2)
        return float(1.0 - residual / np.sum((self.bend_up_deg - self.bend_up_deg.mean()) ** 2))


def sweep(cfg: Config, steps: int = SWEEP_STEPS, hold_s: float = HOLD_S,
          direction_rad: float = 0.0) -> Sweep:
    """The arm of `cfg` bent toward `direction_rad` (route 0 by default) from straight to
    the explored largest amplitude (controller.amplitude_max_mm) and back, in `steps`
    steps, each ramped over RAMP_S and held `hold_s`, the tip and its bending angle read at
    the end of each."""
    arm = PhysicalArm(cfg)
    grid = np.linspace(0.0, cfg.controller.amplitude_max_mm, steps + 1)
    legs: dict[str, tuple[list, list]] = {}
    for leg, amplitudes in (("up", grid), ("down", grid[::-1])):
        tips, bends = [], []
        for amplitude in amplitudes:
            arm.ramp(agonist_pulls(direction_rad, amplitude, cfg.robot), RAMP_S)
            arm.step(hold_s)
            tips.append(arm.tip_mm())
            bends.append(math.degrees(math.acos(min(arm.tip_axis()[2], 1.0))))
        legs[leg] = (tips, bends)
    return Sweep(grid, np.array(legs["up"][0]), np.array(legs["down"][0][::-1]),
                 np.array(legs["up"][1]), np.array(legs["down"][1][::-1]))


def with_friction(cfg: Config, value: float, friction: str = "joint") -> Config:
    """`cfg` with `friction` (of FRICTIONS) at `value` and the other off."""
    others = {key: 0.0 for key, _, _ in FRICTIONS.values()}
    return config.override(cfg, {**others, FRICTIONS[friction][0]: value})


def fit_friction(cfg: Config, loop_fraction: float, report=print, friction: str = "joint"
                 ) -> tuple[float, Sweep]:
    """The value of `friction` (of FRICTIONS, the other off) whose sweep's loop is
    `loop_fraction` of the tip's travel, by bisection (the loop widens with the friction),
    and its sweep: the joints' (`mujoco.bend_friction_nm`, the default) or the tendons' in
    the plates' holes (`mujoco.hole_friction`, a capstan).

    The paper's characterisation of the arm (Donato et al., IV.A, Fig. 4) gives three facts,
    measured with gravity, the arm standing upward: a bending angle of "approximately 60
    degrees" at the largest bend, one that changes with a "linear trend" from the straight
    arm, and "a low hysteresis while moving back and forth along the same direction". The
    first two follow from the robot's geometry (tendon offsets, lengths) and stiffness,
    which the kinematic model shares, so they are reported, not fitted. The third has no
    figure: the stated assumption is TARGET_LOOP_FRACTION, fitted here. The other [mujoco]
    parameters have no counterpart in the paper and stay stated assumptions."""
    key, unit, high = FRICTIONS[friction]
    low = 0.0
    best: tuple[float, Sweep] | None = None
    for trial in range(BISECTIONS):
        value = (low + high) / 2
        s = sweep(with_friction(cfg, value, friction))
        fraction = s.loop_mm / s.travel_mm
        report(f"  trial {trial + 1}/{BISECTIONS}: {key} {value:.5f} {unit} -> loop "
               f"{s.loop_mm:.2f} mm, {100 * fraction:.2f}% of the travel")
        if best is None or abs(fraction - loop_fraction) < abs(
                best[1].loop_mm / best[1].travel_mm - loop_fraction):
            best = (value, s)
        low, high = (value, high) if fraction < loop_fraction else (low, value)
    assert best is not None
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.fit_physics",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--config", metavar="FILE", help="TOML config (default: the paper's values)")
    p.add_argument("--target-loop-fraction", type=float, default=TARGET_LOOP_FRACTION,
                   metavar="F", help="the hysteresis loop's width as a fraction of the tip's "
                                     f"travel (default: {TARGET_LOOP_FRACTION:g}, an assumption)")
    p.add_argument("--friction", choices=FRICTIONS, default="joint",
                   help="which friction opens the loop, the other off: the joints' (default) "
                        "or the tendons' in the plates' holes (a capstan)")
    args = p.parse_args(argv)
    cfg = config.load(args.config)
    key = FRICTIONS[args.friction][0]
    print(f"fitting {key} to a loop of {100 * args.target_loop_fraction:g}% "
          f"of the tip's travel ({SWEEP_STEPS} steps up and down, each held {HOLD_S:g} s)")
    value, fitted = fit_friction(cfg, args.target_loop_fraction, friction=args.friction)
    section, name = key.split(".")
    print(f"\nfitted: {key} = {value:.4g}  (config: "
          f"{getattr(getattr(cfg, section), name):g})")
    print(f"hysteresis: loop {fitted.loop_mm:.2f} mm of {fitted.travel_mm:.1f} mm travel; "
          f"bending angle down - up at most "
          f"{np.abs(fitted.bend_down_deg - fitted.bend_up_deg).max():.2f} deg")
    print(f"bending angle at the largest explored bend: {fitted.bend_up_deg[-1]:.1f} deg "
          f"(paper: about {PAPER_BEND_DEG:g})")
    print(f"linear trend: R^2 {fitted.linearity_r2:.4f} of bend angle against amplitude, "
          f"{np.polyfit(fitted.amplitude_mm, fitted.bend_up_deg, 1)[0]:.2f} deg/mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
