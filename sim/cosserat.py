"""The arm as a Cosserat rod in PyElastica: an independent check of the arm models, after Rao
et al. 2021 (Front. Robot. AI 7:630245); docs/physics.md, "An independent check". mm in the
API, SI inside."""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import elastica as ea
import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.bend import agonist_pulls
from sim.mujoco_arm import PhysicalArm
from tendril import config, kinematics
from tendril.config import Config, Mujoco, Robot
from tendril.kinematics import Shape

MM = 1e-3
"""Metres per millimetre."""
ELEMENTS_PER_UNIT = 4
"""Rod elements per activation unit, a plate at every 4th node: the tip within 0.4 mm of
the rod with four times as many at the largest bend (docs/physics.md)."""
SHEAR_TO_AXIAL = 100.0
"""Shear stiffness over the axial stiffness EA: the tip within 0.03 mm of a rod with ten
times the shear stiffness."""
SETTLED_MM = 1e-4
"""The rod is at rest when its tip moves less than this over a quarter of its slowest
mode's time constant: within about 5e-4 mm of where it comes to rest."""
MAX_TIME_S = 20.0
"""Simulated seconds after which a rod not yet at rest is given up (`RodResult.settled`)."""
CFL = 0.5
"""Time step as a fraction of 1 / omega of the stiffest element mode."""
STOP_TOL_N = 1e-6
"""A section's tendons carrying less than the preload by more than this leave a stop to
hold the rest (`at_a_stop`)."""

Tendons = Literal["routed", "tip"]
Guides = Literal["plates", "continuous"]
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RodResult:
    """A rod brought to rest under tendon tensions."""

    tip_mm: FloatArray
    """(3,) the centre of the tip plate: the rod's last node."""
    nodes_mm: FloatArray
    """(nodes, 3) the rod's backbone, base to tip."""
    settled: bool
    """At rest (SETTLED_MM) within MAX_TIME_S."""
    simulated_s: float
    steps: int


class SpringBackbone(ea.NoForces):
    """The kinematic model's spring backbone in PyElastica's rod: B = EI e^3 and S = EA e
    at the dilatations e, so that the couple is EI kappa and the axial force
    EA (e - 1) - F0, as in (K3), where an incompressible solid's are divided by e^3 and e
    (Gazzola et al. 2018; elastica/rod/cosserat_rod.py). Set with the step's external
    loads, from its dilatations, for the next step's internal ones: at rest, exactly."""

    def __init__(self, bend_matrix: FloatArray, shear_matrix: FloatArray) -> None:
        super().__init__()
        self.bend = bend_matrix.copy()
        self.shear = shear_matrix.copy()

    def apply_forces(self, system: Any, time: float = 0.0) -> None:
        system.bend_matrix[:] = self.bend * system.voronoi_dilatation**3
        system.shear_matrix[:] = self.shear * system.dilatation


class TendonLoads(ea.NoForces):
    """Frictionless tendons of tensions `tension_n` through holes in rigid plates at every
    unit's top, at the section's offset and route angle, from the base plate to the top
    plate of their section (a distal tendon crossing, in a section's top plate, to the
    next section's offset), straight between plates. A tendon of tension T pulls each hole
    with T (u_out - u_in) and its end with -T u_in, u the unit vectors of its runs; each
    force F acts on its plate's node with the couple r x F of the hole's offset r.
    `tendons="tip"` keeps the end loads only (a follower couple and force, Camarillo et
    al. 2008), which flutter (docs/physics.md). The holes of all the tendons in a row:
    `node` the rod node of each hole's plate, `offset_m` (3, holes) its offset in the
    plate's frame (d1, d2, d3); `first` and `last` each tendon's first hole (in the clamped
    base plate) and its end."""

    def __init__(self, tension_n: Sequence[float], node: Sequence[int], offset_m: FloatArray,
                 first: Sequence[int], last: Sequence[int], tendons: Tendons = "routed"
                 ) -> None:
        super().__init__()
        self.node = np.asarray(node, np.int64)
        self.offset = np.ascontiguousarray(offset_m, float)
        tension = np.asarray(tension_n, float)
        runs = [(a, t) for t, (f, e) in enumerate(zip(first, last, strict=True))
                for a in range(f, e)]
        self.run_from = np.array([a for a, _ in runs], np.int64)
        self.run_tension = tension[[t for _, t in runs]]
        self.end = np.asarray(last, np.int64)
        self.end_tension = tension
        self.tip_only = tendons == "tip"

    def apply_forces(self, system: Any, time: float = 0.0) -> None:
        """The tendons' forces on the nodes and their couples on the elements, both in one
        pass over the holes (PyElastica calls apply_torques right after, with nothing left
        to do)."""
        _tendon_loads(system.director_collection, system.position_collection, self.node,
                      self.offset, self.run_from, self.run_tension, self.end,
                      self.end_tension, self.tip_only, system.external_forces,
                      system.external_torques)


