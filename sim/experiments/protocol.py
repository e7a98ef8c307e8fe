"""An experiment's protocol: what to run, declared in a TOML file whose keys `load` shows
(docs/experiments.md)."""

from __future__ import annotations

import itertools
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

from sim.scenarios import ScenarioError, load_scenario
from tendril import config
from tendril.messages import PhysicsName, ResistModeName, TrialSpec

KEYS = {"name", "trials", "seed", "physics", "strategies", "profile", "settings", "scenarios",
        "sweep", "variants", "equivalence_mm", "assumed_sd_mm", "predictions"}
NOT_SETTINGS = ("label", "strategies", "others_from")
"""A variant's keys that name it or say what it runs, not settings."""
NAME = re.compile(r"[A-Za-z0-9_-]+")
"""An experiment's name is a key chunk: it prefixes its keys and its trials' arms."""


class ProtocolError(ValueError):
    """A protocol file that cannot be run; the text names the file and the key."""


@dataclass(frozen=True)
class Protocol:
    """What to run (`load`). A cell is one sweep point, scenario, placement and strategy;
    its trials differ by seed (the sensor noise), and trial k has the same seed in every
    strategy of its placement, so that strategies compare paired over trials."""

    path: Path
    name: str
    trials: int
    seed: int
    physics: PhysicsName
    strategies: tuple[ResistModeName, ...]
    settings: dict[str, Any]
    scenarios: tuple[tuple[str, tuple[int, ...]], ...]
    """Each scenario's name and the indexes of its chosen placements."""
    sweep: dict[str, list[Any]]
    variants: tuple[dict[str, Any], ...] = ({},)
    """The settings each variant changes ({} alone without variants)."""
    equivalence_mm: float | None = None
    """The margin within which two strategies count as the same (two one-sided tests)."""
    assumed_sd_mm: float | None = None
    """The SD of the placements' differences the design's power analysis assumes."""
    predictions: tuple[tuple[str, str], ...] = ()
    """(what, predicted) pairs, written before the run."""
    labels: tuple[str | None, ...] = ()
    """Each variant's `label`, None where it has none."""
    variant_strategies: tuple[tuple[ResistModeName, ...] | None, ...] = ()
    """Each variant's own `strategies`, None where it runs the protocol's."""
    others_from: tuple[int, ...] = ()
    """Each variant's source of the strategies it does not run: the index of an earlier
    variant (its own for one that runs the protocol's)."""

    def sweep_points(self) -> list[dict[str, Any]]:
        """Every variant with every combination of the sweep's values ({} alone without
        either)."""
        return [point for point, _ in self._points()]

    def _own(self) -> tuple[tuple[ResistModeName, ...] | None, ...]:
        """Each variant's own strategies, None where it runs the protocol's."""
        return self.variant_strategies or (None,) * len(self.variants)

    def _points(self) -> list[tuple[dict[str, Any], tuple[ResistModeName, ...]]]:
        """Each sweep point with the strategies it runs."""
        names = list(self.sweep)
        return [({**variant, **dict(zip(names, values, strict=True))}, mine or self.strategies)
                for variant, mine in zip(self.variants, self._own(), strict=True)
                for values in itertools.product(*(self.sweep[n] for n in names))]

    def shares(self) -> dict[tuple[str, ...], tuple[tuple[str, ...], tuple[str, ...]]]:
        """Of each sweep point that runs only some strategies, its settings (as a trial's)
        against (the settings of the point its others are taken from, those strategies):
        its variant's `others_from` at the same sweep values."""
        names = list(self.sweep)
        sources = self.others_from or range(len(self.variants))
        found = {}
        for v, (variant, source, mine) in enumerate(zip(self.variants, sources, self._own(),
                                                        strict=True)):
            if source == v:  # it runs every strategy itself
                continue
            others = tuple(s for s in self.strategies if s not in mine)
            for values in itertools.product(*(self.sweep[n] for n in names)):
                swept = dict(zip(names, values, strict=True))
                found[self._settings({**variant, **swept})] = (
                    self._settings({**self.variants[source], **swept}), others)
        return found

    def point_labels(self) -> dict[tuple[str, ...], str]:
        """The sweep points' settings (as a trial's) named by their variant's `label`, where
        the variant has one and the protocol sweeps nothing."""
        if self.sweep:
            return {}
        return {self._settings(variant): label
                for variant, label in zip(self.variants, self.labels, strict=False) if label}

    def _settings(self, point: dict[str, Any]) -> tuple[str, ...]:
        return tuple(f"{k}={config.toml_value(v)}" for k, v in {**self.settings,
                                                                **point}.items())

    def trial_specs(self) -> list[TrialSpec]:
        """Every trial, numbered trial by trial (every cell's first trial, then every
        cell's second...), within one by sweep point, scenario, placement, strategy: a
        run cut short holds whole rounds of the cells."""
        cells = [(self._settings(point), scenario, placement, strategy)
                 for point, strategies in self._points()
                 for scenario, placements in self.scenarios for placement in placements
                 for strategy in strategies]
        return [TrialSpec(experiment=self.name, index=n, scenario=scenario,
                          placement=placement, strategy=strategy, seed=self.seed + k,
                          physics=self.physics, settings=settings)
                for n, (k, (settings, scenario, placement, strategy)) in enumerate(
                    itertools.product(range(self.trials), cells))]


