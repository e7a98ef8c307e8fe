"""A run's episodes planned before any agent starts: the config they start from, each one's
folder and its placement or seed (sim.vary), and what its result is a result of."""

from __future__ import annotations

import argparse
import itertools
import time
from dataclasses import dataclass
from pathlib import Path

from launcher.options import LaunchError, is_int, settings_of
from sim.scenarios import ScenarioError, load_scenario
from sim.twin import TTY
from sim.world import placed_targets, placement_of
from tendril import config, recording
from tendril.messages import as_dict


@dataclass(frozen=True)
class Replay:
    """--replay: the recording, and the config recorded with it (None: not recorded)."""

    path: Path
    cfg: config.Config | None


@dataclass(frozen=True)
class Episode:
    """One episode of a launcher's run: its number from 0, its folder, its config."""

    number: int
    out: Path
    cfg: config.Config


class Plan:
    """The episodes of one launcher's run; LaunchError for flags that cannot make one."""

    def __init__(self, args: argparse.Namespace, several: bool) -> None:
        self.args = args
        self.emulate = args.emulate
        self.several = several
        """Episodes one after another, each in its folder `episode-NNN` of the run folder."""
        run_id = time.strftime("%Y%m%d-%H%M%S") + f"-{args.mode}"
        self.root = Path(args.out or Path("runs") / run_id)
        """The run folder; with several episodes each has its folder in it (`episode`)."""
        self.replay = self._replay()
        self.settings = settings_of(args)
        if self.replay is not None:
            self.settings["sim.replay"] = str(self.replay.path)
        self.base = config.override(self._config(), self.settings)
        """The config of the command line, before an episode's own settings."""
        self.placements, index = self._scenario(self.base)
        if index is not None:  # --placement by name: the index the agents' configs take
            self.settings["sim.placement"] = index

    def first_episode(self) -> int:
        """--resume of several episodes: the first whose folder holds no summary yet."""
        if not self.args.resume or not self.several:
            return 0
        return next(n for n in itertools.count()
                    if not (self.episode(n).out / "summary.json").exists())

    def episode(self, number: int) -> Episode:
        """Episode `number`'s folder and config: the run folder for a run of one episode,
        else `episode-NNN` in it, whose placement or seed follows sim.vary."""
        out = self.root / f"episode-{number:03d}" if self.several else self.root
        settings = dict(self.settings)
        if self.emulate:  # the twin's devices, and a calibration of their own
            settings |= {"motors.port": str((out / TTY).resolve()),
                         "motors.calibration_file": str((out / "servos.toml").resolve())}
        cfg = config.override(self._config(), settings)
        if number and self.placements:
            sim = cfg.sim
            if sim.vary == "placement":
                turn = sim.placement + number
                varied = {"sim.placement": turn % self.placements,
                          "sim.seed": sim.seed + turn // self.placements}
            else:
                varied = {"sim.seed": sim.seed + number}
            cfg = config.override(cfg, varied)
        return Episode(number, out, cfg)

    def conditions(self, episode: Episode, arm: str) -> dict[str, object]:
        """What an episode's result is a result of, for its summary."""
        cfg = episode.cfg
        mode = self.args.mode
        backend = ("emulated hardware" if self.emulate else "hardware" if mode == "hardware"
                   else "replay" if self.replay is not None else cfg.sim.physics)
        conditions: dict[str, object] = {
            "episode": episode.number, "mode": mode, "backend": backend,
            "lockstep": mode == "sim" and cfg.sim.lockstep, "arm": arm}
        if self.replay is not None:  # the truth, and so final_distance_mm, is the recording's
            conditions["replay"] = str(self.replay.path)
        if self.placements:
            placement = placement_of(cfg)
            conditions |= {"scenario": cfg.sim.scenario, "placement": placement.name,
                           "placement_index": cfg.sim.placement, "seed": cfg.sim.seed,
                           "targets": [as_dict(t) for t in placed_targets(cfg, placement)]}
        return conditions

    def conditions_line(self, episode: Episode) -> str:
        c = self.conditions(episode, "")
        if not self.placements:
            return str(c["backend"])
        return f"scenario {c['scenario']}, placement {c['placement']}, seed {c['seed']}"

    def _replay(self) -> Replay | None:
        """--replay: the recording and the config it holds, once both are known good."""
        if self.args.replay is None:
            return None
        if self.args.mode != "sim":
            raise LaunchError("--replay plays a recording back in the simulator's place: use "
                              "it with --sim")
        if self.several:
            raise LaunchError("--replay plays back one recorded episode: leave --episodes out")
        path = Path(self.args.replay).resolve()
        try:
            text = recording.config_text(path)
            cfg = config.loads(text, f"{path} (its {recording.CONFIG})") if text else None
        except recording.RecordingError as e:
            raise LaunchError(str(e)) from None
        if cfg is None and self.args.config is None:
            raise LaunchError(f"--replay: {path} holds no config (not recorded by a launcher); "
                              f"give the run's config with --config")
        return Replay(path, cfg)

    def _config(self) -> config.Config:
        """The config the settings go over: --config, else a replayed recording's, else the
        paper's defaults."""
        if self.args.config is None and self.replay is not None:
            return self.replay.cfg
        return config.load(self.args.config)

    def _scenario(self, base: config.Config) -> tuple[int, int | None]:
        """How many placements the episode's scenario has (0 on the real arm), and the
        index of the placement `--placement` names (None if it gave none, or an index);
        LaunchError, before any agent starts, for a scenario or placement not there."""
        if self.args.mode != "sim" and not self.emulate:
            return 0, None
        try:
            scenario = load_scenario(base.sim.scenario)
            if isinstance(name := self.args.placement, str) and not is_int(name):
                return len(scenario.placements), scenario.placements.index(
                    scenario.placement(name))
            placement_of(base)
        except ScenarioError as e:
            raise LaunchError(str(e)) from None
        return len(scenario.placements), None
