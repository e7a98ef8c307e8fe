"""The Rerun bridge: the whole network of an arm, live, in Rerun (DESIGN section 3).

It subscribes to every key of the arm (`tendril/<arm>/**`) and to the agents' liveliness
(`agents/*`), and logs each message at its own time: its `t` on the `sim_time` timeline
(simulated time under the simulator, wall time on hardware) and its lockstep tick on the
`tick` timeline. A message without a tick while the arm runs in lockstep (an agent's log
line) goes at the newest tick, or at the first tick if it came before it (HOLD_S).

- 3D, under `world/`: the arm's backbone and plates from `sim/truth` (orange) and as the
  kinematic model reconstructs them from `motor/state` (blue; on hardware the only one),
  the targets, the three sensor rays and cones at their measured range, and the tip, whose
  whole trajectory (the paper's circumnutation figure) the "tip trajectory" view shows.
- time series: sensed ranges, distance to the target, goal and present pull per tendon,
  curvature and bending angle per section, the bend command, each behaviour's `pull/*`;
  the phase, the resistance mode and the bend command's source as state changes.
- `network`: every live agent and the keys it publishes and subscribes, from its
  `agents/<name>/info`, redrawn as agents come and go, on this machine or another.
- `logs/<agent>`: every `log/<agent>` line; the episode result, estops, disturbances.

The bridge is built to stay out of the control loop's way: it publishes nothing into it;
the whole process runs on CPU time the loop leaves idle (`idle_priority`; its exit, which
writes the recording's tail, at normal priority); Zenoh queues
what comes in a ring of QUEUE_MAX samples, with no Python on its threads (when the ring
is full Zenoh lets the oldest go, and the round that finds it full counts a drop in
`dropped_payloads`); the main thread decodes and logs what has come every FLUSH_S, as
columns (one `send_columns` per entity and round, far cheaper than a `log` per message);
and what takes the arm's shape (the kinematic model, the 3D scene, the tip, the
distance, curvature and bending angle) is drawn every `--shape-every` ticks only
(`sim/truth` of the other ticks is not even decoded). A payload that does not decode, or
above `network.max_payload_bytes` (not read), is dropped and counted, as in every agent.
What is logged goes to `<run dir>/recording.rrd`, and to a viewer as `--rerun` says.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import itertools
import logging
import math
import os
import resource
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import msgpack
import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import zenoh

from tendril import config, keys, kinematics
from tendril.__main__ import list_agents
from tendril.agent import Agent, every
from tendril.messages import (
    AgentInfo,
    BadPayload,
    BendCmd,
    EpisodeResult,
    Estop,
    Log,
    Message,
    MotorGoal,
    MotorState,
    Phase,
    Proximity,
    Pull,
    ResistMode,
    SimDisturb,
    SimTruth,
    Target,
    as_dict,
    decode,
)

APP_ID = "tendril"
RECORDING = "recording.rrd"
OUTPUTS = ("save", "spawn", "serve", "connect", "off")
VIEWERS = ("spawn", "serve", "connect")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
TICK = "tick"
SIM_TIME = "sim_time"

WORLD = "world"
TRUTH_BACKBONE = "world/arm/truth/backbone"
TRUTH_DISCS = "world/arm/truth/discs"
MODEL_BACKBONE = "world/arm/model/backbone"
MODEL_DISCS = "world/arm/model/discs"
TARGETS = "world/targets"
RAYS = "world/sensors/rays"
CONES = "world/sensors/cones"
TIP = "world/tip"
TIP_TRUTH = "world/tip/truth"
TIP_MODEL = "world/tip/model"
RANGES = "sensors/range_mm"
DISTANCE = "sim/distance_mm"
TENDONS = "tendons"
GOAL = "tendons/goal_mm"
PRESENT = "tendons/present_mm"
CURVATURE = "sections/curvature_per_mm"
BEND_ANGLE = "sections/bend_deg"
BEND_DIRECTION = "bend/direction_deg"
BEND_AMPLITUDE = "bend/amplitude_mm"
PULLS = "pulls"
CONTROLLER = "controller"
PHASE = "controller/phase"
RESIST_MODE = "controller/resist_mode"
BEND_SOURCE = "controller/bend_source"
NETWORK = "network"
LOGS = "logs"

ZENOH_RUNTIME = "(rx: (worker_threads: 1))"
"""The bridge's Zenoh runtime (the `ZENOH_RUNTIME` environment variable overrides it)."""
FLUSH_S = 0.5
"""How often the main thread logs what has come: each round costs a `send_columns` per
entity, about 0.3 ms each, whatever the number of rows."""
QUEUE_MAX = 50_000
"""Messages that may wait for the main thread (about 20 s of a lockstep run), by default;
when more come, Zenoh lets the oldest go."""
FLUSH_TIMEOUT_S = 0.5
"""How long the exit waits for Rerun to take what is left."""
EXIT_WAIT_S = 1.0
"""How long the exit may then wait for a viewer (within the launcher's 2 s grace)."""
SETTLE_S = 0.2
"""How long the graph waits after an agent came or went, for the others of a burst."""
INFO_TIMEOUT_S = 1.0
"""How long an agent has to answer its info queryable."""
HOLD_S = 5.0
"""How long messages without a tick (agents' start-up log lines) wait for a tick or an
untimed reading to say whether the arm runs in lockstep: in lockstep they go at the first
tick, so that the simulated time holds no wall-clock stamps."""
DATA_KEYS = (keys.MOTOR_STATE, keys.SENSOR_PROXIMITY)
"""Keys whose first message says whether the arm runs in lockstep (tick -1: it does not)."""
NO_TARGET_RAY_MM = 100.0
"""Length of the ray of a sensor that sees nothing."""
MODEL_WIDER_MM = 2.0
"""The model's plates are drawn this much wider than the truth's, to show both."""

