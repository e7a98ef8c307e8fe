"""Every message of the network, defined once, with its msgpack codec (docs/protocol.md).

A message is a frozen dataclass; its type hints are its schema. `decode` accepts
only a msgpack map with exactly the message's fields, of the right types,
vector lengths and finite values, and raises `BadPayload` with the reason
otherwise. `encode` checks the same on the way out, so no agent can send what
no agent would accept.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin

import msgpack

SECTIONS = 3
MOTORS = 9
SENSORS = 3

Floats9 = Annotated[tuple[float, ...], MOTORS]
Ints9 = Annotated[tuple[int, ...], MOTORS]
Bools9 = Annotated[tuple[bool, ...], MOTORS]
Point = Annotated[tuple[float, ...], 3]
Ranges = Annotated[tuple[float | None, ...], SENSORS]
Statuses = Annotated[tuple[int, ...], SENSORS]

ResistModeName = Literal["off", "constant", "proportional"]
PhaseName = Literal["explore", "reach", "done"]


class BadPayload(ValueError):
    """A payload that is not a valid message; the text says why."""


@dataclass(frozen=True, kw_only=True)
class Message:
    """Fields every payload carries: `t`, seconds on the sender's clock (simulated time
    under the simulator), and `tick`, the lockstep tick or -1 outside lockstep."""

    t: float = 0.0
    tick: int = -1


@dataclass(frozen=True, kw_only=True)
class Clock(Message):
    """The simulator's tick in lockstep: just `t` and `tick`."""


@dataclass(frozen=True, kw_only=True)
class MotorGoal(Message):
    pull_mm: Floats9


@dataclass(frozen=True, kw_only=True)
class MotorState(Message):
    pull_mm: Floats9
    current_ma: Floats9
    temperature_c: Floats9
    hw_error: Ints9
    torque_on: bool
    rebooted: Bools9 = (False,) * MOTORS
    """Servos found rebooted (their RAM back to defaults) in this cycle, and set up again
    with their zero restored; their values are read after that."""


@dataclass(frozen=True, kw_only=True)
class Proximity(Message):
    """VL53L0X ranges; None where the sensor sees no target (its status says why)."""

    range_mm: Ranges
    status: Statuses

    @property
    def sensed_mm(self) -> float | None:
        """The least valid range of the sensors; None when none sees a target."""
        valid = [r for r, s in zip(self.range_mm, self.status, strict=True)
                 if r is not None and s == 0]
        return min(valid, default=None)


@dataclass(frozen=True)
class Target:
    center_mm: Point
    radius_mm: float


@dataclass(frozen=True, kw_only=True)
class SimTruth(Message):
    """The simulator's ground truth: what motion capture would show on the bench."""

    backbone_mm: tuple[Point, ...]
    tip_mm: Point
    targets: tuple[Target, ...]
    distance_mm: float
    """Arm to nearest target surface; 0 at contact."""
    contact: bool
    slack: Bools9
    """Tendons that carry no tension: their pull asked a segment to lengthen."""
    clamped: Annotated[tuple[bool, ...], SECTIONS]
    """Sections held at their rest or solid length."""


@dataclass(frozen=True, kw_only=True)
class SimDisturb(Message):
    """A disturbance injected into the simulator, for the robustness experiments."""

    tendon_offset_mm: Floats9
    """Tendon length lost (+) since calibration, as a slipped spool would."""
    targets: tuple[Target, ...] | None
    """Where the targets are now; nil leaves them where they are."""


@dataclass(frozen=True, kw_only=True)
class BendCmd(Message):
    direction_rad: float
    amplitude_mm: float
    source: str


@dataclass(frozen=True, kw_only=True)
class Pull(Message):
    """One behaviour's contribution to the tendon pulls, composed by the arbiter."""

    pull_mm: Floats9


@dataclass(frozen=True, kw_only=True)
class ResistMode(Message):
    mode: ResistModeName
    restore_mm: float


@dataclass(frozen=True, kw_only=True)
class Phase(Message):
    phase: PhaseName


@dataclass(frozen=True, kw_only=True)
class Estop(Message):
    """Stop the arm, latched until an operator clears it (`tendril estop --clear`)."""

    reason: str
    clear: bool = False
    """True: the operator clears the latched estop; the arm may move again."""


@dataclass(frozen=True, kw_only=True)
class EpisodeResult(Message):
    strategy: str
    reached: bool
    best_sensed_mm: float | None
    final_distance_mm: float | None
    ticks: int
    wall_s: float
    failure: str = ""
    """Why the episode could not be carried out ("" when it was), e.g. "knowledge
    unavailable: ..."; a failed episode is not a result about reaching."""


