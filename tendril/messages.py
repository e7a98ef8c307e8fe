"""Every message of the network, defined once, with its msgpack codec (docs/protocol.md):
a frozen msgspec Struct whose type hints are its schema, checked on the way in and out."""

from __future__ import annotations

import functools
import operator
import re
import sys
import types
import typing
from functools import cache
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin

import msgspec

SECTIONS = 3
MOTORS = 9
SENSORS = 3

Finite = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
"""A float that is neither NaN nor infinite (NaN fails both bounds)."""


def vector(item: Any, length: int) -> Any:
    """A tuple of exactly `length` values of `item`."""
    return Annotated[tuple[item, ...], msgspec.Meta(min_length=length, max_length=length)]


Floats9 = vector(Finite, MOTORS)
Ints9 = vector(int, MOTORS)
Bools9 = vector(bool, MOTORS)
Bools3 = vector(bool, SECTIONS)
Point = vector(Finite, 3)
Ranges = vector(Finite | None, SENSORS)
Statuses = vector(int, SENSORS)

ResistModeName = Literal["off", "constant", "proportional"]
PhaseName = Literal["explore", "reach", "done"]


class BadPayload(ValueError):
    """A payload that is not a valid message; the text says why."""


class Value(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A frozen struct of the wire, equal to another of its class (or of its strict twin,
    `strict`, which a decoded one is) with the same fields."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Value):
            return NotImplemented
        return _plain_class(type(self)) is _plain_class(type(other)) and \
            msgspec.structs.astuple(self) == msgspec.structs.astuple(other)

    def __ne__(self, other: object) -> bool:
        equal = self.__eq__(other)
        return equal if equal is NotImplemented else not equal

    def __hash__(self) -> int:
        return hash((_plain_class(type(self)), msgspec.structs.astuple(self)))


class Message(Value, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Fields every payload carries: `t`, seconds on the sender's clock (simulated time
    under the simulator), and `tick`, the lockstep tick or -1 outside lockstep. The wire is a
    plain msgpack map, as any msgpack library writes and reads it, these two first (hence
    every message class's `kw_only=True`: msgspec puts the fields of a class without it
    first)."""

    t: Finite = 0.0
    tick: int = -1


class Clock(Message, kw_only=True):
    """The simulator's tick in lockstep: just `t` and `tick`."""


class MotorGoal(Message, kw_only=True):
    pull_mm: Floats9


class MotorState(Message, kw_only=True):
    pull_mm: Floats9
    current_ma: Floats9
    temperature_c: Floats9
    hw_error: Ints9
    torque_on: bool
    rebooted: Bools9 = (False,) * MOTORS
    """Servos found rebooted (their RAM back to defaults) in this cycle, and set up again
    with their zero restored; their values are read after that."""


class Proximity(Message, kw_only=True):
    """VL53L0X ranges; None where the sensor sees no target (its status says why)."""

    range_mm: Ranges
    status: Statuses

    @property
    def sensed_mm(self) -> float | None:
        """The least valid range of the sensors; None when none sees a target."""
        valid = [r for r, s in zip(self.range_mm, self.status, strict=True)
                 if r is not None and s == 0]
        return min(valid, default=None)


class Target(Value, frozen=True, forbid_unknown_fields=True):
    center_mm: Point
    radius_mm: Finite


class SimTruth(Message, kw_only=True):
    """The simulator's ground truth: what motion capture would show on the bench."""

    backbone_mm: tuple[Point, ...]
    tip_mm: Point
    targets: tuple[Target, ...]
    distance_mm: Finite
    """Arm to nearest target surface; 0 at contact."""
    contact: bool
    slack: Bools9
    """Tendons that carry no tension: their pull asked a segment to lengthen."""
    clamped: Bools3
    """Sections held at their rest or solid length."""


class SimDisturb(Message, kw_only=True):
    """A disturbance injected into the simulator, for the robustness experiments."""

    tendon_offset_mm: Floats9
    """Tendon length lost (+) since calibration, as a slipped spool would."""
    targets: tuple[Target, ...] | None
    """Where the targets are now; nil leaves them where they are."""


class BendCmd(Message, kw_only=True):
    direction_rad: Finite
    amplitude_mm: Finite
    source: str


class Pull(Message, kw_only=True):
    """One behaviour's contribution to the tendon pulls, composed by the arbiter."""

    pull_mm: Floats9


class ResistMode(Message, kw_only=True):
    mode: ResistModeName
    restore_mm: Finite


class Phase(Message, kw_only=True):
    phase: PhaseName


class Estop(Message, kw_only=True):
    """Stop the arm, latched until an operator clears it (`tendril estop --clear`)."""

    reason: str
    clear: bool = False
    """True: the operator clears the latched estop; the arm may move again."""


class EpisodeResult(Message, kw_only=True):
    strategy: str
    reached: bool
    best_sensed_mm: Finite | None
    final_distance_mm: Finite | None
    ticks: int
    wall_s: Finite
    failure: str = ""
    """Why the episode could not be carried out ("" when it was), e.g. "knowledge
    unavailable: ..."; a failed episode is not a result about reaching."""

    def describe(self) -> str:
        """One line for a person: `strategy proportional, reached yes, ...`."""
        if self.failure:
            return f"FAILED: {self.failure}"
        best, final = self.best_sensed_mm, self.final_distance_mm
        return (f"strategy {self.strategy}, reached {'yes' if self.reached else 'no'}, "
                f"best sensed {'-' if best is None else f'{best:.1f} mm'}, "
                f"final distance {'-' if final is None else f'{final:.1f} mm'}, "
                f"{f'{self.ticks} ticks' if self.ticks else 'realtime'} in {self.wall_s:.1f} s")


class Log(Message, kw_only=True):
    level: str
    msg: str


class AgentInfo(Message, kw_only=True):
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
    tunable: tuple[str, ...] = ()
    """The config keys (`controller.restore_mm`) it takes while it runs (`param/set`)."""
    command: str = ""
    """How it was started, as one would type it again: `python -m MODULE ARGS`."""
    cpu_s: Finite = 0.0
    """CPU seconds its process has used (composed agents share a process: the same)."""
    rss_mb: Finite = 0.0
    """Its process's resident memory, MB (0 where the system does not say)."""
    behind: int = 0
    """Messages that have come for it and wait to be handled: how far it is behind."""
    restarts: int = 0
    """How many times its launcher has started it again (`--restarts`)."""


class EpisodeBegin(Message, kw_only=True):
    """The query of `agents/<name>/episode`: the agent leaves the episode it is in and
    begins episode `episode` afresh, with `config` (the effective config, TOML) and its
    files in `run_dir`, in the same process and session. It replies with its AgentInfo once
    it is live in the new episode."""

    episode: int
    config: str
    run_dir: str


class ParamSet(Message, kw_only=True):
    """Change a config value while the agents run (`tendril set KEY VALUE`)."""

    key: str
    """A dotted config key, e.g. `controller.restore_mm`."""
    value: str
    """The new value in TOML (`3.0`, `"off"`; a bare word is taken as a string)."""


class ParamChanged(Message, kw_only=True):
    """An agent's answer to a `param/set` of one of its tunable keys."""

    agent: str
    key: str
    value: str
    """The value now in force, in TOML."""
    was: str
    """The value before, in TOML."""
    refused: str
    """Why the value was not taken ("" when it was): the config check's words."""


class KnowledgeRecord(Message, kw_only=True):
    """One entry of the knowledge base, paper III.B (iii) "learning from history": the
    bending configuration, the resistance-to-bending configuration and the sensory data
    at one proximity reading, whose `t` and `tick` it carries. The reply of `knowledge/best`.

    Text fields are "" and numbers 0 until their first message has been heard."""

    phase: str
    """The controller's phase (`phase`) when the configuration was commanded."""
    direction_rad: Finite
    """The principal direction of bending (`bend/cmd`)."""
    amplitude_mm: Finite
    bend_source: str
    """Which behaviour sent the bend command, e.g. circumnutation or reach."""
    resist_mode: str
    """Resistance to bending (`resist/mode`): off / constant / proportional."""
    restore_mm: Finite
    pull_names: tuple[str, ...]
    """The behaviours whose `pull/<name>` contributions were heard, sorted by name..."""
    pull_mm: tuple[Floats9, ...]
    """...and their contributions, in the same order."""
    motor_pull_mm: Floats9
    """The tendon pulls the motors reported (`motor/state`)."""
    range_mm: Ranges
    """The reading's three ranges (`sensor/proximity`), None where a sensor sees nothing."""
    sensed_mm: Finite | None
    """The least valid range of the three; None when no sensor sees a target."""


class Sent(Value, frozen=True, forbid_unknown_fields=True):
    key: str
    count: int


class TickDone(Message, kw_only=True):
    """A stage's word that it has sent all it will send for `tick` (docs/protocol.md,
    Lockstep): how many messages on each relative key, keys without a message left out."""

    sent: tuple[Sent, ...]
    leaves_at: int = -1
    """With `tick` -1 (LEAVING): the agent leaves the lockstep, sending nothing of this tick
    or after (Lockstep, 8)."""


class JoinAsk(Message, kw_only=True):
    """The query of `agents/<stage>/join` (docs/protocol.md, Lockstep, 8): agent `agent`
    takes part in the lockstep from tick `from_tick` on, sending on `keys` (relative) in
    every tick; `from_tick` -1 takes back an earlier ask."""

    agent: str
    from_tick: int
    keys: tuple[str, ...]


class JoinAnswer(Message, kw_only=True):
    """A stage's reply to a JoinAsk: whether it waits for the joiner from that tick on
    (`taken`; a stage that waits for none of its keys takes it too), the newest tick it has
    handled (-1: none yet), its own join, for the joiner to wait for it (the tick it takes
    part from, and the keys it sends on in its ticks), and the members it waits for, each
    of which the joiner must hear from (one being resumed would not know of the join)."""

    taken: bool
    newest: int
    since: int
    keys: tuple[str, ...]
    members: tuple[str, ...]


class KnowledgeHistory(Message, kw_only=True):
    """The reply of `knowledge/history`: records in the order they were stored."""

    records: tuple[KnowledgeRecord, ...]


PhysicsName = Literal["kinematic", "mujoco"]


class TrialSpec(Message, kw_only=True):
    """One trial of an experiment (sim.experiments): the runner's answer to a worker's
    `experiment/next`. It runs as an episode of the worker's agents, on its own router
    (sim.experiments.worker)."""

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


class TrialResult(Message, kw_only=True):
    """What a worker measured of one trial, from the trial's `sim/truth` (as motion capture
    on the bench) and `episode/result`; `failure` says why there is no measurement."""

    experiment: str
    index: int
    worker: str
    failure: str
    reached: bool
    ticks: int
    best_sensed_mm: Finite | None
    final_distance_mm: Finite | None
    best_distance_mm: Finite | None
    """The paper's measure: the least true arm-to-target gap during the reaching phase."""
    reach_time_s: Finite | None
    """From the start of the reaching to the first contact (gap <= controller.contact_mm)."""
    tip_sd_mm: Finite | None
    """Stability over the last `sim.experiments.metrics.SETTLE_S` of the episode: the RMS
    distance of the tip from its mean..."""
    distance_sd_mm: Finite | None
    """...the standard deviation of the gap..."""
    tip_speed_mm_per_s: Finite | None
    """...and the tip's mean speed."""
    settling_s: Finite | None
    """With `mujoco.impulse_tick`, apart from reaching: from the push until the tip stays
    within `sim.experiments.metrics.SETTLED_MM` of where it ends..."""
    disturbed_rms_mm: Finite | None
    """...and its RMS distance from there after the push; None without a push."""
    wall_s: Finite


M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    """The msgpack bytes of `msg`; numpy arrays and scalars become plain lists and numbers.
    Checked as `decode` checks, so no agent can send what no agent would accept."""
    payload = _ENCODER.encode(msg)
    _check(type(msg), payload)
    return payload


def decode(cls: type[M], payload: bytes) -> M:
    """The `cls` message in `payload`, or `BadPayload` saying what is wrong with it: only a
    map with exactly the message's fields, of the right types, vector lengths and finite
    values, is one. msgspec checks the type hints in C as it decodes the map straight into
    the message, once, into `strict(cls)`, a subclass of `cls` whose every field is required
    (msgspec would fill a missing field that has a default)."""
    try:
        return _decoder(cls).decode(payload)
    except msgspec.ValidationError as e:
        raise BadPayload(f"{cls.__name__}: {_reason(str(e))}") from None
    except msgspec.DecodeError as e:
        raise BadPayload(f"not msgpack: {e}") from None


def as_dict(msg: Message) -> dict[str, Any]:
    """The message as the plain map that goes on the wire."""
    return msgspec.to_builtins(msg, enc_hook=_plain)


def _plain(value: Any) -> Any:
    """What msgspec cannot encode itself: numpy arrays and scalars, as lists and numbers."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise NotImplementedError(f"cannot encode {type(value).__name__} in a message")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_plain)


@cache
def _decoder(cls: type) -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(strict(cls))


def _check(cls: type, payload: bytes) -> None:
    """BadPayload unless `payload` is exactly a `cls` (`decode`)."""
    decode(cls, payload)


@cache
def strict(cls: type) -> type:
    """`cls` with every field required, nested messages' too: a subclass of `cls`, with its
    name, methods and wire, that a decoded message is an instance of (and equal to one of
    `cls` with the same fields)."""
    if _plain_class(cls) is not cls:
        return cls
    hints = typing.get_type_hints(cls, include_extras=True)
    twin = msgspec.defstruct(cls.__name__, [(n, _strict(hints[n])) for n in cls.__struct_fields__],
                             bases=(cls,), module=cls.__module__)
    twin._plain = cls
    return twin


def _plain_class(cls: type) -> type:
    """The message class of `cls`, a strict twin's or its own."""
    return cls.__dict__.get("_plain", cls)


def _strict(hint: Any) -> Any:
    """The type `hint` with every message in it replaced by its strict twin."""
    if isinstance(hint, type) and issubclass(hint, msgspec.Struct):
        return strict(hint)
    origin, args = get_origin(hint), get_args(hint)
    if origin is Annotated:
        return Annotated[(_strict(args[0]), *hint.__metadata__)]
    if origin is tuple:
        return tuple[tuple(a if a is Ellipsis else _strict(a) for a in args)]
    if origin in (types.UnionType, typing.Union):
        return functools.reduce(operator.or_, map(_strict, args))
    return hint


_WORDING = [
    (re.compile(r"`float` [<>]= [-+]?1\.7976931348623157e\+308"), "a finite `float`"),
    (re.compile(r"of length [<>]= (\d+)"), r"of \1 values"),
]
"""msgspec's reasons in the project's words: a bound of Finite says "finite", a bound of
`vector` the length it needs."""


def _reason(text: str) -> str:
    for pattern, words in _WORDING:
        text = pattern.sub(words, text)
    return text