TRUTH_COLOUR = (255, 140, 0)
MODEL_COLOUR = (40, 160, 255)
TARGET_COLOUR = (220, 40, 60, 110)
RAY_COLOUR = (60, 220, 100)
NO_TARGET_COLOUR = (140, 140, 140)
KEY_COLOUR = (150, 150, 170)
HOST_COLOURS = ((90, 200, 120), (230, 170, 50), (200, 100, 220), (80, 180, 230))
TEXT_LEVELS = {"WARNING": "WARN"}
"""Python logging levels the Rerun text log spells otherwise."""


def tendon_names() -> list[str]:
    return [f"s{m // 3}r{m % 3}" for m in range(9)]


def tendon_colours() -> list[tuple[int, int, int]]:
    """A hue per route, lighter toward the tip."""
    hues = ((230, 60, 60), (60, 190, 60), (70, 110, 240))
    return [tuple(int(c + (255 - c) * 0.3 * (m // 3)) for c in hues[m % 3]) for m in range(9)]


UNIT_CIRCLE = np.stack([np.cos(a := np.linspace(0.0, 2.0 * np.pi, 25)), np.sin(a)], axis=-1)
"""(25, 2) a closed circle of 24 segments, drawn in a plane's (u, v) basis."""


def circles(centres: np.ndarray, normals: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(n, 25, 3) closed circles of `radii` around `centres`, square to `normals`."""
    x, y, z = (normals / np.linalg.norm(normals, axis=-1, keepdims=True)).T
    zero = np.zeros_like(x)
    u = np.where((np.abs(x) < 0.9)[:, None], np.stack([zero, z, -y], axis=-1),  # n cross x
                 np.stack([-z, zero, x], axis=-1))  # n cross y
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = np.stack([y * u[:, 2] - z * u[:, 1], z * u[:, 0] - x * u[:, 2],
                  x * u[:, 1] - y * u[:, 0]], axis=-1)  # n cross u
    return centres[:, None] + radii[:, None, None] * (UNIT_CIRCLE @ np.stack([u, v], axis=1))


Plates = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(centres (k, 3), normals (k, 3), radii (k,)) of k circles."""


def plates(backbone: np.ndarray, robot: config.Robot, wider_mm: float = 0.0) -> Plates | None:
    """The arm's plates, circles of their outer diameter (plus `wider_mm`) on `backbone`
    (base to tip, the same number of points per activation unit), or None when the points
    do not say where the plates are."""
    count = robot.sections * robot.units_per_section
    step, rest = divmod(len(backbone) - 1, count)
    if rest or not step:
        return None
    at = np.arange(0, len(backbone), step)
    tangents = backbone[np.minimum(at + 1, len(backbone) - 1)] - backbone[np.maximum(at - 1, 0)]
    section = np.maximum(np.arange(count + 1) - 1, 0) // robot.units_per_section
    radii = 0.5 * np.asarray(robot.outer_diameter_mm)[section] + wider_mm
    return backbone[at], tangents, radii


key_for = functools.lru_cache(maxsize=1024)(keys.for_key)
"""`keys.for_key`, remembered: the same few keys come again and again."""


def peek_tick(payload: bytes) -> int:
    """The `tick` of a payload, unchecked; -1 when there is none to read."""
    try:
        tick = msgpack.unpackb(payload).get("tick", -1)
    except Exception:  # garbage (msgpack raises several unrelated types), or not a map
        return -1
    return tick if type(tick) is int else -1


def graph(infos: Sequence[AgentInfo]) -> tuple[list[str], list[str], list[tuple], list]:
    """Node ids, labels, colours and directed edges of the network: agent -> each key it
    publishes -> each agent subscribing to it; agents coloured by host. A subscription no
    published key matches, or one to `**`, is a node of its own. The agents' `log/<name>`
    keys are left out: the logs view shows them."""
    published = sorted({k for i in infos for k in i.publishes if not k.startswith("log/")})
    hosts = sorted({i.host for i in infos})
    nodes = {f"agent:{i.name}": (f"{i.name} @ {i.host}",
                                 HOST_COLOURS[hosts.index(i.host) % len(HOST_COLOURS)])
             for i in infos}
    nodes |= {f"key:{k}": (k, KEY_COLOUR) for k in published}
    edges = [(f"agent:{i.name}", f"key:{k}") for i in infos for k in i.publishes
             if k in published]
    for info in infos:
        for expr in info.subscribes:
            pattern = zenoh.KeyExpr(expr)
            matched = [] if "**" in expr else [k for k in published
                                               if pattern.intersects(zenoh.KeyExpr(k))]
            for k in matched or [expr]:
                nodes.setdefault(f"key:{k}", (k, KEY_COLOUR))
                edges.append((f"key:{k}", f"agent:{info.name}"))
    ids = list(nodes)
    return ids, [nodes[n][0] for n in ids], [nodes[n][1] for n in ids], edges


def scalars(values: np.ndarray) -> Any:
    """(rows, k) -> a row of k scalars each."""
    return rr.Scalars.columns(scalars=values)


def points(positions: np.ndarray) -> Any:
    """(rows, k, 3) -> a row of k points each."""
    rows, k = positions.shape[:2]
    return rr.Points3D.columns(positions=positions.reshape(-1, 3)).partition([k] * rows)


def strips(lines: np.ndarray, colours: np.ndarray | None = None) -> Any:
    """(rows, k, m, 3) -> a row of k line strips of m points each, coloured by `colours`
    (rows, k, 3) when given."""
    rows, k, m = lines.shape[:3]
    more = {} if colours is None else {"colors": colours.reshape(-1, 3)}
    return rr.LineStrips3D.columns(strips=lines.reshape(-1, m, 3), **more).partition([k] * rows)


def rings(centres: np.ndarray, normals: np.ndarray, radii: np.ndarray,
          colours: np.ndarray | None = None) -> Any:
    """(rows, k, 3), (rows, k, 3), (rows, k) and colours (rows, k, 3) when given -> a row of
    k circles each: computed for all the rows of a round at once, which costs numpy about
    what one row would."""
    rows, k = centres.shape[:2]
    lines = circles(centres.reshape(-1, 3), normals.reshape(-1, 3), radii.reshape(-1))
    return strips(lines.reshape(rows, k, *lines.shape[1:]), colours)


def arrows(origins: np.ndarray, vectors: np.ndarray, colours: np.ndarray) -> Any:
    """(rows, k, 3) each -> a row of k coloured arrows each."""
    rows, k = origins.shape[:2]
    return rr.Arrows3D.columns(origins=origins.reshape(-1, 3), vectors=vectors.reshape(-1, 3),
                               colors=colours.reshape(-1, 3)).partition([k] * rows)


class Columns:
    """Rows gathered per entity path and sent as columns, one `send_columns` per path a
    round: far cheaper than a `log` per row. Each path has a maker (`scalars`, `points`,
    `strips`, `arrows`) that turns its rows' fields, stacked, into component columns."""

    def __init__(self) -> None:
        self.rows: dict[str, list[tuple[int, float, tuple[Any, ...]]]] = defaultdict(list)
        self.makers: dict[str, Callable[..., Any]] = {}

    def add(self, path: str, make: Callable[..., Any], stamp: tuple[int, float],
            *fields: Any) -> None:
        self.makers[path] = make
        self.rows[path].append((*stamp, fields))

    def send(self, rec: rr.RecordingStream) -> int:
        """Send every row gathered (rows that cannot be sent are let go with them); the
        number of Rerun calls made."""
        rows_by_path, self.rows = self.rows, defaultdict(list)
        calls = 0
        for path, rows in rows_by_path.items():
            ticks = np.array([r[0] for r in rows])
            times = np.array([r[1] for r in rows])
            fields = [np.array([r[2][i] for r in rows]) for i in range(len(rows[0][2]))]
            for part, ticked in ((ticks >= 0, True), (ticks < 0, False)):
                if part.any():
                    index = [rr.TimeColumn(SIM_TIME, duration=times[part])]
                    if ticked:
                        index.append(rr.TimeColumn(TICK, sequence=ticks[part]))
                    columns = self.makers[path](*(f[part] for f in fields))
                    rec.send_columns(path, indexes=index, columns=columns)
                    calls += 1
        return calls


class Recorder:
    """Logs decoded messages to a Rerun recording: one handler per key of the protocol."""

    def __init__(self, rec: rr.RecordingStream, cfg: config.Config, shape_every: int) -> None:
        self.rec = rec
        self.robot, self.sensors = cfg.robot, cfg.sensors
        self.shape_every = shape_every
        self.handlers: dict[str, Callable[..., None]] = {
            keys.MOTOR_STATE.expr: self.motor_state,
            keys.MOTOR_GOAL.expr: self.motor_goal,
            keys.SENSOR_PROXIMITY.expr: self.proximity,
            keys.SIM_TRUTH.expr: self.truth,
            keys.BEND_CMD.expr: self.bend,
            keys.PULL_ANY.expr: self.pull,
            keys.RESIST_MODE.expr: self.resist_mode,
            keys.PHASE.expr: self.phase,
            keys.EPISODE_RESULT.expr: self.episode,
            keys.ESTOP.expr: self.estop,
            keys.SIM_DISTURB.expr: self.disturb,
            keys.LOG_ANY.expr: self.text,
        }
        self.stamp: tuple[int, float] = (-1, time.time())
        """(tick, t) where the current message is logged."""
        self.lockstep: bool | None = None
        """Whether the arm runs in lockstep; None until a tick or a reading tells."""
        self.held: list[tuple[keys.Key, str, Message]] = []
        self.held_since = 0.0
        self.columns = Columns()
        self.model: kinematics.Forward | None = None
        self.targets: tuple[Target, ...] | None = None
        self.states: dict[str, str] = {}
        self.said: set[tuple[str, str, tuple[int, float]]] = set()
        self.named: set[str] = set()
        """The pull/* series whose line names are logged."""
        self.counts: dict[str, Iterator[int]] = defaultdict(itertools.count)
        self.infos: list[AgentInfo] = []
        self.drawn: list[AgentInfo] = []
        self.messages = 0
        self.calls = 0
        """Rerun calls made (log and send_columns), for the benchmark."""
        self.log_styles()

    def log_styles(self) -> None:
        """Once: the series' names and the 3D entities' colours and sizes."""
        names, colours = tendon_names(), tendon_colours()
        self.log(GOAL, rr.SeriesLines(names=names, colors=colours, widths=1.0), static=True)
        self.log(PRESENT, rr.SeriesLines(names=names, colors=colours, widths=2.0), static=True)
        self.log(RANGES, rr.SeriesLines(names=["sensor 0", "sensor 1", "sensor 2"]), static=True)
        sections = [f"section {j}" for j in range(self.robot.sections)]
        self.log(CURVATURE, rr.SeriesLines(names=sections), static=True)
        self.log(BEND_ANGLE, rr.SeriesLines(names=sections), static=True)
        for path, style in (
                (TIP_TRUTH, rr.Points3D.from_fields(colors=TRUTH_COLOUR, radii=1.0)),
                (TIP_MODEL, rr.Points3D.from_fields(colors=MODEL_COLOUR, radii=1.0)),
                (TRUTH_BACKBONE, rr.LineStrips3D.from_fields(colors=TRUTH_COLOUR, radii=1.2)),
                (TRUTH_DISCS, rr.LineStrips3D.from_fields(colors=TRUTH_COLOUR, radii=0.6)),
                (MODEL_BACKBONE, rr.Points3D.from_fields(colors=MODEL_COLOUR, radii=2.2)),
                (MODEL_DISCS, rr.LineStrips3D.from_fields(colors=MODEL_COLOUR, radii=0.6)),
                (RAYS, rr.Arrows3D.from_fields(radii=0.6)),
                (CONES, rr.LineStrips3D.from_fields(radii=0.4))):
            self.log(path, style, static=True)
        self.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def accept(self, relative_key: str, payload: bytes) -> None:
        """Decode and log a payload of `relative_key`; BadPayload if it does not decode.
        Keys it does not draw are skipped, and so is the `sim/truth` (the largest message)
        of a tick without a 3D scene, before its decoding."""
        key = key_for(relative_key)
        if key is None or key.expr not in self.handlers:
            return
        if key is keys.SIM_TRUTH and (tick := peek_tick(payload)) >= 0 and tick % self.shape_every:
            return
        self.handle(key, relative_key, decode(key.message, payload))

    def handle(self, key: keys.Key, relative_key: str, msg: Message) -> None:
        """Log `msg`, which came on `relative_key`, a key of the family `key`."""
        if key.expr not in self.handlers:
            return
        self.messages += 1
        if self.lockstep is None:
            if msg.tick < 0 and key not in DATA_KEYS:
                self.held.append((key, relative_key, msg))
                self.held_since = self.held_since or time.monotonic()
                return
            self.start(lockstep=msg.tick >= 0, stamp=(msg.tick, msg.t))
        self.dispatch(key, relative_key, msg)

    def start(self, lockstep: bool, stamp: tuple[int, float]) -> None:
        """The arm's clock is known: log what waited for it, and the graph so far."""
        self.lockstep, self.stamp = lockstep, stamp
        for held in self.held:
            self.dispatch(*held)
        self.held.clear()
        self.draw_network()

    def dispatch(self, key: keys.Key, relative_key: str, msg: Message) -> None:
        if msg.tick >= 0 or not self.lockstep:
            self.stamp = (msg.tick, msg.t)
        handler = self.handlers[key.expr]
        if "*" in key.expr:
            handler(msg, relative_key.split("/", 1)[1])
        else:
            handler(msg)

    def send(self) -> None:
        """Send the gathered columns (and what waited too long for the arm's clock)."""
        if self.held and time.monotonic() - self.held_since > HOLD_S:
            self.start(lockstep=False, stamp=self.stamp)
        self.calls += self.columns.send(self.rec)

    def close(self) -> None:
        """Log and send everything, also what still waits for the arm's clock."""
        if self.lockstep is None:
            self.start(lockstep=False, stamp=self.stamp)
        self.send()

    def log(self, path: str, *archetypes: Any, static: bool = False) -> None:
        if not static:
            tick, t = self.stamp
            self.rec.set_time(SIM_TIME, duration=t)
            if tick >= 0:
                self.rec.set_time(TICK, sequence=tick)
            else:
                self.rec.disable_timeline(TICK)
        self.rec.log(path, *archetypes, static=static)
        self.calls += 1

    def scalar(self, path: str, values: Sequence[float]) -> None:
        self.columns.add(path, scalars, self.stamp, values)

    def state(self, path: str, value: str) -> None:
        """A state change, logged when the state changes, once per state and time (a
        stage sends its tick again when it hears it again: the copies say nothing new)."""
        if self.states.get(path) != value and (path, value, self.stamp) not in self.said:
            self.states[path] = value
            self.said.add((path, value, self.stamp))
            self.log(path, rr.StateChange(state=value))

    def shape_due(self, msg: Message, key: str) -> bool:
        """Whether the arm's shape is drawn for this message: every shape_every-th tick
        (every shape_every-th message of the key outside lockstep)."""
        n = msg.tick if msg.tick >= 0 else next(self.counts[key])
        return n % self.shape_every == 0

    # -- one handler per key -----------------------------------------------------------

    def motor_state(self, msg: MotorState) -> None:
        self.scalar(PRESENT, msg.pull_mm)
        if self.shape_due(msg, MODEL_BACKBONE):
            self.model = arm = kinematics.forward(msg.pull_mm, self.robot, self.sensors)
            self.scalar(CURVATURE, arm.shape.curvature_per_mm)
            self.scalar(BEND_ANGLE, np.degrees(arm.shape.bend_rad))
            self.columns.add(TIP_MODEL, points, self.stamp, [arm.tip_mm])
            self.model_arm(arm.backbone_mm)

    def motor_goal(self, msg: MotorGoal) -> None:
        self.scalar(GOAL, msg.pull_mm)

    def proximity(self, msg: Proximity) -> None:
        self.scalar(RANGES, [math.nan if r is None else r for r in msg.range_mm])
        if self.model is not None and self.shape_due(msg, RAYS):
            self.rays(msg, self.model)

    def truth(self, msg: SimTruth) -> None:
        if not self.shape_due(msg, TRUTH_BACKBONE):
            return
        self.scalar(DISTANCE, [msg.distance_mm])
        self.columns.add(TIP_TRUTH, points, self.stamp, [msg.tip_mm])
        if msg.targets != self.targets:
            self.targets = msg.targets
            self.log(TARGETS, rr.Ellipsoids3D(
                centers=[t.center_mm for t in msg.targets],
                half_sizes=[[t.radius_mm] * 3 for t in msg.targets],
                colors=TARGET_COLOUR, fill_mode="solid"))
        self.truth_arm(np.asarray(msg.backbone_mm))

    def bend(self, msg: BendCmd) -> None:
        self.scalar(BEND_DIRECTION, [math.degrees(msg.direction_rad) % 360.0])
        self.scalar(BEND_AMPLITUDE, [msg.amplitude_mm])
        self.state(BEND_SOURCE, msg.source)

    def pull(self, msg: Pull, behaviour: str) -> None:
        path = f"{PULLS}/{behaviour}"
        if path not in self.named:
            self.named.add(path)
            self.log(path, rr.SeriesLines(names=tendon_names(), colors=tendon_colours()),
                     static=True)
        self.scalar(path, msg.pull_mm)

    def resist_mode(self, msg: ResistMode) -> None:
        self.state(RESIST_MODE, msg.mode)

    def phase(self, msg: Phase) -> None:
        self.state(PHASE, msg.phase)

    def episode(self, msg: EpisodeResult) -> None:
        fields = ", ".join(f"{k} {v}" for k, v in as_dict(msg).items()
                           if k not in ("t", "tick"))
        self.log(f"{LOGS}/episode", rr.TextLog(f"episode done: {fields}", level="INFO"))

    def estop(self, msg: Estop) -> None:
        text, level = ("estop cleared", "WARN") if msg.clear else ("estop", "CRITICAL")
        self.log(f"{LOGS}/estop", rr.TextLog(f"{text}: {msg.reason}", level=level))

    def disturb(self, msg: SimDisturb) -> None:
        self.log(f"{LOGS}/disturb", rr.TextLog(
            f"disturbance: tendon offsets {list(msg.tendon_offset_mm)} mm, "
            f"targets {msg.targets}", level="WARN"))

    def text(self, msg: Log, agent: str) -> None:
        self.log(f"{LOGS}/{agent}", rr.TextLog(msg.msg, level=TEXT_LEVELS.get(msg.level,
                                                                            msg.level)))

    # -- what the handlers draw ---------------------------------------------------------

    def truth_arm(self, backbone: np.ndarray) -> None:
        self.columns.add(TRUTH_BACKBONE, strips, self.stamp, [backbone])
        self.discs(TRUTH_DISCS, plates(backbone, self.robot))

    def model_arm(self, backbone: np.ndarray) -> None:
        """Beads on the backbone and plates a little wider than the truth's line and plates,
        so that both show where they agree."""
        self.columns.add(MODEL_BACKBONE, points, self.stamp, backbone)
        self.discs(MODEL_DISCS, plates(backbone, self.robot, MODEL_WIDER_MM))

    def discs(self, path: str, circles: Plates | None) -> None:
        if circles is not None:
            self.columns.add(path, rings, self.stamp, *circles)

    def rays(self, msg: Proximity, arm: kinematics.Forward) -> None:
        """Each sensor's optical axis out to its measured range, and its cone's rim there."""
        seen = np.array([r is not None and s == 0 for r, s in
                         zip(msg.range_mm, msg.status, strict=True)])
        length = np.array([r if ok else NO_TARGET_RAY_MM for r, ok in
                           zip(msg.range_mm, seen, strict=True)])
        origin, axis = arm.sensor_origin_mm, arm.sensor_axis
        colours = np.where(seen[:, None], RAY_COLOUR, NO_TARGET_COLOUR).astype(np.uint8)
        rim = length * math.tan(math.radians(self.sensors.cone_deg / 2.0))
        ray = axis * length[:, None]
        self.columns.add(RAYS, arrows, self.stamp, origin, ray, colours)
        self.columns.add(CONES, rings, self.stamp, origin + ray, axis, rim, colours)

    def network(self, infos: list[AgentInfo]) -> None:
        """The live agents changed: redraw the graph, once the arm's clock is known."""
        self.infos = infos
        if self.lockstep is not None:
            self.draw_network()

    def draw_network(self) -> None:
        """The graph of the live agents and their keys; a log line for who came and went."""
        before, now = {i.name for i in self.drawn}, {i.name for i in self.infos}
        for name, what in [*((n, "joined") for n in sorted(now - before)),
                           *((n, "left") for n in sorted(before - now))]:
            host = next(i.host for i in [*self.infos, *self.drawn] if i.name == name)
            self.log(f"{LOGS}/network", rr.TextLog(f"{name} ({host}) {what}", level="INFO"))
        self.drawn = self.infos
        ids, labels, colours, edges = graph(self.infos)
        self.log(NETWORK, rr.GraphNodes(ids, labels=labels, colors=colours),
                 rr.GraphEdges(edges, graph_type="directed"))


def blueprint() -> rrb.Blueprint:
    """The default layout: 3D and the tip's trajectory, time series, graph, state, logs."""
    past = [rrb.VisibleTimeRange(timeline, start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative())
            for timeline in (TICK, SIM_TIME)]
    eye = rrb.EyeControls3D(position=(420.0, -420.0, 330.0), look_target=(0.0, 0.0, 140.0),
                            eye_up=(0.0, 0.0, 1.0))
    above = rrb.EyeControls3D(position=(0.0, -120.0, 600.0), look_target=(0.0, 0.0, 200.0),
                              eye_up=(0.0, 0.0, 1.0))
    series = [("sensed range, distance to target", [RANGES, DISTANCE]),
              ("tendon pulls: goal (thin), present", [f"{TENDONS}/**"]),
              ("curvature per section", [CURVATURE]), ("bending angle per section", [BEND_ANGLE]),
              ("bend direction", [BEND_DIRECTION]), ("bend amplitude", [BEND_AMPLITUDE]),
              ("contributions pull/*", [f"{PULLS}/**"])]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="arm", origin=WORLD, eye_controls=eye),
                rrb.Spatial3DView(name="tip trajectory", origin=WORLD,
                                  contents=[f"{TIP}/**", f"{TARGETS}/**"], time_ranges=past,
                                  eye_controls=above),
                row_shares=[2, 1]),
            rrb.Grid(*(rrb.TimeSeriesView(name=name, contents=contents)
                       for name, contents in series), grid_columns=2),
            rrb.Vertical(
                rrb.GraphView(name="network", origin=NETWORK),
                rrb.StateTimelineView(name="controller", origin=CONTROLLER),
                rrb.TextLogView(name="logs", origin=LOGS),
                row_shares=[3, 1, 2]),
            column_shares=[3, 3, 2]),
        rrb.TimePanel(timeline=TICK, play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def open_recording(args: argparse.Namespace, arm: str, log: logging.Logger) -> rr.RecordingStream:
    """The recording, saved to the run folder and shown as `--rerun` says. A viewer that
    cannot be had leaves the file alone, with an error line."""
    run_dir = Path(args.run_dir)
    rec = rr.RecordingStream(APP_ID, recording_id=f"{arm}-{run_dir.resolve().name}")
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / RECORDING
    for n in itertools.count(1):  # a restarted bridge keeps what its predecessor saved
        if not path.exists():
            break
        path = run_dir / f"recording.{n}.rrd"
    sinks: list[Any] = [rr.FileSink(str(path))]
    try:
        sinks += viewer(args, log) if args.rerun != "save" else []
    except OSError as e:  # the viewer is an extra: the file goes on without it
        log.error("no Rerun viewer (%s, %s): %s; saving only", args.rerun, args.rerun_url, e)
    rec.set_sinks(*sinks)
    rec.set_log_time_enabled(False)
    rec.send_recording_name(f"tendril {arm} {run_dir.name}")
    rec.send_blueprint(blueprint())
    log.info("recording to %s", path)
    return rec


def viewer(args: argparse.Namespace, log: logging.Logger) -> list[Any]:
    """The sinks of the chosen viewer; OSError when there can be none. `spawn` and `serve`
    host a gRPC server that the native viewer started here (when there is a display, else
    the web viewer is served) or browsers connect to, and that never holds up the exit;
    `connect` sends to a running viewer."""
    mode, url = args.rerun, args.rerun_url
    parts = urllib.parse.urlsplit(url)
    port = parts.port or 9876
    if mode == "spawn" and not (sys.platform == "darwin" or os.environ.get("DISPLAY")
                                or os.environ.get("WAYLAND_DISPLAY")):
        log.warning("no display for the native viewer: serving the web viewer instead")
        mode = "serve"
    if mode == "connect":
        socket.create_connection((parts.hostname, port), timeout=1.0).close()
        return [rr.GrpcSink(url)]
    with socket.socket() as probe:  # the server would only log that the port is taken
        probe.bind(("0.0.0.0", port))
    local = f"rerun+http://127.0.0.1:{port}/proxy"
    if mode == "spawn":
        beside = Path(sys.executable).parent / "rerun"  # the viewer of this environment's SDK
        subprocess.Popen([str(beside) if beside.exists() else "rerun", "--connect", local],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
        log.info("native viewer started, connected to %s", local)
    else:
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=local)
        host = socket.gethostname()
        grpc = urllib.parse.quote(f"rerun+http://{host}:{port}/proxy", safe="")
        log.info("web viewer: http://%s:%d/?url=%s (native: rerun rerun+http://%s:%d/proxy)",
                 host, args.web_port, grpc, host, port)
    return [rr.GrpcServerSink(port=port)]


def idle_priority() -> None:
    """Run the calling thread, and the threads it starts, on CPU time the control loop
    leaves idle: Linux's SCHED_IDLE (the least weight, never preempting), elsewhere the
    lowest priority. Zenoh's threads too: receiving costs the bridge as much as logging.
    Priority is not isolation: on a small VM the loop still feels the bridge's CPU
    (docs/rerun.md), so the bridge is kept cheap as well."""
    if hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    else:
        os.nice(19)


def normal_priority() -> None:
    """Every thread of the process back at normal priority (Linux; elsewhere nothing), for
    the exit: Rerun's batcher and file writer, started at idle priority, must write the
    recording's tail within the exit's time even on a busy machine."""
    if not hasattr(os, "SCHED_IDLE"):
        return
    for task in Path("/proc/self/task").iterdir():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setscheduler(int(task.name), os.SCHED_OTHER, os.sched_param(0))


class RerunBridge(Agent):
    """Log the arm's whole network to Rerun: 3D arm, time series, agents' graph, logs."""

    recorder: Recorder | None = None
    """None with `--rerun off`: the bridge is live but logs nothing."""

    def run(self) -> int:
        # before the session opens, whose threads inherit both: one Zenoh receiving thread
        # (two cost the bridge 40% more CPU in handing samples over), at idle priority
        os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
        idle_priority()
        code = super().run()
        if self.args.rerun in VIEWERS:  # the exit closes the recording (the file gets its
            # footer), unless a viewer that stopped reading holds that up: then, at most this
            watchdog = threading.Timer(EXIT_WAIT_S, os._exit, (code,))
            watchdog.daemon = True
            watchdog.start()
        return code

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--rerun", choices=OUTPUTS, default="save",
                            help="save: only <run dir>/recording.rrd; spawn: also a native "
                            "viewer (the web viewer without a display); serve: also a web "
                            "viewer for a headless machine; connect: also a running viewer; "
                            "off: log nothing (default: %(default)s)")
        parser.add_argument("--rerun-url", default=DEFAULT_URL, metavar="URL",
                            help="connect: the viewer's gRPC URL; spawn, serve: its port is "
                            "where the viewer listens (default: %(default)s)")
        parser.add_argument("--web-port", type=int, default=9090,
                            help="serve: the web viewer's HTTP port (default: %(default)s)")
        parser.add_argument("--queue", type=int, default=QUEUE_MAX, metavar="N",
                            help="messages that may wait for the bridge; when more come, the "
                            "oldest are let go and counted as dropped (default: %(default)s)")
        parser.add_argument("--shape-every", type=int, default=10, metavar="N",
                            help="draw the arm's shape (the 3D scene, the tip, the distance to "
                            "the target, curvature and bending angle) every Nth tick "
                            "(default: %(default)s)")

    def setup(self) -> None:
        if self.args.rerun == "off":
            self.log.info("rerun off: logging nothing")
            return
        self.rec = open_recording(self.args, self.arm, self.log)
        self.recorder = Recorder(self.rec, self.cfg, max(self.args.shape_every, 1))
        self.prefix_len = len(keys.prefix(self.arm)) + 1
        self.changed = threading.Event()
        """Set when an agent came or went."""
        self.done = threading.Event()
        self.agents: list[AgentInfo] = []
        """The newest answer of the agents' info queryables, written by the querier thread."""
        self.agents_logged = self.agents
        prefix = keys.prefix(self.arm)
        self.queue = max(self.args.queue, 1)
        self.inbox = self.session.declare_subscriber(
            f"{prefix}/**", zenoh.handlers.RingChannel(self.queue))
        self.liveliness = self.session.liveliness().declare_subscriber(
            f"{prefix}/{keys.AGENTS_ANY}", lambda _: self.changed.set(), history=True)
        self.querier = threading.Thread(target=self.query_agents, name="agents", daemon=True)
        self.querier.start()

    def info(self) -> AgentInfo:
        subscribes = () if self.recorder is None else ("**", keys.AGENTS_ANY)
        return msgspec.structs.replace(super().info(), subscribes=subscribes)

    def query_agents(self) -> None:
        """Off the main thread: every live agent's info each time one comes or goes, and
        again while one has not answered yet."""
        while not self.done.is_set():
            if not self.changed.wait(0.2):
                continue
            time.sleep(SETTLE_S)
            self.changed.clear()
            try:
                infos = list_agents(self.session, self.arm, INFO_TIMEOUT_S)
            except Exception:  # the session closes under us on the way out
                return
            self.agents = infos
            if any(i.pid < 0 for i in infos):
                self.changed.set()

    @every(FLUSH_S)
    def drain(self) -> None:
        """Log what has come since the last round, then send it."""
        if self.recorder is None:
            return
        for _ in range(self.queue):
            sample = self.inbox.try_recv()
            if sample is None:
                break
            key = str(sample.key_expr)[self.prefix_len:]
            if (size := len(sample.payload)) > self.cfg.network.max_payload_bytes:
                self.drop(key, f"{size} bytes, above network.max_payload_bytes; not read")
            else:
                self.deliver(key, sample.payload.to_bytes())
        else:  # the ring was full: Zenoh let the oldest go
            self.drop("**", f"the bridge fell behind by {self.queue} messages; older "
                       "ones were let go")
        if self.agents is not self.agents_logged:
            self.agents_logged = self.agents
            self.recorder.network(self.agents_logged)
        self.recorder.send()

    def deliver(self, relative_key: str, payload: bytes) -> None:
        try:
            self.recorder.accept(relative_key, payload)
        except BadPayload as e:
            self.drop(relative_key, str(e))
        except Exception:  # one message that cannot be drawn must not stop the others
            self.handler_errors += 1
            if self.handler_errors <= 5:
                self.log.exception("could not log %s", relative_key)

    def teardown(self) -> None:
        if self.recorder is None:
            return
        self.done.set()
        normal_priority()
        self.drain()
        self.recorder.close()
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as e:  # the file has it all; a viewer that went away has not
            self.log.warning("the viewer did not take everything within %.1f s: %s",
                             FLUSH_TIMEOUT_S, e)
        usage = resource.getrusage(resource.RUSAGE_SELF)
        self.log.info("logged %d messages, dropped %d, in %.1f s of CPU",
                      self.recorder.messages, sum(self.dropped.values()),
                      usage.ru_utime + usage.ru_stime)


if __name__ == "__main__":
    RerunBridge.main()