@dataclass(frozen=True, kw_only=True)
class Log(Message):
    level: str
    msg: str


@dataclass(frozen=True, kw_only=True)
class AgentInfo(Message):
    """The reply of an agent's `agents/<name>/info` queryable."""

    name: str
    pid: int
    host: str
    publishes: tuple[str, ...]
    subscribes: tuple[str, ...]
    dropped_payloads: int
    zid: str = ""
    """The Zenoh id of the agent's session: a reply's `replier_id` says whether it came from
    this agent (agents.reach takes `knowledge/best` only from the knowledge agent's)."""


@dataclass(frozen=True, kw_only=True)
class KnowledgeRecord(Message):
    """One entry of the knowledge base, paper III.B (iii) "learning from history": the
    bending configuration, the resistance-to-bending configuration and the sensory data
    at one proximity reading, whose `t` and `tick` it carries. The reply of `knowledge/best`.

    Text fields are "" and numbers 0 until their first message has been heard."""

    phase: str
    """The controller's phase (`phase`) when the configuration was commanded."""
    direction_rad: float
    """The principal direction of bending (`bend/cmd`)."""
    amplitude_mm: float
    bend_source: str
    """Which behaviour sent the bend command, e.g. circumnutation or reach."""
    resist_mode: str
    """Resistance to bending (`resist/mode`): off / constant / proportional."""
    restore_mm: float
    pull_names: tuple[str, ...]
    """The behaviours whose `pull/<name>` contributions were heard, sorted by name..."""
    pull_mm: tuple[Floats9, ...]
    """...and their contributions, in the same order."""
    motor_pull_mm: Floats9
    """The tendon pulls the motors reported (`motor/state`)."""
    range_mm: Ranges
    """The reading's three ranges (`sensor/proximity`), None where a sensor sees nothing."""
    sensed_mm: float | None
    """The least valid range of the three; None when no sensor sees a target."""


@dataclass(frozen=True)
class Sent:
    key: str
    count: int


@dataclass(frozen=True, kw_only=True)
class TickDone(Message):
    """A stage's word that it has sent all it will send for `tick` (docs/protocol.md,
    Lockstep): how many messages on each relative key, keys without a message left out."""

    sent: tuple[Sent, ...]


@dataclass(frozen=True, kw_only=True)
class KnowledgeHistory(Message):
    """The reply of `knowledge/history`: records in the order they were stored."""

    records: tuple[KnowledgeRecord, ...]


PhysicsName = Literal["kinematic", "mujoco"]


@dataclass(frozen=True, kw_only=True)
class TrialSpec(Message):
    """One trial of an experiment (sim.experiments): the runner's answer to a worker's
    `experiment/next`. It runs as `launch.py --sim` on arm `<experiment>-<index>-<worker>`."""

    experiment: str
    index: int
    scenario: str
    placement: int
    strategy: ResistModeName
    seed: int
    """`sim.seed`: the sensor noise of the trial; the same seeds for every strategy of a
    placement, so that the strategies' trials pair."""
    physics: PhysicsName
    settings: tuple[str, ...]
    """`key=value` (the value in TOML) for launch.py --set: the protocol's and its sweep's."""


@dataclass(frozen=True, kw_only=True)
class TrialResult(Message):
    """What a worker measured of one trial, from the trial's `sim/truth` (as motion capture
    on the bench) and `episode/result`; `failure` says why there is no measurement."""

    experiment: str
    index: int
    worker: str
    failure: str
    reached: bool
    ticks: int
    best_sensed_mm: float | None
    final_distance_mm: float | None
    best_distance_mm: float | None
    """The paper's measure: the least true arm-to-target gap during the reaching phase."""
    reach_time_s: float | None
    """From the start of the reaching to the first contact (gap <= controller.contact_mm)."""
    tip_sd_mm: float | None
    """Stability over the last `sim.experiments.metrics.SETTLE_S` of the episode: the RMS
    distance of the tip from its mean..."""
    distance_sd_mm: float | None
    """...the standard deviation of the gap..."""
    tip_speed_mm_per_s: float | None
    """...and the tip's mean speed."""
    wall_s: float


M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    """The msgpack bytes of `msg`; numpy arrays and scalars become plain lists and numbers."""
    data = as_dict(msg)
    _check_fields(type(msg), data)
    return msgpack.packb(data, use_bin_type=True)


def decode(cls: type[M], payload: bytes) -> M:
    """The `cls` message in `payload`, or `BadPayload` saying what is wrong with it."""
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise BadPayload(f"not msgpack: {type(e).__name__}: {e}") from None
    return cls(**_check_fields(cls, data))


