"""Every setting of tendril in one TOML file, loaded into frozen dataclasses. Defaults are the
arm of the paper (Donato et al., section II; each one's source in docs/physics.md,
Parameters and their sources)."""

from __future__ import annotations

import dataclasses
import math
import shlex
import tomllib
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from tendril.messages import SECTIONS as PROTOCOL_SECTIONS
from tendril.messages import SENSORS as PROTOCOL_SENSORS

ROUTES = 3
"""Tendons per section, one per actuation route, 120 degrees apart (paper II)."""


class ConfigError(ValueError):
    """A config file that cannot be used: an unknown key, a wrong type or a list of the
    wrong length; the message names the key and the file."""


@dataclass(frozen=True)
class Robot:
    """Geometry and stiffness of the modular continuum arm. Each value says its source: the
    paper (II, Fig. 1; IV.A), or an assumption with its reason (the paper gives no offset,
    stiffness or preload)."""

    sections: int = 3
    """Paper II: three serially concatenated modular sections."""
    units_per_section: int = 2
    """Paper II: a section is two activation units."""
    unit_length_mm: float = 42.0
    """Paper II: rest length of an activation unit's spring backbone (h = 42 mm)."""
    outer_diameter_mm: tuple[float, ...] = (50.0, 45.0, 40.0)
    """Plate diameter per section, base to tip. Paper II: "from 50 mm to 40 mm"; the
    middle 45 mm is an assumption, a linear taper."""
    tendon_offset_mm: tuple[float, ...] = (20.0, 18.0, 16.0)
    """Radial offset d of the tendon-guiding holes per section. Assumption: 5 mm inside each
    plate's rim (the paper gives no offset)."""
    route_angle_deg: tuple[float, ...] = (0.0, 120.0, 240.0)
    """Angle beta_k of actuation route k around the arm, from +x toward +y. Paper II: holes
    120 degrees apart; where the first stands is this project's convention."""
    max_bend_deg: float = 60.0
    """Bending angle of the whole arm at its largest bend (paper IV.A)."""
    kappa_max_per_mm: tuple[float, ...] = (0.45 / 20.0, 0.45 / 18.0, 0.45 / 16.0)
    """Curvature of each section at its maximum bend, which normalises alpha
    (docs/protocol.md, Conventions): the bend that presses its inner side to the solid length,
    (1 - solid_length_ratio) / d_j. (Not the 60 degrees of the whole arm seen in the
    paper: alpha would then reach 1 at the explored bend and straighten the arm.)"""
    solid_length_ratio: float = 0.55
    """A section cannot compress below this fraction of its rest length (spring solid).
    Assumption: a compression spring's usual solid height (the paper gives none)."""
    bending_stiffness_nmm2: tuple[float, ...] = (3.125e4, 2.53e4, 2.0e4)
    """EI per section of the spring backbone with its rubber bands, base to tip. The bands
    sit at the rim, so EI grows with the square of the diameter (50, 45, 40 mm); that
    makes EI_j / d_j fall from base to tip, which a uniform bend needs to keep every
    tendon of a route taut (a distal tendon's moment d_j * T is largest proximally).
    Assumption: the paper gives no stiffness; only the ratios shape a quasi-static bend."""
    axial_stiffness_n_per_mm: float = 0.5
    """Axial stiffness of a section's spring backbone. Assumption (the paper gives none)."""
    spring_preload_n: float = 10.0
    """Axial force of the preloaded spring at rest length: it keeps every tendon taut
    (paper II: "the system always remains in tension"), so the antagonists of a bend
    hold and the section shortens rather than letting them go slack. The value is an
    assumption."""

    @property
    def section_length_mm(self) -> float:
        return self.unit_length_mm * self.units_per_section

    @property
    def motor_count(self) -> int:
        return self.sections * ROUTES

    @property
    def route_angle_rad(self) -> tuple[float, ...]:
        return tuple(math.radians(a) for a in self.route_angle_deg)


