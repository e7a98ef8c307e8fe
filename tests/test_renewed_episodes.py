"""A new episode of agents that run already (`agents/<name>/episode`, tendril.episodes) is
the episode a new process would run, byte for byte: for each strategy and both
simulators, the per-tick `motor/goal` stream of an episode begun in a composed process that
ran others before it, quiet and beside a CPU hog, is that of the episode its process began
with; and one process per agent, begun anew the same way, gives it too. Real router, real
processes."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import msgspec
import pytest
import zenoh

from tendril import bus, config, keys
from tendril.episodes import begin
from tendril.messages import EpisodeResult, decode
from tendril.roster import BEHAVIOURS, MODULES
from tests.conftest import ROOT, cpu_hog, wait_for

pytestmark = pytest.mark.timeout(900)

STRATEGIES = ("off", "constant", "proportional")
SETTINGS = {"controller.rotations": 1, "sim.seed": 7}
"""Short episodes: one rotation (300 ticks of exploration), then the reaching."""


class Arm:
    """The agents of arm0 on a router of the test's: composed in one process, or one
    process each; each episode's goals, per tick, and its result."""

    def __init__(self, folder: Path, first: config.Config, composed: bool) -> None:
        self.folder, self.count = folder, 0
        self.endpoint = bus.free_endpoint()
        self.router = bus.open_router(self.endpoint)
        self.session = bus.open_session(self.endpoint, "client")
        self.goals: dict[int, bytes] = {}
        self.results: list[EpisodeResult] = []
        self.lock = threading.Lock()
        self.subscribers = [
            self.session.declare_subscriber(keys.MOTOR_GOAL.on("arm0"), zenoh.handlers.Callback(
                self._goal, indirect=False)),
            self.session.declare_subscriber(keys.EPISODE_RESULT.on("arm0"), self._result)]
        run_dir = self._folder(first)
        common = ["--connect", self.endpoint, "--run-dir", str(run_dir), "--config",
                  str(run_dir / "config.toml"), "--log-level", "WARNING"]
        modules = [MODULES[n] for n in (*BEHAVIOURS, "sim")]
        if composed:
            self.procs = [subprocess.Popen([sys.executable, "-m", "tendril.compose", *modules,
                                            *common], cwd=ROOT)]
        else:
            self.procs = [subprocess.Popen([sys.executable, "-m", m, *common], cwd=ROOT)
                          for m in modules[:-1]]
            wait_for(lambda: self._live(BEHAVIOURS), 60, "the behaviours live")
            self.procs.append(subprocess.Popen([sys.executable, "-m", "sim", *common],
                                               cwd=ROOT))

    def _live(self, names) -> bool:
        tokens = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in self.session.liveliness().get(
            f"{keys.prefix('arm0')}/{keys.AGENTS_ANY}", timeout=2.0) if r.ok}
        return set(names) <= tokens

    def _folder(self, cfg: config.Config) -> Path:
        run_dir = self.folder / f"episode-{self.count}"
        run_dir.mkdir(parents=True)
        (run_dir / "config.toml").write_text(config.dump(cfg))
        return run_dir

    def _goal(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            self.goals.setdefault(msgpack.unpackb(payload)["tick"], payload)

    def _result(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.results.append(decode(EpisodeResult, sample.payload.to_bytes()))

    def episode(self) -> tuple[EpisodeResult, tuple[bytes, ...]]:
        """The result of the episode under way (its wall time left out), and its goals of
        ticks 0 to its last."""
        wait_for(lambda: len(self.results) > self.count, 300, f"episode {self.count}'s result")
        last = self.results[self.count].ticks  # the arbiter's goal of the result's tick too,
        wait_for(lambda: last in self.goals, 30, "its last goal")  # not to hear it next time
        with self.lock:
            result, goals = self.results[self.count], dict(self.goals)
            self.goals.clear()
        assert result.failure == "", result
        return msgspec.structs.replace(result, wall_s=0.0), tuple(goals[n] for n in
                                                                  range(result.ticks))

    def next(self, cfg: config.Config) -> None:
        """Begin the next episode with `cfg`: the behaviours first, then the simulator."""
        self.count += 1
        run_dir = self._folder(cfg)
        text = config.dump(cfg)
        begin(self.session, "arm0", BEHAVIOURS, self.count, text, str(run_dir))
        begin(self.session, "arm0", ("sim",), self.count, text, str(run_dir))

    def close(self) -> None:
        for proc in self.procs:
            proc.terminate()
        for proc in self.procs:
            proc.wait(10)
        for subscriber in self.subscribers:
            subscriber.undeclare()
        self.session.close()
        self.router.close()


def configs(physics: str) -> dict[str, config.Config]:
    return {s: config.override(config.load(None), {**SETTINGS, "sim.physics": physics,
                                                   "controller.strategy": s})
            for s in STRATEGIES}


@pytest.mark.parametrize("physics", ["kinematic", "mujoco"])
def test_each_strategy_begun_again_beside_a_cpu_hog_is_its_first_episode_byte_for_byte(
        tmp_path, physics):
    """One composed process: each strategy's episode in turn (the first the one it began
    with), then each again beside a CPU hog, begun by the same agents; each again is its
    first, goal for goal; and the same strategies differ from each other."""
    cfg = configs(physics)
    arm = Arm(tmp_path, cfg["off"], composed=True)
    try:
        first = {}
        for n, strategy in enumerate(STRATEGIES):
            if n:
                arm.next(cfg[strategy])
            first[strategy] = arm.episode()
        with cpu_hog():
            for strategy in STRATEGIES:
                arm.next(cfg[strategy])
                assert arm.episode() == first[strategy], strategy
    finally:
        arm.close()
    assert len({goals for _, goals in first.values()}) == 3
    assert {r.strategy for r, _ in first.values()} == set(STRATEGIES)


def test_agents_in_processes_of_their_own_begin_the_composed_episode_byte_for_byte(tmp_path):
    """One process per agent: an episode begun after another is the one a composed process
    began with (the kinematic simulator, proportional resistance)."""
    cfg = configs("kinematic")
    composed = Arm(tmp_path / "composed", cfg["proportional"], composed=True)
    try:
        reference = composed.episode()
    finally:
        composed.close()
    separate = Arm(tmp_path / "separate", cfg["off"], composed=False)
    try:
        separate.episode()
        separate.next(cfg["proportional"])
        assert separate.episode() == reference
    finally:
        separate.close()