@numba.njit(cache=True)
def _tendon_loads(q: FloatArray, x: FloatArray, node: NDArray[np.int64], offset: FloatArray,
                  run_from: NDArray[np.int64], run_tension: FloatArray,
                  end: NDArray[np.int64], end_tension: FloatArray, tip_only: bool,
                  forces: FloatArray, torques: FloatArray) -> None:
    """Adds to `forces` (3, nodes) and `torques` (3, elements; in the elements' frames)
    the loads of the tendons whose run from hole a to hole a + 1 (a in `run_from`) has
    tension T: T u on hole a and -T u on hole a + 1, u the run's unit vector (with
    `tip_only`, -T d3 on each end hole instead). A hole's force F acts on its plate's node
    with the couple r x F, r the hole's offset in the world frame; an inner node's couple
    goes half to each of its two elements, the tip's to the last. A plate's frame is the
    mean of its elements' directors (q[i, :, e] is d_i of element e)."""
    elements = q.shape[2]
    holes = node.shape[0]
    arm = np.empty((3, holes))
    frame = np.empty((3, 3, holes))
    force = np.zeros((3, holes))
    for h in range(holes):
        a, b = max(node[h] - 1, 0), min(node[h], elements - 1)
        for i in range(3):
            for j in range(3):
                frame[i, j, h] = 0.5 * (q[i, j, a] + q[i, j, b])
        for j in range(3):
            arm[j, h] = (frame[0, j, h] * offset[0, h] + frame[1, j, h] * offset[1, h]
                         + frame[2, j, h] * offset[2, h])
    if tip_only:
        for t in range(end.shape[0]):
            for j in range(3):
                force[j, end[t]] = -end_tension[t] * frame[2, j, end[t]]
    else:
        for r in range(run_from.shape[0]):
            a = run_from[r]
            u = x[:, node[a + 1]] + arm[:, a + 1] - x[:, node[a]] - arm[:, a]
            u *= run_tension[r] / math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
            force[:, a] += u
            force[:, a + 1] -= u
    for h in range(holes):
        n = node[h]
        if n == 0:
            continue  # the base plate is clamped
        f, r = force[:, h], arm[:, h]
        couple = (r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2],
                  r[0] * f[1] - r[1] * f[0])
        forces[:, n] += f
        share = 1.0 if n == elements else 0.5
        for e in (n - 1, n):
            if e < elements:
                for i in range(3):
                    torques[i, e] += share * (q[i, 0, e] * couple[0] + q[i, 1, e] * couple[1]
                                              + q[i, 2, e] * couple[2])


class _Simulator(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping):
    pass