@dataclass(frozen=True)
class Motors:
    """The nine Dynamixel XM430-W210-R servos at the base, motor m = 3*section + route."""

    port: str = "/dev/ttyUSB0"
    baudrate: int = 57600
    ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9)
    direction: tuple[int, ...] = (1, 1, 1, 1, 1, 1, 1, 1, 1)
    """+1 when a positive tick count winds the tendon in, -1 when it pays it out."""
    spool_radius_mm: float = 10.0
    ticks_per_rev: int = 4096
    max_pull_mm: float = 40.0
    profile_velocity_rpm: float = 30.0
    profile_acceleration_rpm2: float = 2000.0
    current_limit_ma: float = 1000.0
    """The servos' current, hence tendon tension, limit (current-based position mode)."""
    state_rate_hz: float = 20.0
    """Driver bus cycles per second: the goal written, motor/state read and published.
    A cycle of the nine servos takes about 50 ms at the factory 57600 baud, 7 ms at 1 Mbps."""
    max_comm_failures: int = 10
    """Bus cycles failing in a row (no or corrupt status) before the driver stops."""
    calibration_file: str = "~/.config/tendril/servos.toml"
    """Where `python -m drivers.dynamixel --calibrate` keeps each tendon's zero
    (drivers/calibration.py); the driver refuses to start without it."""
    zero_tolerance_mm: float = 2.0
    """At start, a tendon may be this far outside [0, max_pull_mm] of its calibrated zero
    (a restart after a crash finds it pulled, and holds it there); farther, and the
    driver refuses to start."""
    tension_current_ma: float = 20.0
    """After a power cycle a servo knows its angle within one turn only, so a tendon that
    reads pulled beyond `zero_tolerance_mm` may as well be slack by the rest of the turn.
    Held there, a pulled tendon loads its servo: with less than this |Present Current|
    the driver takes it for slack and refuses to start (docs/hardware.md)."""


@dataclass(frozen=True)
class Sensors:
    """The three VL53L0X time-of-flight sensors around the distal section (paper II: three
    "distributed around the circumference of the distal modular section"; where and how
    tilted the paper does not say, so those are assumptions)."""

    azimuth_deg: tuple[float, ...] = (60.0, 180.0, 300.0)
    """Where each sensor sits around the distal section, measured like the routes.
    Assumption: evenly, between the routes."""
    tilt_deg: tuple[float, ...] = (30.0, 30.0, 30.0)
    """Angle between each sensor's optical axis and the tip axis, tilted outward.
    Assumption."""
    mount_radius_mm: float = 20.0
    """Assumption: on the distal plate's rim (40 mm across, paper II)."""
    along_section_mm: float = 84.0
    """Distance of the sensor ring from the base of the distal section. Assumption: at its
    tip plate."""
    cone_deg: float = 25.0
    """The field of view (VL53L0X datasheet, DS11555: 25 degrees)."""
    max_range_mm: float = 2000.0
    """Paper II and the datasheet: "up to 2 m"."""
    no_target_mm: float = 8190.0
    """What the device reads with no target in range (the ST API's out-of-range value)."""
    timing_budget_s: float = 0.033
    """The ST API's default measurement timing budget (UM2039: 33 ms)."""
    noise_mm: float = 1.0
    noise_fraction: float = 0.01
    """Range noise standard deviation: noise_mm + noise_fraction * range. Assumption, of the
    order of the datasheet's ranging accuracy (DS11555: +-3% indoors)."""
    i2c_bus: int = 1
    """The bus the sensors share, /dev/i2c-<i2c_bus>."""
    i2c_addresses: tuple[int, ...] = (0x30, 0x31, 0x32)
    """7-bit address of each sensor; the driver moves a sensor still at the power-up
    address 0x29 to the first of these that does not answer (docs/hardware.md)."""
    max_read_errors: int = 10
    """Consecutive failed reads of one sensor after which the proximity driver stops (a
    sensor found power-cycled or reset and brought back does not count, docs/hardware.md)."""
    mux_address: int = 0
    """7-bit address of a TCA9548A I2C multiplexer in front of the sensors (0x70-0x77, set
    by its A2-A0 pins), or 0 for none."""
    mux_channels: tuple[int, ...] = ()
    """With a multiplexer: the channel (0-7) each sensor is wired to. Sensors on different
    channels may share an address, e.g. all stay at 0x29."""

    def mux_problem(self) -> str | None:
        """What is wrong with the multiplexer keys, naming the key; None when they fit."""
        if self.mux_address == 0:
            if self.mux_channels:
                return "'sensors.mux_channels' is set but 'sensors.mux_address' is 0 (no mux)"
            return None
        if not 0x70 <= self.mux_address <= 0x77:
            return (f"'sensors.mux_address' must be 0 (no multiplexer) or a TCA9548A address "
                    f"0x70-0x77, got 0x{self.mux_address:02X}")
        if len(self.mux_channels) != len(self.i2c_addresses):
            return (f"'sensors.mux_channels' needs one channel per sensor "
                    f"({len(self.i2c_addresses)} values), got {len(self.mux_channels)}")
        if any(not 0 <= c <= 7 for c in self.mux_channels):
            return f"'sensors.mux_channels' values must be 0-7, got {list(self.mux_channels)}"
        placed = list(zip(self.mux_channels, self.i2c_addresses, strict=True))
        for channel, address in placed:
            if placed.count((channel, address)) > 1:
                return (f"'sensors.i2c_addresses' and 'sensors.mux_channels': two sensors at "
                        f"0x{address:02X} on channel {channel}; give them different channels "
                        "or addresses")
        return None