def as_dict(msg: Message) -> dict[str, Any]:
    """The message as the plain map that goes on the wire."""
    return {f.name: _plain(getattr(msg, f.name)) for f in _fields(type(msg))}


@cache
def _fields(cls: type) -> tuple[dataclasses.Field, ...]:
    return dataclasses.fields(cls)


@cache
def _schema(cls: type) -> dict[str, Checker]:
    """A checker per field of `cls`, compiled once from its type hints."""
    hints = typing.get_type_hints(cls, include_extras=True)
    return {name: _checker(hint) for name, hint in hints.items()}


def _check_fields(cls: type, data: Any) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise BadPayload(f"{cls.__name__}: payload must be a map, got {type(data).__name__}")
    schema = _schema(cls)
    if data.keys() != schema.keys():
        missing = schema.keys() - data.keys()
        extra = data.keys() - schema.keys()
        parts = [f"missing {sorted(missing)}"] * bool(missing)
        parts += [f"unknown {sorted(map(str, extra))}"] * bool(extra)
        raise BadPayload(f"{cls.__name__}: {', '.join(parts)}")
    return {name: check(data[name], name) for name, check in schema.items()}


Checker = Callable[[Any, str], Any]
"""`check(value, where)`: `value` converted to its field's type (lists to tuples, maps to
dataclasses), or BadPayload naming `where`."""


@cache
def _checker(hint: Any) -> Checker:
    """The checker of a field of type `hint`, built once per type."""
    origin = get_origin(hint)
    if origin is Annotated:
        inner, length = get_args(hint)
        return _sized(_checker(inner), length)
    if origin is tuple:
        item = get_args(hint)[0]
        fast = {float: _all_floats, int: _all_ints}.get(item)
        return _items(_checker(item), fast)
    if origin is types.UnionType:  # X | None
        (inner,) = (a for a in get_args(hint) if a is not type(None))
        return _optional(_checker(inner))
    if origin is Literal:
        return _one_of(get_args(hint))
    if dataclasses.is_dataclass(hint):
        return lambda value, where: hint(**_check_fields(hint, value))
    if hint is float:
        return _float
    if hint is int:
        return _int
    if hint in (bool, str):
        return _instance(hint)
    raise TypeError(f"unsupported message field type {hint!r}")


def _sized(inner: Checker, length: int) -> Checker:
    def check(value: Any, where: str) -> Any:
        if isinstance(value, list | tuple) and len(value) != length:
            raise BadPayload(f"{where}: needs {length} values, got {len(value)}")
        return inner(value, where)
    return check


def _items(item: Checker, fast: Callable[[Sequence], bool] | None = None) -> Checker:
    """A checker of lists of `item`; `fast(value)`, when given, says in one pass that
    every value is already right (all floats and finite, say), the usual case."""
    def check(value: Any, where: str) -> tuple:
        if not isinstance(value, list | tuple):
            raise BadPayload(f"{where}: must be a list, got {type(value).__name__}")
        if fast is not None and fast(value):
            return tuple(value)
        try:
            return tuple([item(v, where) for v in value])
        except BadPayload:  # again, to name the value's index
            for i, v in enumerate(value):
                item(v, f"{where}[{i}]")
            raise
    return check


def _all_floats(values: Sequence) -> bool:
    return all(type(v) is float for v in values) and math.isfinite(sum(values))


def _all_ints(values: Sequence) -> bool:
    return all(type(v) is int for v in values)


def _optional(inner: Checker) -> Checker:
    return lambda value, where: None if value is None else inner(value, where)


def _one_of(names: tuple[str, ...]) -> Checker:
    def check(value: Any, where: str) -> Any:
        if value not in names:
            raise BadPayload(f"{where}: must be one of {names}, got {value!r}")
        return value
    return check


def _float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BadPayload(f"{where}: must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise BadPayload(f"{where}: must be finite, got {value}")
    return float(value)


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadPayload(f"{where}: must be an integer, got {type(value).__name__}")
    return value


def _instance(kind: type) -> Checker:
    def check(value: Any, where: str) -> Any:
        if not isinstance(value, kind):
            raise BadPayload(f"{where}: must be {kind.__name__}, got {type(value).__name__}")
        return value
    return check


def _plain(value: Any) -> Any:
    """`value` as msgpack takes it: messages as maps, sequences and numpy arrays as lists,
    numpy scalars as numbers."""
    if type(value) in (float, int, bool, str, bytes) or value is None:
        return value
    if dataclasses.is_dataclass(value):
        return as_dict(value)
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        value = value.tolist()
    if isinstance(value, list | tuple):
        if all(type(v) is float for v in value):
            return list(value)
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value