def _holes(robot: Robot, per_unit: int, guides: Guides
           ) -> tuple[list[int], FloatArray, list[int], list[int]]:
    """Every tendon's holes in motor order m = 3 J + k, as the MuJoCo arm's sites: in the
    base plate at section 0's offset, then in each unit's top plate (with "continuous",
    at every node), a distal tendon crossing in a section's top plate to the next
    section's offset. Returns each hole's node and offset (3, holes), each tendon's first
    and last hole."""
    node: list[int] = []
    offset: list[tuple[float, float, float]] = []
    first: list[int] = []
    last: list[int] = []
    ups, every = robot.units_per_section, 1 if guides == "continuous" else per_unit
    for section in range(robot.sections):
        for beta in robot.route_angle_rad:
            def hole(n: int, j: int, beta: float = beta) -> None:
                d = robot.tendon_offset_mm[j] * MM
                node.append(n)
                offset.append((d * math.cos(beta), d * math.sin(beta), 0.0))

            first.append(len(node))
            hole(0, 0)
            for unit in range((section + 1) * ups):
                j = unit // ups
                for k in range(every, per_unit + 1, every):
                    hole(unit * per_unit + k, j)
                crossing = unit % ups == ups - 1 and j < section
                if crossing and robot.tendon_offset_mm[j + 1] != robot.tendon_offset_mm[j]:
                    hole((unit + 1) * per_unit, j + 1)
            last.append(len(node) - 1)
    return node, np.array(offset).T, first, last


def _voronoi_bend(ei_nm2: FloatArray, rest_m: FloatArray) -> FloatArray:
    """(elements - 1,) the bending stiffness B of each Voronoi domain (elements i, i + 1)
    whose joint has the compliance of the two half elements it joins, the first and last
    joints that of the outer half of the end elements too: the rod's compliance is then
    sum L_j / EI_j exactly (PyElastica's default averages B and leaves those halves
    rigid)."""
    half = 0.5 * rest_m / ei_nm2
    compliance = half[:-1] + half[1:]
    compliance[0] += half[0]
    compliance[-1] += half[-1]
    return 0.5 * (rest_m[:-1] + rest_m[1:]) / compliance


def rod_at_rest(tension_n: ArrayLike, robot: Robot, per_unit: int = ELEMENTS_PER_UNIT,
                tendons: Tendons = "routed", guides: Guides = "plates",
                shear_to_axial: float = SHEAR_TO_AXIAL, settled_mm: float = SETTLED_MM,
                max_time_s: float = MAX_TIME_S) -> RodResult:
    """The rod under the tendon tensions `tension_n` (9,) (motor order), integrated from
    straight with PyElastica's PositionVerlet and AnalyticalLinearDamper until at rest."""
    n = robot.sections * robot.units_per_section * per_unit
    section = np.arange(n) // (robot.units_per_section * per_unit)
    dl = robot.unit_length_mm * MM / per_unit
    radius = np.asarray(robot.outer_diameter_mm)[section] / 2 * MM
    unit_mass = Mujoco().unit_mass_kg
    ei = np.asarray(robot.bending_stiffness_nmm2)[section] * MM**2  # N m^2
    ea_n = robot.axial_stiffness_n_per_mm / MM * robot.section_length_mm * MM  # EA = k L
    rod = ea.CosseratRod.straight_rod(
        n, np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]),
        n * dl, radius, unit_mass / per_unit / (math.pi * radius**2 * dl),
        youngs_modulus=1.0, shear_modulus=1.0)  # the stiffnesses are set below
    shear = np.zeros((3, 3, n))
    shear[0, 0] = shear[1, 1] = shear_to_axial * ea_n
    shear[2, 2] = ea_n
    bend = np.zeros((3, 3, n - 1))
    bend[0, 0] = bend[1, 1] = bend[2, 2] = _voronoi_bend(ei, rod.rest_lengths)
    rod.shear_matrix[:] = shear
    rod.bend_matrix[:] = bend
    rod.rest_sigma[2] = robot.spring_preload_n / ea_n
    dt, rate = _time_step_s(rod, shear, bend), _slowest_rate(robot, ei, unit_mass)

    sim = _Simulator()
    sim.append(rod)
    sim.constrain(rod).using(ea.OneEndFixedBC, constrained_position_idx=(0,),
                             constrained_director_idx=(0,))
    sim.add_forcing_to(rod).using(SpringBackbone, bend_matrix=bend, shear_matrix=shear)
    node, offset, first, last = _holes(robot, per_unit, guides)
    sim.add_forcing_to(rod).using(TendonLoads, tension_n=np.asarray(tension_n, float),
                                  node=node, offset_m=offset, first=first, last=last,
                                  tendons=tendons)
    # Uniform damping at twice the slowest mode's frequency: that mode critically damped,
    # every faster one decaying as fast.
    sim.dampen(rod).using(ea.AnalyticalLinearDamper, uniform_damping_constant=2.0 * rate,
                          time_step=dt)
    sim.finalize()

    stepper = ea.PositionVerlet()
    chunk = max(round(0.25 / rate / dt), 1)
    t, steps, settled = np.float64(0.0), 0, False
    tip = rod.position_collection[:, -1].copy()
    while t < max_time_s and not settled:
        for _ in range(chunk):
            t = stepper.step(sim, t, dt)
        steps += chunk
        now = rod.position_collection[:, -1].copy()
        if not np.all(np.isfinite(now)):
            raise RuntimeError("sim.cosserat: the rod's integration diverged")
        settled = bool(np.linalg.norm(now - tip) / MM < settled_mm)
        tip = now
    return RodResult(tip / MM, rod.position_collection.T / MM, settled, float(t), steps)