@dataclass(frozen=True)
class Controller:
    """Behaviour parameters (paper III and IV.C-D)."""

    steps_per_rotation: int = 100
    """Circular shift: bending directions per full counter-clockwise rotation (IV.C)."""
    step_s: float = 0.06
    """Seconds each direction is held, so that the servos follow the sweep: 3 of the
    simulator's 20 ms ticks. Counted on the readings' clock (simulated time in lockstep,
    wall time on the arm), so the sweep turns at one rate whatever the sensors' rate."""
    rotations: int = 6
    """Rotations of the exploration; the amplitude rises after each one."""
    amplitude_start_mm: float = 2.0
    amplitude_max_mm: float = 10.5
    """Largest proximal agonist shortening: 1.5 * d_0 * (60 deg / 3 sections) = 10.5 mm."""
    reach_amplitude_max_mm: float = 14.0
    """Tropism may grow the bend past the explored one, as resistance takes some back
    (the distal tendon then pulls 2.7 * 14 = 38 mm, within motors.max_pull_mm)."""
    early_stop: bool = False
    """End exploration once the sensed distance has passed a clear minimum."""
    early_stop_rise_mm: float = 30.0
    strategy: Literal["off", "constant", "proportional"] = "proportional"
    """Resistance to bending while reaching (IV.D, Table I)."""
    restore_mm: float = 2.0
    """Restoring length of the constant strategy."""
    reach_goal: Literal["best_record", "sensed_surface"] = "sensed_surface"
    """The bend reaching goes to. By default, beyond the paper, the least bend that touches
    the surface the whole exploration sensed, held against the resistance
    (agents/surface.py: 50 of 50 seeds of the default episode reached, 49 in MuJoCo;
    docs/sweep.md); or the paper's, that of the record of least sensed distance, then
    grown toward the sensed surface (`growth`: 50 of 50, 46 in MuJoCo), which the
    paper's protocols (docs/protocols/paper*.toml) set."""
    approach_steps: int = 50
    """Ticks to move from the last explored configuration to the best one."""
    approach_from: Literal["explored", "straight"] = "explored"
    """Where the approach to the goal starts: the last explored bend, as the sweep left it,
    or straight (the explored bend let go to straight first, `approach_steps` more ticks),
    so that the goal is replayed from rest, as a bend characterised from straight is."""
    settle_ticks: int = 40
    """Ticks to wait for the servos to arrive before judging a configuration."""
    read_back: bool = True
    """With `reach_goal = "best_record"`, beyond the paper: the best record's bend read back
    from its motor pulls through the arm model (`agents.bend.bend_of`: where the arm was
    when it sensed best, the servos lagging the sweep). False: the direction and amplitude
    stored with the record, applied through the bending primitive, as the paper does."""
    growth: bool = True
    """Tropism, with `reach_goal = "best_record"`: after arriving at the best record, grow
    the bend toward the surface the exploration sensed, a step at a time to the
    neighbouring bend the arm model brings nearest it, until it touches (agents/reach.py;
    False: hold the best record's bend, as the paper's text alone says)."""
    growth_step_mm: float = 0.25
    """Tropism: amplitude changed per growth step (the sensed surface's amplitudes too)."""
    growth_ticks: int = 5
    """Ticks each growth step is held."""
    contact_mm: float = 5.0
    """A target this close (sensed on hardware, true in the simulator) is reached."""