def load(path: str | Path) -> Protocol:
    """The protocol in the TOML file at `path`; ProtocolError naming what is wrong:

        name = "paper"                    # the experiment's name: its runs/ folder, its keys
        trials = 10                       # trials per cell
        seed = 0                          # trial k of every cell has sim.seed = seed + k
        physics = "kinematic"             # or "mujoco"
        strategies = ["off", "constant", "proportional"]
        profile = "paper"                 # optional: a named profile (tendril/profiles/), which
        settings = { "controller.rotations" = 6 }   # settings override; launch.py --set each

        [[scenarios]]
        name = "paper_100"
        placements = "all"                # or "observable", "reachable", or a list of indexes

        [sweep]                           # optional: every combination is a set of cells
        "controller.contact_mm" = [3.0, 5.0]

        [[variants]]                      # optional: each a set of cells, one setting changed
        label = "defaults"                # at a time (a sensitivity's design), times the sweep
        [[variants]]
        "controller.restore_mm" = 4.0
        strategies = ["proportional"]     # optional: only these; the others are taken from
        others_from = "defaults"          # the variant of this label (default: the first),
                                          # for settings that reach only these

        equivalence_mm = 1.0              # optional: the margin of "the same" (TOST)
        assumed_sd_mm = 1.5               # optional: the placements' SD the power analysis takes
        [predictions]                     # optional: what each claim will show, written before
        "off vs proportional" = "..."     # the run; recorded with it, reported beside the outcome
    """
    path = Path(path)
    data = config.read_toml(path, "protocol", ProtocolError)

    def fail(key: str, why: str) -> ProtocolError:
        return ProtocolError(f"{path}: {key}: {why}")

    if unknown := set(data) - KEYS:
        raise fail(", ".join(sorted(unknown)), f"unknown key (known: {', '.join(sorted(KEYS))})")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise fail("name", f"{name!r}: letters, digits, '-' and '_' only (it is a key chunk)")
    trials, seed = data.get("trials", 1), data.get("seed", 0)
    if not isinstance(trials, int) or isinstance(trials, bool) or trials < 1:
        raise fail("trials", f"{trials!r}: a whole number of trials per cell, 1 or more")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise fail("seed", f"{seed!r}: a whole number, 0 or more")
    physics = data.get("physics", "kinematic")
    if physics not in get_args(PhysicsName):
        raise fail("physics", f"{physics!r}: one of {', '.join(get_args(PhysicsName))}")
    strategies = _strategies(data.get("strategies", list(get_args(ResistModeName))),
                             "strategies", fail)
    settings = data.get("settings", {})
    sweep = data.get("sweep", {})
    if not isinstance(settings, dict):
        raise fail("settings", "a table of config keys, e.g. { \"controller.rotations\" = 6 }")
    if "profile" in data:
        try:
            settings = {**config.profile(data["profile"]), **settings}
        except (config.ConfigError, TypeError) as e:
            raise fail("profile", str(e)) from None
    if not isinstance(sweep, dict) or any(not isinstance(v, list) or not v
                                          for v in sweep.values()):
        raise fail("sweep", "a table of config keys, each with a list of values")
    variants = tuple(_variants(data.get("variants", [{}]), fail))
    labels = tuple(v.get("label") for v in data.get("variants", []))
    own = tuple(None if "strategies" not in v else
                _strategies(v["strategies"], f"variants[{i}].strategies", fail)
                for i, v in enumerate(data.get("variants", [{}])))
    sources = tuple(_sources(data.get("variants", [{}]), own, fail))
    margins = {}
    for key in ("equivalence_mm", "assumed_sd_mm"):
        value = data.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                                  or value <= 0):
            raise fail(key, f"{value!r}: a length in mm, above 0")
        margins[key] = None if value is None else float(value)
    predictions = data.get("predictions", {})
    if not isinstance(predictions, dict) or any(not isinstance(v, str)
                                                for v in predictions.values()):
        raise fail("predictions", "a table of texts, e.g. [predictions] \"off vs "
                   "proportional\" = \"proportional comes 0.5 mm closer\"")
    for point in Protocol(path, name, 1, 0, physics, (), {}, (), sweep,
                          variants).sweep_points():
        try:
            config.override(config.load(), {**settings, **point}, where=f"{path}: settings")
        except config.ConfigError as e:
            raise ProtocolError(str(e)) from None
    return Protocol(path=path, name=name, trials=trials, seed=seed, physics=physics,
                    strategies=strategies, settings=settings,
                    scenarios=tuple(_scenarios(data.get("scenarios"), fail)), sweep=sweep,
                    variants=variants, **margins, predictions=tuple(predictions.items()),
                    labels=labels, variant_strategies=own, others_from=sources)