def _time_step_s(rod: Any, shear: FloatArray, bend: FloatArray) -> float:
    """CFL / omega of the stiffest element mode: a node between its elements' stretch or
    shear springs, an element turning against its shear or its bending joints."""
    mass = rod.mass[1:-1].min()
    inertia = np.diagonal(rod.mass_second_moment_of_inertia).min(axis=1)
    dl = rod.rest_lengths
    k = shear.max(axis=(0, 1))
    omega2 = max((4.0 * k / dl).max() / mass, (k * dl / inertia).max(),
                 (4.0 * bend.max(axis=(0, 1)) / rod.rest_voronoi_lengths).max() / inertia.min())
    return CFL / math.sqrt(omega2)


def _slowest_rate(robot: Robot, ei_nm2: FloatArray, unit_mass_kg: float) -> float:
    """The rod's first bending frequency (rad/s), a cantilever of its mean EI and its mass
    per length mu: 1.875^2 sqrt(EI / (mu L^4))."""
    length = robot.section_length_mm * robot.sections * MM
    mu = unit_mass_kg * robot.sections * robot.units_per_section / length
    return 1.875**2 * math.sqrt(float(np.mean(ei_nm2)) / (mu * length**4))


def at_a_stop(shape: Shape, robot: Robot) -> list[int]:
    """The sections a spring stop holds (the rod has none): at solid length, or at rest
    length with less than the preload carried by the tendons through it."""
    tension = np.asarray(shape.tension_n, float).reshape(robot.sections, -1).sum(axis=1)
    carried = np.cumsum(tension[::-1])[::-1]
    return [j for j in range(robot.sections)
            if shape.clamped[j] or carried[j] < robot.spring_preload_n - STOP_TOL_N]


def tip_mm(pull_mm: ArrayLike, robot: Robot, per_unit: int = ELEMENTS_PER_UNIT,
           guides: Guides = "plates") -> FloatArray:
    """(3,) the rod's tip (mm) under the tensions the kinematic model gives for the pulls
    `pull_mm` (9,); ValueError for pulls whose shape rests on a spring stop."""
    shape = kinematics.forward(pull_mm, robot).shape
    if stopped := at_a_stop(shape, robot):
        raise ValueError(f"sim.cosserat: sections {stopped} rest on a spring stop at these "
                         "pulls, which the rod does not model")
    result = rod_at_rest(shape.tension_n, robot, per_unit, guides=guides)
    if not result.settled:
        raise RuntimeError(f"sim.cosserat: the rod did not come to rest in {MAX_TIME_S} s")
    return result.tip_mm


# The comparison: python -m sim.cosserat


