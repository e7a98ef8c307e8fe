"""One cell of a protocol traced tick by tick, its strategies side by side: the data of the
paper's figures of a trial (sim.experiments.figures.draw_trace)."""

from __future__ import annotations

import logging
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sim.experiments.metrics import missing_ticks
from sim.experiments.protocol import Protocol, trial_config
from sim.experiments.worker import ROOT, TRIAL_TIMEOUT_S, Observer
from tendril import bus, kinematics
from tendril.config import Config
from tendril.knowledge_store import load as load_records
from tendril.messages import KnowledgeRecord, SimTruth, Target, TrialSpec

FloatArray = NDArray[np.float64]


class TraceError(RuntimeError):
    """A cell that cannot be traced; the message says why."""


@dataclass(frozen=True)
class Trace:
    """One strategy's trial, tick by tick (index i is tick i), from the arm's `sim/truth`
    (what motion capture shows) and its knowledge base. The arm's bending angle is the tip
    tangent's from the base's z axis (paper II, Fig. 3)."""

    spec: TrialSpec
    cfg: Config
    reach_tick: int
    tip_mm: FloatArray
    """(ticks, 3)"""
    backbone_mm: FloatArray
    """(ticks, points, 3)"""
    distance_mm: FloatArray
    targets: tuple[Target, ...]
    records: list[KnowledgeRecord]

    @property
    def t_s(self) -> FloatArray:
        return np.arange(len(self.tip_mm)) * self.cfg.sim.tick_s

    def tip_speed_mm_per_s(self) -> FloatArray:
        """(ticks,) 0 at tick 0."""
        step = np.linalg.norm(np.diff(self.tip_mm, axis=0), axis=1) / self.cfg.sim.tick_s
        return np.concatenate([[0.0], step])

    def sections(self) -> tuple[FloatArray, FloatArray]:
        """Each section's bending angle (rad) and curvature (1/mm), (ticks, sections)."""
        return section_bends(self.backbone_mm, self.cfg.robot.sections)

    def arm_bend_rad(self) -> FloatArray:
        """The whole arm's bending angle, tip tangent from the base's z axis (ticks,)."""
        tangent = self.backbone_mm[:, -1] - self.backbone_mm[:, -2]
        return np.arccos(np.clip(tangent[:, 2] / np.linalg.norm(tangent, axis=1), -1, 1))

    def observations(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per record with a range, from the sensor of least range at the record's motor
        pulls (the arm model's pose of it, which is the simulator's own under the
        kinematic physics): the closest point sensed, out along its axis by its range, and
        the true one, the nearest target's surface point nearest the sensor: (the sensors'
        origins, the points sensed, the true points), (records, 3) each. They part by the
        cone's width: a VL53L0X ranges the nearest surface within its field of view, not
        on its axis."""
        at, sensed, true = [], [], []
        centres = np.array([t.center_mm for t in self.targets], float)
        radii = np.array([t.radius_mm for t in self.targets], float)
        for record in self.records:
            if record.sensed_mm is None:
                continue
            shape = kinematics.shape_from_pulls(record.motor_pull_mm, self.cfg.robot)
            origins, axes = kinematics.sensor_poses(shape, self.cfg.robot, self.cfg.sensors)
            i = int(np.argmin([np.inf if r is None else r for r in record.range_mm]))
            at.append(origins[i])
            sensed.append(origins[i] + record.sensed_mm * axes[i])
            away = origins[i] - centres
            k = int(np.argmin(np.linalg.norm(away, axis=1) - radii))
            true.append(centres[k] + radii[k] * away[k] / np.linalg.norm(away[k]))
        return tuple(np.array(points).reshape(-1, 3) for points in (at, sensed, true))


def section_bends(backbone_mm: FloatArray, sections: int) -> tuple[FloatArray, FloatArray]:
    """Bending angle (rad) and curvature (1/mm) of each section of backbones (..., points,
    3) whose points are spread evenly over equal sections: the curvature is the angle
    between a section's first and last chord over the arc between their middles, the
    bending angle that curvature over the section's whole arc (kappa_j l_j)."""
    chords = np.diff(backbone_mm, axis=-2)
    if chords.shape[-2] % sections:
        raise TraceError(f"a backbone of {chords.shape[-2]} chords does not split into "
                         f"{sections} equal sections")
    per = chords.shape[-2] // sections
    lengths = np.linalg.norm(chords, axis=-1)
    first = chords[..., ::per, :] / lengths[..., ::per, None]
    last = chords[..., per - 1::per, :] / lengths[..., per - 1::per, None]
    turn = np.arccos(np.clip(np.sum(first * last, axis=-1), -1.0, 1.0))
    split = lengths.reshape(*lengths.shape[:-1], sections, per)
    between = split.sum(axis=-1) - (split[..., 0] + split[..., -1]) / 2
    curvature = np.divide(turn, between, out=np.zeros_like(turn), where=between > 0)
    return curvature * split.sum(axis=-1), curvature


