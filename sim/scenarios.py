"""Spherical targets and the scenarios that place them (paper, section IV.B), one TOML file
each in `sim/scenarios/` (`load_scenario`)."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.proximity_model import cone_sphere_range
from tendril.config import Controller, Sensors
from tendril.messages import Target

SCENARIO_DIR = Path(__file__).with_name("scenarios")


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Placement:
    """One arrangement of targets, tagged with what the arm can do about it. The paper
    places a 160 mm target at 5 locations and a 100 mm target at 13, "covering different
    heights, angles and distances", and sorts them by what the arm can do (its Fig. 8):
    unobservable, observable but unreachable, observable and reachable. The tags come from
    `tag_placement` over a sampled workspace of the arm, not from judgement."""

    name: str
    targets: tuple[Target, ...]
    reachable: bool
    """Some configuration of the arm puts its tip within contact of a target's surface."""
    observable: bool
    """Some configuration of the arm has a target in a proximity sensor's cone and range."""


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    placements: tuple[Placement, ...]
    path: Path

    def placement(self, name: str) -> Placement:
        """The placement called `name`, or a `ScenarioError` listing the placements."""
        for p in self.placements:
            if p.name == name:
                return p
        names = ", ".join(p.name for p in self.placements)
        raise ScenarioError(f"{self.path}: no placement '{name}' (placements: {names})")


class Tags(NamedTuple):
    reachable: bool
    observable: bool


def available_scenarios() -> list[str]:
    """Names of the scenario files in `SCENARIO_DIR`."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """The scenario named `name_or_path` (a file in `SCENARIO_DIR`) or at that path:

        name = "default"
        description = "..."

        [[placements]]
        name = "front"
        targets = [{center_mm = [120.0, 100.0, 250.0], radius_mm = 50.0}]
        reachable = true
        observable = true
    """
    text = str(name_or_path)
    is_path = isinstance(name_or_path, Path) or text.endswith(".toml") or "/" in text
    path = Path(name_or_path) if is_path else SCENARIO_DIR / f"{text}.toml"
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        available = ", ".join(available_scenarios())
        raise ScenarioError(
            f"no scenario {text!r}: {path} does not exist (available: {available})"
        ) from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    return _scenario(data, path)


def target_arrays(targets: Sequence[Target]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centres (T, 3) and radii (T,) of `targets`, as `cone_sphere_range` takes them."""
    centres = np.array([t.center_mm for t in targets], float).reshape(-1, 3)
    radii = np.array([t.radius_mm for t in targets], float)
    return centres, radii


def surface_gap_mm(points_mm: ArrayLike, body_radius_mm: ArrayLike, centres: ArrayLike,
                   radii: ArrayLike) -> NDArray[np.float64]:
    """(...,) gap between the arm's surface and the nearest target surface, 0 where they
    meet: the arm is a tube of `body_radius_mm` (P,) around its backbone points (..., P, 3)."""
    points = np.asarray(points_mm, float)[..., :, None, :]
    gaps = (np.linalg.norm(points - np.asarray(centres, float), axis=-1)
            - np.asarray(radii, float) - np.asarray(body_radius_mm, float)[:, None])
    return np.maximum(gaps.min(axis=(-2, -1)), 0.0)


def tag_placement(
    targets: Sequence[Target],
    body_points: ArrayLike,
    body_radius_mm: ArrayLike,
    sensor_origins: ArrayLike,
    sensor_axes: ArrayLike,
    half_angle_rad: float,
    contact_mm: float = Controller.contact_mm,
    max_range_mm: float = Sensors.max_range_mm,
) -> Tags:
    """What the arm can do about `targets`, over a sampled workspace of N configurations.

    `body_points` (N, P, 3) are the arm's backbone points, `body_radius_mm` (P,) its
    radius there; `sensor_origins` and `sensor_axes` (N, n, 3) the sensor poses in the
    same configurations. Reachable: in some configuration the arm's surface comes within
    `contact_mm` of a target's. Observable: some sensor's cone meets a target within
    `max_range_mm`.
    """
    centres, radii = target_arrays(targets)
    gaps = surface_gap_mm(body_points, body_radius_mm, centres, radii)
    ranges = cone_sphere_range(sensor_origins, sensor_axes, half_angle_rad, centres, radii)
    return Tags(
        reachable=bool(np.any(gaps <= contact_mm)),
        observable=bool(np.any(ranges <= max_range_mm)),
    )


def _scenario(data: dict[str, Any], path: Path) -> Scenario:
    top = _table(data, _SCENARIO_KEYS, path, "")
    placements = tuple(
        _placement(_table(p, _PLACEMENT_KEYS, path, f"placements[{i}]."), path, i)
        for i, p in enumerate(top["placements"])
    )
    if not placements:
        raise ScenarioError(f"{path}: 'placements' is empty; a scenario needs one at least")
    names = [p.name for p in placements]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ScenarioError(f"{path}: placement names repeat: {', '.join(duplicates)}")
    return Scenario(top["name"], top["description"], placements, path)


def _placement(p: dict[str, Any], path: Path, i: int) -> Placement:
    targets = tuple(
        Target(**_table(t, _TARGET_KEYS, path, f"placements[{i}].targets[{j}]."))
        for j, t in enumerate(p["targets"])
    )
    if not targets:
        raise ScenarioError(f"{path}: 'placements[{i}].targets' is empty")
    return Placement(p["name"], targets, p["reachable"], p["observable"])


def _table(
    data: Any, schema: dict[str, tuple[str, Callable[[Any], Any]]], path: Path, prefix: str
) -> dict[str, Any]:
    """`data` checked against `schema`: key -> (what it must be, a converter that returns
    the value or None when it is wrong)."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: '{prefix.rstrip('.')}' must be a table, got {data!r}")
    unknown = sorted(data.keys() - schema.keys())
    if unknown:
        known = ", ".join(sorted(schema))
        raise ScenarioError(f"{path}: unknown key '{prefix}{unknown[0]}' (known: {known})")
    missing = sorted(schema.keys() - data.keys())
    if missing:
        raise ScenarioError(f"{path}: missing key '{prefix}{missing[0]}'")
    values = {}
    for key, (what, convert) in schema.items():
        value = convert(data[key])
        if value is None:
            raise ScenarioError(f"{path}: '{prefix}{key}' must be {what}, got {data[key]!r}")
        values[key] = value
    return values


def _string(value: Any) -> str | None:
    return value if isinstance(value, str) else None


def _boolean(value: Any) -> bool | None:
    return value if isinstance(value, bool) else None


def _list(value: Any) -> list[Any] | None:
    return value if isinstance(value, list) else None


def _number(value: Any) -> float | None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    return float(value) if ok else None


def _point(value: Any) -> tuple[float, ...] | None:
    if not isinstance(value, list) or len(value) != 3:
        return None
    xyz = tuple(_number(v) for v in value)
    return None if None in xyz else xyz


def _positive(value: Any) -> float | None:
    number = _number(value)
    return number if number is not None and number > 0 else None


_SCENARIO_KEYS = {
    "name": ("a string", _string),
    "description": ("a string", _string),
    "placements": ("an array of tables ([[placements]])", _list),
}
_PLACEMENT_KEYS = {
    "name": ("a string", _string),
    "targets": ("an array of targets", _list),
    "reachable": ("true or false", _boolean),
    "observable": ("true or false", _boolean),
}
_TARGET_KEYS = {
    "center_mm": ("3 finite numbers [x, y, z]", _point),
    "radius_mm": ("a positive number", _positive),
}