def pull_cases(cfg: Config) -> list[tuple[str, FloatArray]]:
    """(name, pulls (9,)): each route's bending primitive at half and all of the explored
    amplitude (`controller.amplitude_max_mm`, the paper's 60 degree bend), the two-tendon
    direction between routes 0 and 1 and a direction in between at all of it, and a distal
    tendon pulled alone."""
    robot, top = cfg.robot, cfg.controller.amplitude_max_mm
    cases = [(f"route {k} ({robot.route_angle_deg[k]:g} deg), {a:g} mm",
              agonist_pulls(robot.route_angle_rad[k], a, robot))
             for a in (top / 2, top) for k in range(len(robot.route_angle_rad))]
    between = 0.5 * (robot.route_angle_rad[0] + robot.route_angle_rad[1])
    cases.append((f"routes 0 + 1 ({math.degrees(between):g} deg), {top:g} mm",
                  agonist_pulls(between, top, robot)))
    cases.append((f"direction 1 rad ({math.degrees(1.0):.0f} deg), {top:g} mm",
                  agonist_pulls(1.0, top, robot)))
    alone, distal = np.zeros(robot.motor_count), robot.motor_count - len(robot.route_angle_rad)
    alone[distal] = 2.0 * top
    cases.append((f"tendon {distal} (distal, route 0) alone, {2 * top:g} mm", alone))
    return cases


def weightless(cfg: Config) -> Config:
    """The MuJoCo arm as the other two models are: no gravity, no friction."""
    return config.override(cfg, {"mujoco.gravity": False, "mujoco.bend_friction_nm": 0.0})


@dataclass(frozen=True)
class Row:
    name: str
    bend_deg: float
    """The whole arm's bending angle in the kinematic model."""
    rod_mm: FloatArray
    kinematic_mm: FloatArray
    mujoco_mm: FloatArray
    continuous_mm: FloatArray
    """The rod with the tendons along the offset curves (`guides="continuous"`)."""
    rod_mujoco_tension_mm: FloatArray
    """The rod under the tensions the MuJoCo arm holds at these pulls."""
    tension_n: tuple[float, float]
    """The largest tension, kinematic and MuJoCo."""


def compare(cfg: Config, per_unit: int = ELEMENTS_PER_UNIT,
            progress: Callable[[str], None] = lambda line: None) -> list[Row]:
    """Every pull case in the three models (and the two rods of the diagnosis): the arm
    built a third time as a Cosserat rod (Gazzola et al. 2018, as PyElastica implements
    it), clamped at the base, loaded with the tendon tensions the kinematic model gives for
    each pull case, and damped to rest; the tips of the kinematic and the MuJoCo arms
    against it. The same frame and loads in the three: base at the origin, +z at rest, no
    gravity, no friction. The rod takes `tendril.config.Robot`'s geometry and the kinematic
    model's spring laws (K3, `SpringBackbone`); the tendons are frictionless strings
    straight from plate to plate through the holes (`TendonLoads`: Rucker & Webster 2011's
    general routing, discrete)."""
    robot, rows = cfg.robot, []
    arm = PhysicalArm(weightless(cfg))
    cases = pull_cases(cfg)
    for i, (name, pull) in enumerate(cases):
        start = time.perf_counter()
        model = kinematics.forward(pull, robot)
        rod = tip_mm(pull, robot, per_unit)
        continuous = tip_mm(pull, robot, per_unit, guides="continuous")
        arm.set_pulls(pull)
        arm.settle(3.0)
        arm.step(0.5)
        tension = arm.tension_n()
        held = rod_at_rest(tension, robot, per_unit)
        if not held.settled:
            raise RuntimeError(f"sim.cosserat: {name}: the rod under MuJoCo's tensions did "
                               f"not come to rest in {MAX_TIME_S} s")
        rows.append(Row(name, math.degrees(float(kinematics.bend_angle(model.shape)[0])), rod,
                        model.tip_mm.copy(), arm.tip_mm(), continuous, held.tip_mm,
                        (float(model.shape.tension_n.max()), float(tension.max()))))
        progress(f"[{i + 1}/{len(cases)}] {name}: kinematic - rod "
                 f"{np.linalg.norm(model.tip_mm - rod):.2f} mm, MuJoCo - rod "
                 f"{np.linalg.norm(arm.tip_mm() - rod):.2f} mm "
                 f"({time.perf_counter() - start:.1f} s)")
    return rows