def cell_specs(protocol: Protocol, scenario: str, placement: int, seed: int) -> list[TrialSpec]:
    """The protocol's trials of one cell (its first sweep point), one per strategy."""
    specs = [s for s in protocol.trial_specs() if (s.scenario, s.placement, s.seed) ==
             (scenario, placement, seed)]
    if not specs:
        cells = sorted({(s.scenario, s.placement) for s in protocol.trial_specs()})
        seeds = sorted({s.seed for s in protocol.trial_specs()})
        raise TraceError(f"{protocol.path} has no trial of {scenario} placement {placement} "
                         f"seed {seed}: its cells are {', '.join(f'{c} {p}' for c, p in cells)}"
                         f"; its seeds {seeds}")
    first = specs[0].settings
    return [s for s in specs if s.settings == first]


def trace_cell(specs: list[TrialSpec], out: Path) -> list[Trace]:
    """Run each spec with the Rerun bridge on, in `out/<strategy>/`; their traces. Each
    strategy's trial is the one the protocol runs (the same TrialSpec: scenario, placement,
    seed, settings, physics), so that its run folder holds `recording.rrd` (every key of the
    arm, with the curvature and bending angle of each section) beside the knowledge base."""
    endpoint = bus.free_endpoint()
    router = bus.open_router(endpoint)
    session = bus.open_session(endpoint, "client")
    traces = []
    try:
        for spec in specs:
            folder = out / spec.strategy
            print(f"trace: {spec.scenario} placement {spec.placement} seed {spec.seed}, "
                  f"{spec.strategy} -> {folder}", flush=True)
            arm = f"trace-{spec.strategy}"
            observer = Observer(session, arm)
            done = _launch(endpoint, spec, folder, arm)
            observer.close()
            if done is None or done.returncode not in (0, 3):
                tail = "" if done is None else (done.stdout + done.stderr)[-600:]
                raise TraceError(f"the {spec.strategy} episode did not end: {tail}")
            traces.append(_trace(spec, observer.truth, observer.reach_tick, folder))
    finally:
        session.close()
        router.close()
    return traces


def _launch(endpoint: str, spec: TrialSpec, folder: Path, arm: str
            ) -> subprocess.CompletedProcess | None:
    """`spec`'s episode on `arm` as `launch.py --sim`, with the Rerun bridge's recording in
    `folder`; how the launcher ended (None: not in time)."""
    cmd = [sys.executable, str(ROOT / "launch.py"), "--sim", "--connect", endpoint, "--arm",
           arm, "--out", str(folder), "--overwrite", "--quiet", "--compose", "all",
           "--timeout", str(TRIAL_TIMEOUT_S), "--scenario", spec.scenario, "--placement",
           str(spec.placement), "--strategy", spec.strategy, "--seed", str(spec.seed),
           "--physics", spec.physics, *(f"--set={s}" for s in spec.settings)]
    try:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                              timeout=TRIAL_TIMEOUT_S + 60)
    except subprocess.TimeoutExpired:
        return None


def _trace(spec: TrialSpec, truth: dict[int, SimTruth], reach_tick: int | None,
           folder: Path) -> Trace:
    ticks = max(truth) + 1 if truth else 0
    if reach_tick is None or missing_ticks(truth, ticks - 1):
        raise TraceError(f"the {spec.strategy} episode was not heard whole (ticks heard "
                         f"{len(truth)} of {ticks}, reaching from {reach_tick})")
    return Trace(
        spec=spec, cfg=trial_config(spec), reach_tick=reach_tick,
        tip_mm=np.array([truth[n].tip_mm for n in range(ticks)], float),
        backbone_mm=np.array([truth[n].backbone_mm for n in range(ticks)], float),
        distance_mm=np.array([truth[n].distance_mm for n in range(ticks)], float),
        targets=truth[ticks - 1].targets,
        records=load_records(next(folder.glob("knowledge.*.msgpack")), logging.getLogger("trace")))