@dataclass(frozen=True)
class Arbiter:
    """Composition of every pull/* contribution into one safe motor goal."""

    max_rate_mm_per_s: float = 60.0
    """No tendon's goal moves faster: the arbiter's rule, applied again by the simulator and
    the servo driver to every goal they take (tendril.servo.limited)."""
    lockstep_timeout_s: float = 2.0
    lockstep_window: int = 1000
    """A stage drops a message of a tick more than this many ticks after the newest it has
    handled (docs/protocol.md, Lockstep, 9): a far tick held would never run."""
    join_ahead_ticks: int = 20
    """An agent that joins a running lockstep takes part from this many ticks after the
    newest any stage has handled (docs/protocol.md, Lockstep, 8): time for every stage
    to take the join before it gets there."""


@dataclass(frozen=True)
class Sim:
    tick_s: float = 0.02
    """Simulated seconds per tick; in realtime mode also the wall period."""
    lockstep: bool = True
    """Advance one tick only when the goal of the last one has arrived (docs/protocol.md,
    Lockstep)."""
    seed: int = 0
    """Seeds the sensors' noise, the targets' and the tendons' jitter, each its own stream."""
    target_jitter_mm: float = 0.0
    """Each target's centre moved by this standard deviation along each axis, drawn from the
    seed: set back on the bench by hand between trials, as the paper's were. 0: where the
    scenario puts it."""
    tendon_jitter_mm: float = 0.0
    """Each tendon's length off its calibrated zero by this standard deviation, drawn from
    the seed: the arm re-tensioned between trials, so that the pulls the motors report are
    not quite the tendons'. 0: every tendon at its zero."""
    scenario: str = "default"
    """A name in sim/scenarios/ or a path to a scenario TOML file."""
    placement: int = 0
    """Which placement of the scenario this episode uses (`--placement` takes its name too)."""
    replay: str = ""
    """An MCAP recording of a lockstep episode (`launch.py --record`) whose readings the
    simulator plays back tick by tick instead of simulating the arm, whatever the goals:
    the behaviours are driven by the recorded sensors ("" simulates)."""
    vary: Literal["placement", "seed"] = "placement"
    """What changes from one episode to the next when the launcher runs several (`--episodes
    0` or more than 1): `placement`, the scenario's placements in turn from sim.placement,
    then the seed one up and the placements again; `seed`, the seed one up each episode,
    the placement kept."""
    physics: Literal["kinematic", "mujoco"] = "kinematic"
    """The simulated arm: the quasi-static kinematic model (tendril.kinematics, fast) or
    the physical one in MuJoCo, with gravity, dynamics, friction and contact
    (sim/mujoco_arm.py, parameters in [mujoco], docs/physics.md)."""