def _sources(entries: list[dict], own: tuple, fail) -> list[int]:
    """Each variant's `others_from` as the index of an earlier variant that runs the
    protocol's strategies (its own index where it runs them itself)."""
    labels = [entry.get("label") for entry in entries]
    sources = []
    for i, entry in enumerate(entries):
        key = f"variants[{i}]"
        if own[i] is None:
            if "others_from" in entry:
                raise fail(f"{key}.others_from", "only for a variant with its own "
                           "`strategies`")
            sources.append(i)
            continue
        wanted = entry.get("others_from", labels[0])
        full = [j for j in range(i) if own[j] is None]
        found = [j for j in full if labels[j] == wanted]
        if not found:
            raise fail(f"{key}.others_from" if "others_from" in entry else f"{key}.strategies",
                       f"{wanted!r}: the label of an earlier variant that runs every "
                       f"strategy (the first by default); labelled so: "
                       f"{', '.join(repr(labels[j]) for j in full) or 'none'}")
        sources.append(found[0])
    return sources


def _strategies(value: Any, key: str, fail) -> tuple[ResistModeName, ...]:
    if not isinstance(value, list) or not value or \
            any(s not in get_args(ResistModeName) for s in value):
        raise fail(key, f"{value!r}: a list of {', '.join(get_args(ResistModeName))}")
    return tuple(value)


def _variants(entries: Any, fail) -> list[dict[str, Any]]:
    """Each variant's settings (NOT_SETTINGS left out)."""
    if not isinstance(entries, list) or not entries or \
            any(not isinstance(v, dict) for v in entries):
        raise fail("variants", "a list of tables of config keys, e.g. [[variants]] "
                   "\"controller.restore_mm\" = 4.0 (an empty one: `label = \"defaults\"`)")
    chosen = [{k: v for k, v in entry.items() if k not in NOT_SETTINGS} for entry in entries]
    for i, variant in enumerate(chosen):
        if variant in chosen[:i]:
            raise fail(f"variants[{i}]", "the same settings as an earlier variant")
    return chosen


def _scenarios(entries: Any, fail) -> list[tuple[str, tuple[int, ...]]]:
    if not isinstance(entries, list) or not entries:
        raise fail("scenarios", "a list of tables, e.g. [[scenarios]] name = \"paper_100\"")
    chosen = []
    for i, entry in enumerate(entries):
        where = f"scenarios[{i}]"
        if not isinstance(entry, dict) or set(entry) - {"name", "placements"} or \
                "name" not in entry:
            raise fail(where, "a table with `name` and, optionally, `placements`")
        try:
            scenario = load_scenario(entry["name"])
        except ScenarioError as e:
            raise fail(f"{where}.name", str(e)) from None
        wanted = entry.get("placements", "all")
        count = len(scenario.placements)
        if wanted == "all":
            indexes = tuple(range(count))
        elif wanted == "observable":
            indexes = tuple(n for n, p in enumerate(scenario.placements) if p.observable)
        elif wanted == "reachable":
            indexes = tuple(n for n, p in enumerate(scenario.placements)
                            if p.observable and p.reachable)
        elif isinstance(wanted, list) and all(isinstance(n, int) and 0 <= n < count
                                              for n in wanted):
            indexes = tuple(wanted)
        else:
            raise fail(f"{where}.placements", f"{wanted!r}: \"all\", \"observable\", "
                       f"\"reachable\" or a list of indexes below {count} "
                       f"({scenario.name} has {count} placements)")
        chosen.append((entry["name"], indexes))
    return chosen


def trial_config(spec: TrialSpec) -> config.Config:
    """The config a trial runs with: the defaults, its settings over them, and its
    scenario, placement, strategy, seed and physics over those."""
    values = {k: tomllib.loads(f"v = {v}")["v"]
              for k, v in (s.split("=", 1) for s in spec.settings)}
    values |= {"sim.scenario": spec.scenario, "sim.placement": spec.placement,
               "controller.strategy": spec.strategy, "sim.seed": spec.seed,
               "sim.physics": spec.physics}
    return config.override(config.load(), values)
