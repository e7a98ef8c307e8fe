"""A physical simulator of the arm in MuJoCo: gravity, dynamics, friction and contact, the
model built from the config (`build_mjcf`), its parameters beyond the robot's the config's
[mujoco] table (docs/physics.md)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.scenarios import target_arrays
from sim.servo_model import TORQUE_CONSTANT_NM_PER_A
from tendril.config import ROUTES, Config
from tendril.messages import Target

MM = 1e-3
"""Metres per millimetre: the API is in mm, MuJoCo in m."""
TARGETS_GROUP = 1
"""The targets' geom group, the only one the sensors' rays see (the arm's links are 0)."""
SEEN_GROUPS = np.eye(mujoco.mjNGROUP, dtype=np.uint8)[TARGETS_GROUP]
"""The geom groups mj_multiRay looks at: the targets' only."""
FRICTION_TIMECONST_STEPS = 4
"""The joints' dry friction is a stiff constraint (time constant of this many MuJoCo steps,
impedance 0.999): with MuJoCo's default softness it creeps, and a held bend slides back to
the frictionless shape within a second, leaving no hysteresis."""
CONTACT_TIMECONST_STEPS = 4
"""Contacts with the targets are as stiff: a bend pressing the arm into a sphere sinks less
than a millimetre."""
RAMP_STEPS = 5
"""MuJoCo steps between two updates of the pulls in `ramp`: 8 a tick at the defaults."""
FAR_M = 10.0
"""Beyond every gap on the bench: the largest distance asked of MuJoCo's geom distance."""


def tendon_force_limit_n(cfg: Config) -> float:
    """Largest tendon tension: the servo torque at motors.current_limit_ma (torque constant
    of sim.servo_model, from the XM430-W210-R stall figures) on the spool radius."""
    m = cfg.motors
    return m.current_limit_ma * 1e-3 * TORQUE_CONSTANT_NM_PER_A / (m.spool_radius_mm * MM)


def _vec(values: Sequence[float]) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def build_mjcf(cfg: Config, targets: Sequence[Target] = ()) -> str:
    """The MJCF of the arm of `cfg.robot` with the spheres `targets`, in metres, kilograms
    and seconds.

    Per activation unit, `mujoco.links_per_unit` rigid links, each a body whose ball joint
    at its middle (the midpoint rule of the arc, whose polygon then meets the plates on the
    arc) has the rotational stiffness EI / l of the backbone over its length l
    (robot.bending_stiffness_nmm2, EI of the section), viscous damping and dry friction.
    The first link of a unit also slides along its axis: the unit's compression spring, of
    stiffness units_per_section * robot.axial_stiffness_n_per_mm (the units of a section in
    series), pushing with robot.spring_preload_n at rest length, stopped at rest length and
    at its solid length (robot.solid_length_ratio). At each unit's top a plate carries the
    tendon holes, sites at the section's robot.tendon_offset_mm and robot.route_angle_rad.
    Tendon m runs from its hole in the base through every plate up to the top plate of its
    section; at a section's top plate it crosses from that section's offset to the next
    one's, as in tendril.kinematics (K1). One position actuator per tendon sets its length
    to the taut rest length minus the pull, and can only pull: force in [-F, 0], F
    `tendon_force_limit_n`. With `mujoco.hole_friction` the tendons rub in the holes: each
    has, beside its actuated path, its path from every hole it slides through to its
    anchor (`PhysicalArm._hole_friction`). The targets are fixed rigid spheres the arm's
    links collide with; the three VL53L0X are bundles of rays that see only the targets
    (`PhysicalArm.ranges_mm`)."""
    r, p = cfg.robot, cfg.mujoco
    link = r.unit_length_mm * MM / p.links_per_unit
    k_unit = r.axial_stiffness_n_per_mm / MM * r.units_per_section
    preload_q = r.spring_preload_n / k_unit
    solid_q = -(1.0 - r.solid_length_ratio) * r.unit_length_mm * MM
    friction_solref = f'solreffriction="{FRICTION_TIMECONST_STEPS * p.timestep_s:.9g} 1" ' \
                      'solimpfriction="0.999 0.999 0.001"'

    def holes(section: int, z: float, unit: int) -> list[str]:
        d = r.tendon_offset_mm[section] * MM
        return [f'<site name="h{unit}_{section}_{k}" size="0.001" '
                f'pos="{_vec((d * math.cos(b), d * math.sin(b), z))}"/>'
                for k, b in enumerate(r.route_angle_rad)]

    body: list[str] = holes(0, 0.0, -1)
    closing: list[str] = []
    units = r.sections * r.units_per_section
    for unit in range(units):
        section = unit // r.units_per_section
        radius = r.outer_diameter_mm[section] / 2 * MM
        ei = r.bending_stiffness_nmm2[section] * MM**2  # N mm^2 -> N m^2
        for i in range(p.links_per_unit):
            pos = (0.0, 0.0, 0.0 if unit == i == 0 else link)
            body.append(f'<body name="l{unit}_{i}" pos="{_vec(pos)}">')
            body.append(f'<joint name="b{unit}_{i}" type="ball" pos="0 0 {link / 2:.9g}" '
                        f'stiffness="{ei / link:.9g}" '
                        f'damping="{p.bend_damping_nms_per_rad:.9g}" '
                        f'frictionloss="{p.bend_friction_nm:.9g}" {friction_solref}/>')
            if i == 0:
                body.append(f'<joint name="s{unit}" type="slide" axis="0 0 1" '
                            f'stiffness="{k_unit:.9g}" springref="{preload_q:.9g}" '
                            f'damping="{p.axial_damping_ns_per_mm / MM:.9g}" '
                            f'limited="true" range="{solid_q:.9g} 0"/>')
            body.append(f'<geom name="g{unit}_{i}" type="capsule" '
                        f'fromto="0 0 0 0 0 {link:.9g}" size="{radius:.9g}" '
                        f'mass="{p.unit_mass_kg / p.links_per_unit:.9g}"/>')
            closing.append("</body>")
        body += holes(section, link, unit)
        if unit % r.units_per_section == r.units_per_section - 1 and section + 1 < r.sections:
            body += holes(section + 1, link, unit)
        if unit == units - 1:
            body.append(f'<site name="tip" size="0.001" pos="0 0 {link:.9g}"/>')
    body += closing[::-1]

    def spatial(name: str, sites: Sequence[str], more: str = "") -> str:
        return (f'<spatial name="{name}" width="0.0005"{" " + more if more else ""}>'
                + "".join(f'<site site="{s}"/>' for s in sites) + "</spatial>")

    tendons, actuators, from_holes = [], [], []
    force = tendon_force_limit_n(cfg)
    for m, holes_of in enumerate(tendon_holes(cfg)):
        sites = [s for hole in holes_of for s in hole]
        tendons.append(spatial(f"t{m}", sites))
        actuators.append(f'<position name="a{m}" tendon="t{m}" '
                         f'kp="{p.tendon_stiffness_n_per_mm / MM:.9g}" dampratio="1" '
                         f'forcelimited="true" forcerange="{-force:.9g} 0"/>')
        if p.hole_friction > 0:  # from each hole the tendon slides through to its anchor
            for h in range(1, len(holes_of) - 1):
                from_holes.append(spatial(f"t{m}_from{h}",
                                       [s for hole in holes_of[h:] for s in hole],
                                       f'frictionloss="0" {friction_solref}'))
    spheres = [f'<geom name="target{i}" type="sphere" size="{t.radius_mm * MM:.9g}" '
               f'pos="{_vec(np.asarray(t.center_mm) * MM)}" contype="0" conaffinity="1" '
               f'group="{TARGETS_GROUP}" rgba="0.9 0.3 0.2 1"/>'
               for i, t in enumerate(targets)]
    contact = f"{CONTACT_TIMECONST_STEPS * p.timestep_s:.9g} 1"
    gravity = "0 0 -9.81" if p.gravity else "0 0 0"
    return f"""<mujoco model="tendril">
  <option timestep="{p.timestep_s:.9g}" gravity="{gravity}" integrator="implicitfast"/>
  <default><geom contype="1" conaffinity="0" friction="0.5" solref="{contact}"/></default>
  <worldbody>
    {"".join(spheres)}
    {"".join(body)}
  </worldbody>
  <tendon>{"".join(tendons + from_holes)}</tendon>
  <actuator>{"".join(actuators)}</actuator>
</mujoco>"""


def tendon_holes(cfg: Config) -> list[list[tuple[str, ...]]]:
    """Each tendon's (motor order) holes from the base to its anchor, the top plate of its
    section: a hole is its sites, two where the tendon crosses at a section's top plate
    from that section's offset to the next one's."""
    r = cfg.robot
    paths = []
    for section in range(r.sections):
        for k in range(ROUTES):
            holes: list[tuple[str, ...]] = [(f"h-1_0_{k}",)]
            for unit in range((section + 1) * r.units_per_section):
                j = unit // r.units_per_section
                if unit % r.units_per_section == r.units_per_section - 1 and j < section:
                    holes.append((f"h{unit}_{j}_{k}", f"h{unit}_{j + 1}_{k}"))
                else:
                    holes.append((f"h{unit}_{j}_{k}",))
            paths.append(holes)
    return paths


class _Holes:
    """The holes a tendon slides through (all but its first, in the base, and its anchor),
    as index arrays over every tendon's, for `PhysicalArm._hole_friction`."""

    def __init__(self, model: mujoco.MjModel, cfg: Config) -> None:
        rows = [(m, h, holes) for m, holes in enumerate(tendon_holes(cfg))
                for h in range(1, len(holes) - 1)]

        def sites(pick) -> NDArray[np.int64]:
            return np.array([model.site(pick(holes, h)).id for _, h, holes in rows])

        self.before_last = sites(lambda holes, h: holes[h - 1][-1])
        self.at_first = sites(lambda holes, h: holes[h][0])
        self.at_last = sites(lambda holes, h: holes[h][-1])
        self.after_first = sites(lambda holes, h: holes[h + 1][0])
        self.tendon = np.array([m for m, _, _ in rows])
        self.paths = np.array([model.tendon(f"t{m}_from{h}").id for m, h, _ in rows])
        self.earlier = np.array([[float(m == n and k < h) for n, k, _ in rows]
                                 for m, h, _ in rows])
        """(rows, rows) 1 where the column's hole comes before the row's on its tendon."""


def cone_rays(half_angle_rad: float, rings: int) -> NDArray[np.float64]:
    """(1 + 3 rings (rings + 1), 3) unit directions sampling a cone about +z: its axis, and
    ring k of 6k rays at k / rings of the half angle, the last on the cone's edge."""
    rays = [(0.0, 0.0, 1.0)]
    for k in range(1, rings + 1):
        theta = half_angle_rad * k / rings
        rays += [(math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                  math.cos(theta)) for phi in np.arange(6 * k) * 2 * math.pi / (6 * k)]
    return np.array(rays)


class PhysicalArm:
    """The arm in MuJoCo, its tendons held `pull_mm` shorter than their taut rest paths
    (motor order, m = 3*section + route), with the spheres `targets` on the bench. Inside
    MuJoCo everything is in metres, kilograms and seconds; this API takes and gives
    millimetres (docs/protocol.md, Conventions)."""

    def __init__(self, cfg: Config, targets: Sequence[Target] = ()) -> None:
        self.cfg = cfg
        self._build(targets)
        mujoco.mj_forward(self.model, self.data)
        self.rest_length_m = self.data.ten_length[:cfg.robot.motor_count].copy()
        """(9,) each tendon's path with the arm straight at rest length."""
        self._sensor_frames()
        self.set_pulls(np.zeros(cfg.robot.motor_count))
        self.settle(1.0)  # the tendons take up the springs' preload
        self.data.time = 0.0

    def _build(self, targets: Sequence[Target]) -> None:
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.cfg, targets))
        self.data = mujoco.MjData(self.model)
        r, lpu = self.cfg.robot, self.cfg.mujoco.links_per_unit
        links = [(u, i) for u in range(r.sections * r.units_per_section) for i in range(lpu)]
        self._links = [self.model.body(f"l{u}_{i}").id for u, i in links]
        self._link_geoms = [self.model.geom(f"g{u}_{i}").id for u, i in links]
        self._targets = [self.model.geom(f"target{i}").id for i in range(len(targets))]
        centres_mm, radii_mm = target_arrays(targets)
        self._centres_m, self._radii_m = centres_mm * MM, radii_mm * MM
        self._tip = self.model.site("tip").id
        self._tip_body = int(self.model.site_bodyid[self._tip])
        self._link_m = r.unit_length_mm * MM / lpu
        self._slides = [self.model.joint(f"s{u}").qposadr[0]
                        for u in range(r.sections * r.units_per_section)]
        self._holes = _Holes(self.model, self.cfg) if self.cfg.mujoco.hole_friction > 0 \
            else None

    def _hole_friction(self) -> None:
        """Each tendon's dry friction at each hole it slides through, from its tension now
        and the angle it wraps there (capstan: T (1 - exp(-mu theta)), T falling from the
        spool by exp(-mu theta) at each hole before), as the friction loss of its path from
        that hole to its anchor: the plates can then move along the tendon only against it."""
        h, mu, xpos = self._holes, self.cfg.mujoco.hole_friction, self.data.site_xpos
        into = xpos[h.at_first] - xpos[h.before_last]
        out = xpos[h.after_first] - xpos[h.at_last]
        cos = np.einsum("ij,ij->i", into, out) / np.sqrt(
            np.einsum("ij,ij->i", into, into) * np.einsum("ij,ij->i", out, out))
        wrap = np.arccos(np.clip(cos, -1.0, 1.0))
        reaching = self.tension_n()[h.tendon] * np.exp(-mu * (h.earlier @ wrap))
        self.model.tendon_frictionloss[h.paths] = reaching * (1.0 - np.exp(-mu * wrap))

    def _advance(self, steps: int) -> None:
        """`steps` MuJoCo steps, the holes' friction brought up to date every RAMP_STEPS."""
        if self._holes is None:
            mujoco.mj_step(self.model, self.data, nstep=steps)
            return
        for done in range(0, steps, RAMP_STEPS):
            self._hole_friction()
            mujoco.mj_step(self.model, self.data, nstep=min(RAMP_STEPS, steps - done))

    def move_targets(self, targets: Sequence[Target]) -> None:
        """Put the spheres `targets` on the bench instead, the arm's motion going on as it
        was: the model is built again and the state carried over."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        self._build(targets)
        mujoco.mj_setState(self.model, self.data, state, spec)
        mujoco.mj_forward(self.model, self.data)  # the new data's forces, too

    def _sensor_frames(self) -> None:
        """Each sensor's link, origin in that link's frame and ray directions in it
        (sensors.along_section_mm on the distal section; the azimuth, mount radius and
        tilt as in tendril.kinematics.sensor_poses)."""
        r, s = self.cfg.robot, self.cfg.sensors
        lpu = self.cfg.mujoco.links_per_unit
        link_mm = r.unit_length_mm / lpu
        at = min(int(s.along_section_mm // link_mm), r.units_per_section * lpu - 1)
        self._sensor_link = self._links[(r.sections - 1) * r.units_per_section * lpu + at]
        z = s.along_section_mm - at * link_mm
        rays = cone_rays(math.radians(s.cone_deg) / 2, self.cfg.mujoco.ray_rings)
        origins, directions = [], []
        for azimuth, tilt in zip(s.azimuth_deg, s.tilt_deg, strict=True):
            a, t = math.radians(azimuth), math.radians(tilt)
            radial = np.array([math.cos(a), math.sin(a), 0.0])
            axis = math.sin(t) * radial + np.array([0.0, 0.0, math.cos(t)])
            across = np.cross(axis, radial)
            across /= np.linalg.norm(across)
            basis = np.column_stack([np.cross(across, axis), across, axis])
            origins.append(s.mount_radius_mm * radial * MM + [0.0, 0.0, z * MM])
            directions.append(rays @ basis.T)
        self._sensor_origin_local = np.array(origins)
        self._ray_local = np.array(directions)  # (sensors, rays, 3)

    @property
    def t_s(self) -> float:
        return float(self.data.time)

    def set_pulls(self, pull_mm: ArrayLike) -> None:
        """Hold each tendon `pull_mm` (9,) shorter than its taut rest path; a negative pull
        pays it out, and it goes slack."""
        self.data.ctrl[:] = self.rest_length_m - np.asarray(pull_mm, float) * MM

    def pulls_mm(self) -> NDArray[np.float64]:
        """(9,) the pulls the tendons are held at."""
        return (self.rest_length_m - self.data.ctrl) / MM

    def step(self, dt_s: float) -> None:
        """Advance `dt_s` (rounded to whole MuJoCo steps) with the pulls held."""
        self._advance(self._steps(dt_s))
        self._positions()

    def _positions(self) -> None:
        """The bodies, sites, tendons and contacts of the state reached (mj_step leaves
        them as they were at the start of its last step)."""
        mujoco.mj_fwdPosition(self.model, self.data)

    def ramp(self, pull_mm: ArrayLike, dt_s: float) -> None:
        """Advance `dt_s`, the pulls moving at a constant speed to `pull_mm` in steps of
        RAMP_STEPS MuJoCo steps, as the spools turn through a tick (a jump would jerk the
        tendons by up to a tick's travel times their 50 N/mm)."""
        start, end = self.data.ctrl.copy(), self.rest_length_m - np.asarray(pull_mm, float) * MM
        steps = self._steps(dt_s)
        for done in range(0, steps, RAMP_STEPS):
            n = min(RAMP_STEPS, steps - done)
            self.data.ctrl[:] = start + (end - start) * ((done + n) / steps)
            self._advance(n)
        self._positions()

    def push(self, force_n: ArrayLike) -> None:
        """Apply `force_n` (3,), base frame, at the tip plate's body until pushed again."""
        self.data.xfrc_applied[self._tip_body, :3] = np.asarray(force_n, float)

    def _steps(self, dt_s: float) -> int:
        return max(round(dt_s / self.model.opt.timestep), 1)

    def tension_n(self) -> NDArray[np.float64]:
        """(9,) each tendon's tension: the actuator's pull, >= 0."""
        return -self.data.actuator_force.copy()

    def slack(self) -> NDArray[np.bool_]:
        """(9,) tendons whose path is shorter than their spools allow (1 um): no tension."""
        return self.data.ten_length[:len(self.data.ctrl)] < self.data.ctrl - 1e-6

    def clamped(self) -> NDArray[np.bool_]:
        """(sections,) sections whose every unit's spring is at its rest or solid stop
        (within 10 um)."""
        r = self.cfg.robot
        q = self.data.qpos[self._slides]
        solid = -(1.0 - r.solid_length_ratio) * r.unit_length_mm * MM
        stopped = (q > -1e-5) | (q < solid + 1e-5)
        return stopped.reshape(r.sections, r.units_per_section).all(axis=1)

    def settle(self, max_s: float = 3.0, tip_speed_mm_s: float = 0.1) -> float:
        """Step until the tip moves slower than `tip_speed_mm_s` over 10 ms, or `max_s`
        has passed; the simulated seconds it took."""
        start, window = self.data.time, 0.01
        while self.data.time - start < max_s:
            before = self.tip_mm()
            self.step(window)
            if np.linalg.norm(self.tip_mm() - before) < tip_speed_mm_s * window:
                break
        return float(self.data.time - start)

    def tip_mm(self) -> NDArray[np.float64]:
        """(3,) centre of the tip plate."""
        return self.data.site_xpos[self._tip] / MM  # a new array

    def tip_axis(self) -> NDArray[np.float64]:
        """(3,) unit tangent of the arm at its tip."""
        return self.data.site_xmat[self._tip].reshape(3, 3)[:, 2].copy()

    def backbone_mm(self) -> NDArray[np.float64]:
        """(links + 1, 3) the base, then the top of every link: a unit's last is its plate,
        the arm's last the tip plate's centre."""
        axes = self.data.xmat[self._links][:, 2::3]  # each link's z: its matrix's third column
        tops = self.data.xpos[self._links] + axes * self._link_m
        return np.vstack([np.zeros(3), tops]) / MM

    def _sensor_frame(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The sensors' origins (3, 3) in m, and the rotation of their link."""
        rotation = self.data.xmat[self._sensor_link].reshape(3, 3)
        return self.data.xpos[self._sensor_link] + self._sensor_origin_local @ rotation.T, rotation

    def sensor_poses_mm(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Origins (3, 3) in mm and unit optical axes (3, 3) of the sensors."""
        origins, rotation = self._sensor_frame()
        return origins / MM, self._ray_local[:, 0] @ rotation.T

    def ranges_mm(self) -> NDArray[np.float64]:
        """(3,) each sensor's distance to the nearest target surface any of its rays meets
        (mm; inf for none, 0 with the sensor inside a target)."""
        origins, rotation = self._sensor_frame()
        rays = self._ray_local.shape[1]
        geom, dist = np.empty(rays, np.int32), np.empty(rays)
        ranges = np.full(len(origins), np.inf)
        for i, origin in enumerate(origins):
            if len(self._radii_m) and np.any(np.linalg.norm(self._centres_m - origin, axis=1)
                                             <= self._radii_m):
                ranges[i] = 0.0
                continue
            vectors = (self._ray_local[i] @ rotation.T).ravel()
            mujoco.mj_multiRay(self.model, self.data, origin, vectors, SEEN_GROUPS, True, -1, geom,
                               dist, None, rays, FAR_M)
            hit = dist[geom >= 0]
            if hit.size:
                ranges[i] = hit.min() / MM
        return ranges

    def gap_mm(self) -> float:
        """Signed distance between the arm's surface and the nearest target's (mm): below 0
        the arm sinks into it; inf with no targets."""
        gaps = [mujoco.mj_geomDistance(self.model, self.data, link, target, FAR_M, None)
                for target in self._targets for link in self._link_geoms]
        return min(gaps, default=math.inf) / MM
