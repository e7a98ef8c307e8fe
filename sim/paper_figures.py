"""The paper's figures 4 to 9, drawn again from this project's arm, one command each
(docs/paper-figures.md).

4 the characterisation (IV.A), 5 the targets at their placements (IV.B), 7 the observation
space (IV.C); 6, 8 and 9 one trial, docs/experiments.md's: the exploration, the readings
against the target, the reaching. Each writes docs/paper-fig<N>.png unless --out says
otherwise. No figure is of a real arm: the paper's are of theirs."""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np

from agents.bend import agonist_pulls
from sim import fit_physics
from sim.scenarios import load_scenario, surface_gap_mm
from sim.workspace import POINTS_PER_SECTION, sample
from tendril import config, kinematics
from tendril.config import Config
from tendril.messages import Target

ROOT = Path(__file__).resolve().parent.parent
PRINCIPAL_DEG = (0, 60, 120, 180, 240, 300)
"""The six principal directions of bending (paper III.A): one tendon, or two adjacent."""
STEPS = 10
"""Amplitude steps from straight to the explored largest bend."""
GRID_MM = 6.0
"""Fig. 7's grid of target centres, in the plane of route 0."""
SCENARIOS = ("paper_100", "paper_160")
CLASSES = ("unobservable", "observable, not reachable", "reachable")
COLOURS = ("0.85", "tab:orange", "tab:green")
DPI = 110


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _in_mm(ax) -> None:
    """A 3D axes' labels."""
    for axis in "xyz":
        getattr(ax, f"set_{axis}label")(f"{axis} (mm)", fontsize=7)


def _saved(plt, fig, title: str, path: Path) -> Path:
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def figure_4(cfg: Config, path: Path) -> Path:
    """(A) the bending angle at the largest explored bend, kinematic and physical, and the
    mean section curvature, per principal direction; (B) the physical arm's bending angle
    bent up and back down along each; (C) the plates' paths as the arm bends along each.
    The kinematic arm model (tendril.kinematics) gives the shapes; the bending angle and
    hysteresis come also from the physical arm (sim/mujoco_arm.py, with gravity and the
    joints' friction), bent back and forth along each principal direction as
    sim.fit_physics bends it along one."""
    plt = _pyplot()
    amplitudes = np.linspace(0.0, cfg.controller.amplitude_max_mm, STEPS + 1)
    directions = np.radians(PRINCIPAL_DEG)
    shapes = kinematics.shape_from_pulls(
        agonist_pulls(directions[:, None], amplitudes[None, :], cfg.robot), cfg.robot)
    bend_deg = np.degrees(kinematics.bend_angle(shapes)[0])
    curvature_per_m = 1000.0 * shapes.curvature_per_mm.mean(axis=-1)
    physical = [fit_physics.sweep(cfg, direction_rad=d) for d in directions]
    fig = plt.figure(figsize=(14, 4.6))
    a = fig.add_subplot(1, 3, 1)
    a.plot(PRINCIPAL_DEG, bend_deg[:, -1], "o-", label="bending angle, kinematic")
    a.plot(PRINCIPAL_DEG, [s.bend_up_deg[-1] for s in physical], "s--",
           label="bending angle, physical (gravity)")
    a.set_xlabel("principal direction (deg)")
    a.set_ylabel("bending angle (deg)")
    a.set_ylim(0, 75)
    a.set_xticks(PRINCIPAL_DEG)
    k = a.twinx()
    k.plot(PRINCIPAL_DEG, curvature_per_m[:, -1], "^:", color="tab:red",
           label="mean section curvature, kinematic")
    k.set_ylabel("curvature (1/m)", color="tab:red")
    k.set_ylim(0, 1.25 * curvature_per_m.max())
    lines = a.get_legend_handles_labels()[0] + k.get_legend_handles_labels()[0]
    a.legend(lines, [h.get_label() for h in lines], fontsize=7, loc="lower center")
    a.set_title("(A) at the largest explored bend", fontsize=9)
    b = fig.add_subplot(1, 3, 2)
    for deg, s in zip(PRINCIPAL_DEG, physical, strict=True):
        line = b.plot(s.amplitude_mm, s.bend_up_deg, "-", lw=1, label=f"{deg} deg")[0]
        b.plot(s.amplitude_mm, s.bend_down_deg, "--", lw=1, color=line.get_color())
    b.set_xlabel("amplitude (mm of the proximal agonist)")
    b.set_ylabel("bending angle (deg)")
    loops = [100 * s.loop_mm / s.travel_mm for s in physical]
    b.set_title(f"(B) physical arm, up (solid) and back (dashed): tip loop "
                f"{min(loops):.1f}-{max(loops):.1f}% of its travel", fontsize=9)
    b.legend(fontsize=7)
    c = fig.add_subplot(1, 3, 3, projection="3d")
    plates = kinematics.disc_centres(shapes, cfg.robot)  # (directions, steps, plates, 3)
    for d, deg in enumerate(PRINCIPAL_DEG):
        for plate in range(1, plates.shape[2]):
            path_mm = plates[d, :, plate]
            c.plot(path_mm[:, 0], path_mm[:, 1], path_mm[:, 2], lw=0.8,
                   color=f"C{d}", label=f"{deg} deg" if plate == 1 else None)
    _in_mm(c)
    c.view_init(elev=35, azim=-75)
    c.set_title("(C) each plate's path along each direction", fontsize=9)
    c.legend(fontsize=6, loc="upper left")
    return _saved(plt, fig, "Fig. 4 again (paper IV.A): the principal directions of bending, "
                  "on this project's arm models, not the paper's arm", path)