@dataclass(frozen=True)
class Mujoco:
    """The physical arm's parameters beyond the robot's geometry and stiffness (sim.physics
    = "mujoco"; sources and the fit in docs/physics.md, `python -m sim.fit_physics`)."""

    links_per_unit: int = 2
    """Rigid links per activation unit: 2 keeps the tip within 0.9 mm of the kinematic
    model at about 7x realtime, 1 within 3 mm at 15x, 3 within 0.45 mm at 4.5x
    (`python -m benchmarks.bench_physics --resolutions`)."""
    timestep_s: float = 5e-4
    """MuJoCo's step, 40 per sim.tick_s. 1 ms runs faster (9x against 7x realtime) with the
    same statics, but the contacts' and the friction's time constants are 4 steps: a bend
    pressed into a target sinks 0.5 mm at 1 ms against 0.06 mm at 0.5 ms."""
    unit_mass_kg: float = 0.010
    """Assumption: an acrylic plate of 50 mm (about 7 g) with its unit of spring (3 g)."""
    tendon_stiffness_n_per_mm: float = 50.0
    """Assumption: a fibre tendon over the arm's length (EA / L about 80 N/mm) in series
    with the servo's position loop: the gain of each tendon's position actuator."""
    bend_damping_nms_per_rad: float = 0.02
    """Assumption: viscous damping of each ball joint; a step of the explored largest bend
    then settles in about 0.3 s (damping ratio 0.28 in the dominant mode)."""
    axial_damping_ns_per_mm: float = 0.005
    """Assumption: damping of each unit's spring slide, about critical for the units'
    stiffness against one another (a mode the tendons, fixed in length, do not damp)."""
    bend_friction_nm: float = 0.075
    """Dry friction of each ball joint: the tendons rubbing in the plates' holes and the
    rubber bands, lumped where the arm bends. Fitted by `python -m sim.fit_physics` to a
    loop of the stated width in a slow back-and-forth sweep (the paper's "low
    hysteresis", docs/physics.md)."""
    hole_friction: float = 0.0
    """Coefficient of friction of a tendon in a plate's hole (capstan, 0: none): at each
    hole it passes, a tendon of tension T wrapping angle theta loses T (1 - exp(-mu
    theta)) to dry friction against sliding through it, so that its tension falls along
    its length (the dominant non-ideality of tendon-driven continuum arms)."""
    gravity: bool = True
    """Gravity along -z, the arm standing vertically upward as in the paper."""
    impulse_tick: int = -1
    """The lockstep tick at which the tip plate takes the push `impulse_n_s`, to measure
    how the arm held at its command settles (sim.experiments.metrics); -1: no push."""
    impulse_n_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The push's impulse, N s along the base's x, y, z, as a constant force through that
    tick (a tap of the hand: 0.02 N s sideways moves the straight arm's tip 3.2 mm, and it
    settles within 0.5 mm in 2.4 s; the joints' dry friction holds it against 0.01)."""
    ray_rings: int = 6
    """Each VL53L0X's 25 degree cone is sampled by one ray on its axis and rings of 6, 12,
    ... rays out to its edge: 6 rings are 127 rays a sensor, 2 degrees apart, which range
    within half the device's noise of the exact cone (tests/sim/test_mujoco_arm.py)."""


@dataclass(frozen=True)
class Network:
    arm: str = "arm0"
    endpoint: str = "tcp/127.0.0.1:7447"
    mode: Literal["peer", "client"] = "peer"
    max_payload_bytes: int = 65536
    """A payload above this is dropped unread (docs/protocol.md, Transport). The largest an
    agent hears is about 1 kB (sim/truth with its 31 backbone points and one target; 3.5 kB
    with 64 targets); a log line with a traceback a few kB: 64 KiB leaves them 20 times
    that, and keeps a flood of large payloads from costing an agent time to unpack."""
    inbox_per_key: int = 1000
    """At most this many messages of one key (in secure mode, of one publisher) wait for an
    agent; beyond, they are dropped and counted (docs/security.md): a flood leaves neither
    memory behind nor the other keys' messages waiting. In lockstep a key has one or two
    waiting."""


@dataclass(frozen=True)
class Security:
    """Secure mode (docs/security.md): TLS with certificates both ways, a password per
    identity, and the router's access control. `launch.py --secure` turns it on."""

    enabled: bool = False
    dir: str = "~/.config/tendril/secure"
    """This machine's folder written by `python -m tendril.security init` (ca.pem, cert.pem,
    key.pem, credentials.txt); on the router's machine it holds every identity's password."""
    user: str = "operator"
    """The identity of the launcher and the network tools; an agent's is its name."""
    max_put_hz: float = 2000.0
    """The router takes at most this many puts a second from one session on one key of the
    arm (Zenoh's downsampling at its ingress; 0: no limit): a flood by an admitted identity
    reaches the agents at this rate at most (docs/security.md). A lockstep agent puts once
    a key a tick, a few hundred a second here: keep it well above the arm's tick rate, as a
    put that comes sooner than 1/max_put_hz after the one before is dropped."""


@dataclass(frozen=True)
class Logging:
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"


@dataclass(frozen=True)
class Config:
    robot: Robot = field(default_factory=Robot)
    motors: Motors = field(default_factory=Motors)
    sensors: Sensors = field(default_factory=Sensors)
    controller: Controller = field(default_factory=Controller)
    arbiter: Arbiter = field(default_factory=Arbiter)
    sim: Sim = field(default_factory=Sim)
    mujoco: Mujoco = field(default_factory=Mujoco)
    network: Network = field(default_factory=Network)
    security: Security = field(default_factory=Security)
    logging: Logging = field(default_factory=Logging)


def load(path: str | Path | None = None) -> Config:
    """The config of `path` (a TOML file) over the paper's defaults; None gives the defaults.
    A file only needs the keys it changes:

        [robot]
        tendon_offset_mm = [20.0, 18.0, 16.0]

        [controller]
        steps_per_rotation = 100
    """
    if path is None:
        return _checked(Config(), "<defaults>")
    path = Path(path)
    data = read_toml(path, "config", ConfigError)
    return _checked(_build(Config, data, str(path), ""), str(path))


def parse_value(text: str) -> Any:
    """A value given on the command line (`--set KEY=VALUE`, `tendril set KEY VALUE`): TOML,
    or a bare word taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_settings(items: Sequence[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` items as {dotted key: value}; ConfigError for one without '='."""
    settings: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item}: expected KEY=VALUE, e.g. sim.seed=3")
        settings[key.strip()] = parse_value(value)
    return settings


