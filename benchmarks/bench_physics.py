"""Benchmark of the physical simulator: simulated seconds per wall second, beside the
kinematic one's, on a circumnutation sweep (docs/physics.md).

A report, not a test: it always exits 0 (other load on the machine shows in the figures)."""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np

from agents.bend import agonist_pulls
from sim.mujoco_arm import PhysicalArm
from sim.physical_world import PhysicalWorld
from sim.world import World, placement_of
from tendril import config, kinematics
from tendril.config import Config

LINKS = (1, 2, 3, 4)
TIMESTEPS_S = (2.5e-4, 5e-4, 1e-3)


def goals(cfg: Config, seconds: float) -> list:
    """The circumnutation sweep's goal pulls, one per tick (sim.tick_s, 20 ms): the bend
    primitive's pulls (agents/bend.py) at the explored largest amplitude, one rotation per
    controller.steps_per_rotation * controller.step_s (6 s). Both benches follow them."""
    c = cfg.controller
    period = c.steps_per_rotation * c.step_s
    ticks = round(seconds / cfg.sim.tick_s)
    return [agonist_pulls(2 * math.pi * i * cfg.sim.tick_s / period, c.amplitude_max_mm,
                          cfg.robot) for i in range(ticks)]


def realtime_factor(world: World | PhysicalWorld, sweep: list, tick_s: float) -> float:
    """Simulated seconds per wall second of `world.step` over the sweep. A step is what the
    simulator process does per tick: the servos (sim.servo_model), the arm (MuJoCo through
    the tick, or tendril.kinematics), the sensors (the rays, or the analytic cone) and the
    truth. The target is at least 5x realtime for the MuJoCo arm on 2 cores."""
    step: Callable = world.step
    start = time.perf_counter()
    for tick, goal in enumerate(sweep):
        step(goal, tick_s, tick)
    return len(sweep) * tick_s / (time.perf_counter() - start)


def statics_error_mm(cfg: Config) -> float:
    """The weightless, frictionless MuJoCo tip at the explored largest bend (direction 1
    rad, between two routes) against the kinematic model's: a step too long for the
    tendons' stiffness on the links shows as an error of metres, or as MuJoCo's instability
    warning. With the realtime factor, what `--resolutions` weighs for mujoco.links_per_unit
    and mujoco.timestep_s, by which their defaults were chosen."""
    cfg = config.override(cfg, {"mujoco.gravity": False, "mujoco.bend_friction_nm": 0.0})
    pull = agonist_pulls(1.0, cfg.controller.amplitude_max_mm, cfg.robot)
    arm = PhysicalArm(cfg)
    arm.set_pulls(pull)
    arm.settle(3.0)
    model = kinematics.tip_position(kinematics.shape_from_pulls(pull, cfg.robot), cfg.robot)
    return float(np.linalg.norm(arm.tip_mm() - model))


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_physics",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=6.0,
                   help="simulated seconds of each run (default: 6, one rotation)")
    p.add_argument("--resolutions", action="store_true",
                   help="also links per unit and time steps: accuracy against cost")
    args = p.parse_args()
    cfg = Config()
    tick = cfg.sim.tick_s
    sweep = goals(cfg, args.seconds)
    targets = placement_of(cfg).targets
    physical = PhysicalWorld(cfg, targets)
    m = cfg.mujoco
    print(f"{args.seconds:g} simulated s of circumnutation at {cfg.controller.amplitude_max_mm:g}"
          f" mm, ticks of {tick * 1e3:g} ms, the default target on the bench")
    fast = realtime_factor(World(cfg, targets), sweep, tick)
    slow = realtime_factor(physical, sweep, tick)
    print(f"MuJoCo bench ({physical.arm.model.nv} DoF, {m.links_per_unit} links a unit, step "
          f"{m.timestep_s * 1e3:g} ms, {3 * (1 + 3 * m.ray_rings * (m.ray_rings + 1))} rays): "
          f"{slow:8.1f} x realtime")
    print(f"kinematic bench (sim.world.World):{'':21}{fast:8.1f} x realtime")
    print(f"kinematic / MuJoCo: {fast / slow:.1f}; target for MuJoCo: >= 5 x realtime")
    if not args.resolutions:
        return
    print("\nlinks a unit, step: x realtime, statics error against the kinematic model")
    for links in LINKS:
        for step_s in TIMESTEPS_S:
            c = config.override(cfg, {"mujoco.links_per_unit": links,
                                      "mujoco.timestep_s": step_s})
            factor = realtime_factor(PhysicalWorld(c, targets), sweep[:100], tick)
            mark = "  <- default" if (links, step_s) == (m.links_per_unit, m.timestep_s) else ""
            print(f"  {links} links, {step_s * 1e3:4g} ms: {factor:6.1f} x realtime, "
                  f"{statics_error_mm(c):8.2f} mm{mark}")


if __name__ == "__main__":
    main()