def closest_configurations(cfg: Config) -> list[tuple[str, int, np.ndarray, np.ndarray, float]]:
    """Every placement of the paper scenarios: (scenario, index, the target's centre and
    radius as (4,), the backbone (P, 3) of the sampled bend that comes closest, its gap)."""
    ws = sample(cfg)
    radius_mm = kinematics.body_radius_mm(cfg.robot, POINTS_PER_SECTION)
    found = []
    for name in SCENARIOS:
        for i, placement in enumerate(load_scenario(name).placements):
            target = placement.targets[0]
            gaps = surface_gap_mm(ws.body_points, radius_mm, [target.center_mm],
                                  [target.radius_mm])
            best = int(np.argmin(gaps))
            found.append((name, i, np.array([*target.center_mm, target.radius_mm]),
                          ws.body_points[best], float(gaps[best])))
    return found


def figure_5(cfg: Config, path: Path) -> Path:
    """The placements of both targets, each with the arm model's closest bend (among the
    workspace's sampled bends), in 3D; reachable placements filled."""
    plt = _pyplot()
    fig = plt.figure(figsize=(12, 6))
    u, v = np.meshgrid(np.linspace(0, 2 * math.pi, 24), np.linspace(0, math.pi, 12))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
    for k, name in enumerate(SCENARIOS):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        placements = load_scenario(name).placements
        for scenario, i, target, body, gap in closest_configurations(cfg):
            if scenario != name:
                continue
            colour = f"C{i % 10}"
            surface = target[:3] + target[3] * sphere
            ax.plot_wireframe(*(surface[..., j] for j in range(3)), color=colour, lw=0.3,
                              alpha=0.6 if placements[i].reachable else 0.25)
            ax.plot(body[:, 0], body[:, 1], body[:, 2], color=colour, lw=2)
            ax.text(*target[:3], f"#{i}\n{gap:.0f} mm", fontsize=6)
        _in_mm(ax)
        ax.set_title(f"{name}: {len(placements)} placements; the arm's closest bend "
                     "(gap beside)", fontsize=9)
        ax.set_box_aspect((1, 1, 1))
    return _saved(plt, fig, "Fig. 5 again (paper IV.B): the placements, built from the "
                  "paper's description, and the arm model's closest configuration", path)


def observation_classes(cfg: Config, radius_mm: float, r_mm: np.ndarray, z_mm: np.ndarray
                        ) -> np.ndarray:
    """(len(z), len(r)) the class (index into CLASSES) of a target of `radius_mm` centred
    at (r, 0, z), the plane of route 0, over the sampled workspace."""
    ws = sample(cfg)
    classes = np.zeros((len(z_mm), len(r_mm)), int)
    for i, z in enumerate(z_mm):
        for j, r in enumerate(r_mm):
            tags = ws.tags((Target(center_mm=(float(r), 0.0, float(z)),
                                   radius_mm=radius_mm),), cfg)
            classes[i, j] = 2 if tags.reachable and tags.observable else int(tags.observable)
    return classes