PROFILES = Path(__file__).with_name("profiles")
"""Named sets of settings, one TOML file each (`--profile NAME`): tendril/profiles/."""


def profile_names() -> list[str]:
    return sorted(p.stem for p in PROFILES.glob("*.toml"))


def profile(name: str) -> dict[str, Any]:
    """The settings of profile `name` ({dotted key: value}, as `--set` gives them), checked
    against the config; ConfigError naming the profile's file or the profiles there are."""
    path = PROFILES / f"{name}.toml"
    if not path.is_file():
        raise ConfigError(f"no profile '{name}' (there are: {', '.join(profile_names())})")
    settings = read_toml(path, "profile", ConfigError)
    override(load(), settings, where=str(path))
    return settings


def load_set(path: str | Path | None, items: Sequence[str],
             more: dict[str, Any] | None = None) -> Config:
    """The config of the file at `path` (None: the paper's), with the `--set KEY=VALUE`
    `items` over it, then `more`; ConfigError naming the file or the key."""
    settings = {**parse_settings(items), **(more or {})}
    cfg = load(path)
    return override(cfg, settings) if settings else cfg


def command_with(command: str, path: str | None, items: Sequence[str]) -> str:
    """`command` with the `--config` and `--set` items that give the same config as
    `load_set(path, items)`, quoted for a shell: a hint that works as printed."""
    return " ".join([command, *([f"--config {shlex.quote(path)}"] if path else []),
                     *(f"--set {shlex.quote(item)}" for item in items)])


def value_of(cfg: Config, key: str) -> Any:
    """The value of the dotted `key` (`controller.restore_mm`); ConfigError naming it."""
    table, _, name = key.partition(".")
    try:
        return getattr(getattr(cfg, table), name)
    except AttributeError:
        raise ConfigError(f"no config key '{key}'") from None