def _tip(p: FloatArray) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in p + 0.0) + ")"


def _errors(errors: Sequence[float], length_mm: float) -> str:
    return f"{np.mean(errors):.2f} / {max(errors):.2f} | " \
           f"{100 * np.mean(errors) / length_mm:.2f} / {100 * max(errors) / length_mm:.2f}"


def tables(rows: Sequence[Row], robot: Robot) -> str:
    """The comparison as two markdown tables: the tips and errors, and the diagnosis."""
    length = robot.section_length_mm * robot.sections
    kin = [float(np.linalg.norm(r.kinematic_mm - r.rod_mm)) for r in rows]
    mj = [float(np.linalg.norm(r.mujoco_mm - r.rod_mm)) for r in rows]
    cont = [float(np.linalg.norm(r.kinematic_mm - r.continuous_mm)) for r in rows]
    held = [float(np.linalg.norm(r.mujoco_mm - r.rod_mujoco_tension_mm)) for r in rows]
    out = ["| pull case | bend | rod tip (mm) | kinematic tip | MuJoCo tip | kinematic - rod "
           "(mm) | % of length | MuJoCo - rod (mm) | % of length |",
           "|---|---:|---|---|---|---:|---:|---:|---:|"]
    for r, k, m in zip(rows, kin, mj, strict=True):
        out.append(f"| {r.name} | {r.bend_deg:.1f} deg | {_tip(r.rod_mm)} | "
                   f"{_tip(r.kinematic_mm)} | {_tip(r.mujoco_mm)} | {k:.2f} | "
                   f"{100 * k / length:.2f} | {m:.2f} | {100 * m / length:.2f} |")
    out.append(f"| mean / max | | | | | {_errors(kin, length)} | {_errors(mj, length)} |")
    out += ["", "| pull case | kinematic - rod with the tendons along the offset curves (mm) "
            "| % of length | MuJoCo - rod under MuJoCo's own tensions (mm) | % of length "
            "| largest tension, kinematic / MuJoCo (N) |",
            "|---|---:|---:|---:|---:|---:|"]
    for r, c, h in zip(rows, cont, held, strict=True):
        out.append(f"| {r.name} | {c:.2f} | {100 * c / length:.2f} | {h:.2f} | "
                   f"{100 * h / length:.2f} | {r.tension_n[0]:.2f} / {r.tension_n[1]:.2f} |")
    out.append(f"| mean / max | {_errors(cont, length)} | {_errors(held, length)} | |")
    return "\n".join(out) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim.cosserat",
        description="The arm as a Cosserat rod (PyElastica) under the kinematic model's "
                    "tensions, for a set of pull cases: the tips of the rod, the kinematic "
                    "and the MuJoCo arm (weightless, frictionless), and the tip errors "
                    "against the rod as markdown tables (docs/physics.md). Progress on "
                    "stderr.")
    parser.add_argument("--config", help="a config TOML file (default: the paper's arm)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="a config value, as launch.py --set (repeatable), e.g. "
                             "mujoco.links_per_unit=8")
    parser.add_argument("--elements-per-unit", type=int, default=ELEMENTS_PER_UNIT,
                        help=f"rod elements per activation unit (default {ELEMENTS_PER_UNIT})")
    parser.add_argument("--out", help="also write the tables to this file")
    args = parser.parse_args(argv)
    cfg = config.load_set(args.config, args.set)
    start = time.perf_counter()
    rows = compare(cfg, args.elements_per_unit, lambda line: print(line, file=sys.stderr))
    text = tables(rows, cfg.robot)
    text += (f"\n{len(rows)} pull cases, {args.elements_per_unit} rod elements a unit, "
             f"{cfg.mujoco.links_per_unit} MuJoCo links a unit, "
             f"{time.perf_counter() - start:.0f} s.\n")
    print(text, end="")
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