def figure_7(cfg: Config, path: Path) -> Path:
    """For both target sizes, which centres in the plane of route 0 the arm cannot see,
    sees but cannot reach, or sees and reaches; the arm at rest and at its largest
    explored bend toward +x and -x, with its sensors' cones."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    r_mm = np.arange(-300.0, 300.0 + GRID_MM, GRID_MM)
    z_mm = np.arange(0.0, 450.0 + GRID_MM, GRID_MM)
    pulls = np.array([agonist_pulls(d, a, cfg.robot) for d, a in
                      ((0.0, 0.0), (0.0, cfg.controller.amplitude_max_mm),
                       (math.pi, cfg.controller.amplitude_max_mm))])
    arms = kinematics.forward(pulls, cfg.robot, cfg.sensors)
    half = math.radians(cfg.sensors.cone_deg) / 2
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.4), sharey=True)
    for ax, name in zip(axes, SCENARIOS, strict=True):
        radius = load_scenario(name).placements[0].targets[0].radius_mm
        classes = observation_classes(cfg, radius, r_mm, z_mm)
        ax.imshow(classes, origin="lower", cmap=ListedColormap(COLOURS), vmin=0, vmax=2,
                  extent=(r_mm[0], r_mm[-1], z_mm[0], z_mm[-1]), aspect="equal")
        for k in range(len(pulls)):
            body = arms.backbone_mm[k]
            ax.plot(body[:, 0], body[:, 2], "k-", lw=2)
            for origin, axis in zip(arms.sensor_origin_mm[k], arms.sensor_axis[k],
                                    strict=True):
                if abs(axis[1]) > 0.9:
                    continue  # a cone across the plane, not in it
                direction = math.atan2(axis[2], axis[0])
                for side in (-half, half):
                    end = origin + 120.0 * np.array([math.cos(direction + side), 0.0,
                                                     math.sin(direction + side)])
                    ax.plot([origin[0], end[0]], [origin[2], end[2]], "b-", lw=0.5)
        ax.set_title(f"target {2 * radius:.0f} mm across: where its centre may stand",
                     fontsize=9)
        ax.set_xlabel("x in the plane of route 0 (mm)")
    axes[0].set_ylabel("z (mm)")
    axes[1].legend([Patch(color=c) for c in COLOURS], CLASSES, fontsize=8, loc="upper right")
    return _saved(plt, fig, "Fig. 7 again (paper IV.C): the observation space of the arm model "
                  "(the arm straight and at its largest explored bend; sensors' cones, "
                  "120 mm)", path)


TRIAL = (ROOT / "docs" / "protocols" / "paper.toml", "paper_100", 1, 0)
"""The trial of Figs. 6, 8 and 9 (protocol, scenario, placement, seed): docs/experiments.md's
trace, on the paper profile, where the strategies part most."""
TRIAL_PANELS = {6: ("exploration", "sections"), 8: ("observation",), 9: ("reaching",)}
"""Each figure's panels among the trace's figures (sim.experiments.figures.TRACE_FIGURES)."""
TRIAL_TITLES = {6: "Fig. 6: the exploration, circumnutation (paper IV.C)",
                8: "Fig. 8: the proximity readings against the target (paper IV.C)",
                9: "Fig. 9: one reaching trial, the three strategies (paper IV.D)"}


def trial_figure(number: int, drawn: list[Path], path: Path) -> Path:
    """Fig. `number` (6, 8 or 9) from the trace's figures `drawn`: its panels side by side,
    lettered (A), (B) where there are two."""
    plt = _pyplot()
    panels = [p for name in TRIAL_PANELS[number] for p in drawn if p.stem == name]
    images = [plt.imread(p) for p in panels]
    width_px, height_px = sum(i.shape[1] for i in images), max(i.shape[0] for i in images)
    fig, axes = plt.subplots(1, len(images), figsize=(width_px / DPI, height_px / DPI + 0.6),
                             squeeze=False, width_ratios=[i.shape[1] for i in images])
    for ax, image, letter in zip(axes[0], images, "AB", strict=False):
        ax.imshow(image)
        ax.axis("off")
        if len(images) > 1:
            ax.set_title(f"({letter})", fontsize=9)
    return _saved(plt, fig, TRIAL_TITLES[number], path)


def trial(number: int, path: Path) -> Path:
    """Fig. 6, 8 or 9 of TRIAL: its episodes run (a minute or so), a strategy each, traced
    and drawn (sim.experiments.trace, sim.experiments.figures.draw_trace); the trial's
    protocol sets its config, so `--config` does not apply."""
    from sim.experiments import protocol as protocols
    from sim.experiments.figures import draw_trace
    from sim.experiments.trace import cell_specs, trace_cell

    protocol, scenario, placement, seed = TRIAL
    with tempfile.TemporaryDirectory() as folder:
        traces = trace_cell(cell_specs(protocols.load(protocol), scenario, placement, seed),
                            Path(folder))
        return trial_figure(number, draw_trace(traces, Path(folder)), path)


FIGURES = {4: figure_4, 5: figure_5, 7: figure_7}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.paper_figures",
                                description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("figure", type=int, choices=sorted([*FIGURES, *TRIAL_PANELS]),
                   help="the paper's figure")
    p.add_argument("--config", metavar="FILE", help="TOML config (default: the paper's values)")
    p.add_argument("--out", type=Path, help="the PNG (default: docs/paper-fig<N>.png)")
    args = p.parse_args(argv)
    path = args.out or ROOT / "docs" / f"paper-fig{args.figure}.png"
    if args.figure in TRIAL_PANELS:
        if args.config:
            p.error(f"--config: Fig. {args.figure} is of the trial its protocol sets "
                    f"({TRIAL[0].relative_to(ROOT)})")
        print(f"wrote {trial(args.figure, path)}")
    else:
        print(f"wrote {FIGURES[args.figure](config.load(args.config), path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