def loads(text: str, where: str) -> Config:
    """The config of the TOML `text` over the paper's defaults; `where` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: not valid TOML: {e}") from None
    return _checked(_build(Config, data, where, ""), where)


def read_toml(path: Path, what: str, error: type[ValueError]) -> dict[str, Any]:
    """The TOML file at `path`; `error` saying that the `what` file does not exist or is
    not TOML."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{what} file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None


def override(cfg: Config, settings: dict[str, Any], where: str = "--set") -> Config:
    """`cfg` with dotted keys replaced, e.g. {"sim.seed": 3}, checked like a file."""
    tables: dict[str, dict[str, Any]] = {}
    for dotted, value in settings.items():
        table, _, key = dotted.partition(".")
        tables.setdefault(table, {})[key] = value
    data = {name: {**dataclasses.asdict(getattr(cfg, name)), **values}
            for name, values in tables.items()}
    rebuilt = _build(Config, _as_toml_values(data), where, "")
    return _checked(dataclasses.replace(cfg, **{n: getattr(rebuilt, n) for n in tables}), where)


def dump(cfg: Config) -> str:
    """`cfg` as a TOML file that `load` reads back to an equal Config."""
    lines = []
    for table in dataclasses.fields(cfg):
        lines.append(f"[{table.name}]")
        for key, value in dataclasses.asdict(getattr(cfg, table.name)).items():
            lines.append(f"{key} = {toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def _as_toml_values(data: dict[str, Any]) -> dict[str, Any]:
    """Tuples as lists, as a TOML file would give them."""
    return {k: _as_toml_values(v) if isinstance(v, dict) else
            list(v) if isinstance(v, tuple) else v for k, v in data.items()}


def _build(cls: type, data: Any, where: str, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: [{prefix.rstrip('.')}] must be a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    values = {}
    for key, value in data.items():
        if key not in names:
            raise ConfigError(
                f"{where}: unknown key '{prefix}{key}' (known: {', '.join(sorted(names))})"
            )
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            values[key] = _build(hint, value, where, f"{prefix}{key}.")
        else:
            values[key] = _coerce(hint, value, where, f"{prefix}{key}")
    return cls(**values)


def _coerce(hint: Any, value: Any, where: str, key: str) -> Any:
    origin = get_origin(hint)
    if origin is tuple:
        item = get_args(hint)[0]
        if not isinstance(value, list):
            raise ConfigError(f"{where}: '{key}' must be a list, got {value!r}")
        return tuple(_coerce(item, v, where, key) for v in value)
    if origin is Literal:
        if value not in get_args(hint):
            choices = ", ".join(repr(a) for a in get_args(hint))
            raise ConfigError(f"{where}: '{key}' must be one of {choices}, got {value!r}")
        return value
    if origin is types.UnionType:
        raise TypeError(f"config field {key} has an unsupported type {hint}")
    ok = {
        float: isinstance(value, int | float) and not isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        bool: isinstance(value, bool),
        str: isinstance(value, str),
    }[hint]
    if not ok:
        raise ConfigError(f"{where}: '{key}' must be {hint.__name__}, got {value!r}")
    if hint is float and not math.isfinite(value):
        raise ConfigError(f"{where}: '{key}' must be finite, got {value!r}")
    return hint(value)


def _checked(cfg: Config, where: str) -> Config:
    """Cross-field checks: list lengths that follow from the counts."""
    robot, n_motors, n_sensors = cfg.robot, cfg.robot.motor_count, len(cfg.sensors.azimuth_deg)
    if (robot.sections, n_sensors) != (PROTOCOL_SECTIONS, PROTOCOL_SENSORS):
        raise ConfigError(
            f"{where}: the protocol carries {PROTOCOL_SECTIONS} sections and {PROTOCOL_SENSORS} "
            f"sensors (docs/protocol.md); got robot.sections = {robot.sections} and "
            f"{n_sensors} values in sensors.azimuth_deg"
        )
    lengths = {
        "robot.outer_diameter_mm": (robot.outer_diameter_mm, robot.sections),
        "robot.tendon_offset_mm": (robot.tendon_offset_mm, robot.sections),
        "robot.kappa_max_per_mm": (robot.kappa_max_per_mm, robot.sections),
        "robot.bending_stiffness_nmm2": (robot.bending_stiffness_nmm2, robot.sections),
        "robot.route_angle_deg": (robot.route_angle_deg, ROUTES),
        "motors.ids": (cfg.motors.ids, n_motors),
        "motors.direction": (cfg.motors.direction, n_motors),
        "sensors.tilt_deg": (cfg.sensors.tilt_deg, n_sensors),
        "sensors.i2c_addresses": (cfg.sensors.i2c_addresses, n_sensors),
    }
    for key, (values, expected) in lengths.items():
        if len(values) != expected:
            raise ConfigError(f"{where}: '{key}' needs {expected} values, got {len(values)}")
    positive = {
        "robot.unit_length_mm": robot.unit_length_mm,
        "motors.spool_radius_mm": cfg.motors.spool_radius_mm,
        "sim.tick_s": cfg.sim.tick_s,
        "motors.state_rate_hz": cfg.motors.state_rate_hz,
        "motors.max_comm_failures": cfg.motors.max_comm_failures,
        "sensors.max_read_errors": cfg.sensors.max_read_errors,
        "sensors.timing_budget_s": cfg.sensors.timing_budget_s,
        "controller.steps_per_rotation": cfg.controller.steps_per_rotation,
        "controller.step_s": cfg.controller.step_s,
        "arbiter.lockstep_window": cfg.arbiter.lockstep_window,
        "arbiter.join_ahead_ticks": cfg.arbiter.join_ahead_ticks,
        "network.max_payload_bytes": cfg.network.max_payload_bytes,
        "network.inbox_per_key": cfg.network.inbox_per_key,
        "mujoco.links_per_unit": cfg.mujoco.links_per_unit,
        "mujoco.timestep_s": cfg.mujoco.timestep_s,
        "mujoco.unit_mass_kg": cfg.mujoco.unit_mass_kg,
        "mujoco.tendon_stiffness_n_per_mm": cfg.mujoco.tendon_stiffness_n_per_mm,
    }
    for key, value in positive.items():
        if value <= 0:
            raise ConfigError(f"{where}: '{key}' must be positive, got {value}")
    for key in ("bend_damping_nms_per_rad", "axial_damping_ns_per_mm", "bend_friction_nm",
                "hole_friction", "ray_rings"):
        if getattr(cfg.mujoco, key) < 0:
            raise ConfigError(f"{where}: 'mujoco.{key}' must not be negative")
    for key in ("target_jitter_mm", "tendon_jitter_mm"):
        if getattr(cfg.sim, key) < 0:
            raise ConfigError(f"{where}: 'sim.{key}' must not be negative")
    if cfg.motors.max_pull_mm >= 2.0 * math.pi * cfg.motors.spool_radius_mm:
        raise ConfigError(f"{where}: 'motors.max_pull_mm' ({cfg.motors.max_pull_mm}) must be "
                          "less than one spool turn (2 pi motors.spool_radius_mm): the driver "
                          "tells pulls apart within one turn after a power cycle")
    if any(d not in (1, -1) for d in cfg.motors.direction):
        raise ConfigError(f"{where}: 'motors.direction' values must be 1 or -1")
    if (problem := cfg.sensors.mux_problem()) is not None:
        raise ConfigError(f"{where}: {problem}")
    if cfg.security.max_put_hz < 0:
        raise ConfigError(f"{where}: 'security.max_put_hz' must not be negative (0: no limit)")
    if cfg.security.enabled and not (cfg.security.dir and cfg.security.user):
        raise ConfigError(f"{where}: secure mode needs 'security.dir' (the folder written by "
                          "`python -m tendril.security init --out DIR`) and 'security.user'")
    return cfg
