"""A worker: takes trials from an experiment's runner over Zenoh and runs them, one after
another, as episodes of one composed process that it keeps (docs/benchmarks.md). It stops
when the runner says `done`."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from sim.experiments.metrics import measure, missing_ticks
from sim.experiments.protocol import trial_config
from tendril import bus, config, keys
from tendril.episodes import EpisodeError, begin
from tendril.messages import (
    BadPayload,
    EpisodeResult,
    Phase,
    SimTruth,
    TrialResult,
    TrialSpec,
    decode,
    encode,
)
from tendril.roster import BEHAVIOURS, MODULES
from tendril.zygote import die_with_parent

ROOT = Path(__file__).resolve().parents[2]
TRIAL_TIMEOUT_S = 900
"""A trial's episode is given up (and reported failed) after this long."""
ASK_TIMEOUT_S = 10.0
PATIENCE_S = 60.0
"""How long a worker asks without an answer before it takes the runner for gone (a get
with no queryable to answer it, before the runner's is known, returns at once)."""
WAIT_S = 1.0
"""How long a worker waits to ask again when every trial is out."""
ARM = "trial"
"""The arm of every trial, on the worker's own router."""
CLOCK = "sim"
AGENTS = (*BEHAVIOURS, CLOCK)
"""The agents of a trial, composed; the clock last."""


def worker_name() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


class Observer:
    """The truth, the phase and the result of an arm, heard as they come; cleared for each
    trial (`clear`)."""

    def __init__(self, session: zenoh.Session, arm: str = ARM) -> None:
        self.lock = threading.Lock()
        self.clear()
        self.subscribers = [
            session.declare_subscriber(key.on(arm), zenoh.handlers.Callback(
                self._heard(key.message, take), indirect=False))
            for key, take in ((keys.SIM_TRUTH, self._truth), (keys.PHASE, self._phase),
                              (keys.EPISODE_RESULT, self._result))]

    def _heard(self, cls: type, take: Callable) -> Callable[[zenoh.Sample], None]:
        """A callback: the sample's message to `take`, under the lock (none if it is bad)."""
        def heard(sample: zenoh.Sample) -> None:
            try:
                msg = decode(cls, sample.payload.to_bytes())
            except BadPayload:
                return
            with self.lock:
                take(msg)

        return heard

    def clear(self) -> None:
        with self.lock:
            self.truth: dict[int, SimTruth] = {}
            self.reach_tick: int | None = None
            self.result: EpisodeResult | None = None
            self.ended = threading.Event()

    def _truth(self, truth: SimTruth) -> None:
        self.truth.setdefault(truth.tick, truth)

    def _phase(self, phase: Phase) -> None:
        if phase.phase == "reach" and self.reach_tick is None:
            self.reach_tick = phase.tick

    def _result(self, result: EpisodeResult) -> None:
        if self.result is None:
            self.result = result
            self.ended.set()

    def close(self) -> None:
        for s in self.subscribers:
            s.undeclare()


class Trials:
    """The worker's arm: its router, its composed agents, kept across trials.

    The simulator and the behaviours, composed, on a router of the worker's own, so that
    only specs and results cross to the runner. The first trial starts that process; each
    next one is a new episode of the same agents (`agents/<name>/episode`,
    tendril.episodes), begun with the trial's config in the trial's folder: the process, its
    imports, its session and the router live on. A process that dies, or a trial that does
    not end in TRIAL_TIMEOUT_S, fails the trial and is started afresh for the next."""

    def __init__(self, out: Path, worker: str) -> None:
        self.out, self.worker = out, worker
        self.endpoint = bus.free_endpoint()
        self.router = bus.open_router(self.endpoint)
        self.session = bus.open_session(self.endpoint, "client")
        self.observer = Observer(self.session)
        self.agents: subprocess.Popen | None = None
        self.episode = 0
        out.mkdir(parents=True, exist_ok=True)
        self.log = (out / f"agents-{worker}.log").open("a")

    def run(self, spec: TrialSpec) -> tuple[EpisodeResult | None, str]:
        """The result of `spec`'s episode (None, with why, when there is none)."""
        folder = self.out / f"{spec.index:05d}"
        folder.mkdir(parents=True, exist_ok=True)
        text = config.dump(trial_config(spec))
        (folder / "config.toml").write_text(text)
        self.observer.clear()
        try:
            if self.agents is None or self.agents.poll() is not None:
                self._start(folder)
            else:
                self.episode += 1
                begin(self.session, ARM, BEHAVIOURS, self.episode, text, str(folder))
                begin(self.session, ARM, (CLOCK,), self.episode, text, str(folder))
        except EpisodeError as e:
            self._stop()
            return None, str(e)
        if not self.observer.ended.wait(TRIAL_TIMEOUT_S):
            self._stop()
            return None, f"no result within {TRIAL_TIMEOUT_S} s"
        return self.observer.result, ""

    def _start(self, folder: Path) -> None:
        """The agents, composed, in a process of their own, the trial's episode their first."""
        self._stop()
        self.episode = 0
        self.agents = subprocess.Popen(
            [sys.executable, "-m", "tendril.compose", *(MODULES[n] for n in AGENTS), "--arm",
             ARM, "--connect", self.endpoint, "--run-dir", str(folder), "--config",
             str(folder / "config.toml"), "--log-level", "WARNING"], cwd=ROOT,
            stdout=self.log, stderr=subprocess.STDOUT,
            preexec_fn=lambda: die_with_parent(signal.SIGTERM))

    def _stop(self) -> None:
        if self.agents is not None and self.agents.poll() is None:
            self.agents.terminate()
            try:
                self.agents.wait(10)
            except subprocess.TimeoutExpired:
                self.agents.kill()
                self.agents.wait()
        self.agents = None

    def close(self) -> None:
        self._stop()
        self.observer.close()
        self.session.close()
        self.router.close()
        self.log.close()


def run_trial(trials: Trials, spec: TrialSpec, worker: str) -> TrialResult:
    """Run `spec` as one episode of the worker's agents and measure it from the arm's
    `sim/truth` (sim.experiments.metrics)."""
    started = time.monotonic()
    result, why = trials.run(spec)
    wall_s = time.monotonic() - started

    def failed(why: str) -> TrialResult:
        return TrialResult(experiment=spec.experiment, index=spec.index, worker=worker,
                           failure=why, reached=False, ticks=0, best_sensed_mm=None,
                           final_distance_mm=None, best_distance_mm=None, reach_time_s=None,
                           tip_sd_mm=None, distance_sd_mm=None, tip_speed_mm_per_s=None,
                           settling_s=None, disturbed_rms_mm=None, wall_s=wall_s)

    if result is None:
        return failed(f"the episode did not end: {why}")
    if result.failure:
        return failed(result.failure)
    observer = trials.observer
    with observer.lock:
        truth, reach_tick = dict(observer.truth), observer.reach_tick
    if gaps := missing_ticks(truth, result.ticks):
        return failed(f"the truth of {len(gaps)} ticks was not heard (first {gaps[0]}): the "
                      "measures would not be the episode's")
    cfg = trial_config(spec)
    m = measure(truth, reach_tick, result.ticks, cfg.sim.tick_s, cfg.controller.contact_mm,
                cfg.mujoco.impulse_tick if cfg.sim.physics == "mujoco" else -1)
    return TrialResult(
        experiment=spec.experiment, index=spec.index, worker=worker, failure="",
        reached=result.reached, ticks=result.ticks,
        best_sensed_mm=result.best_sensed_mm, final_distance_mm=result.final_distance_mm,
        best_distance_mm=m.best_distance_mm, reach_time_s=m.reach_time_s, tip_sd_mm=m.tip_sd_mm,
        distance_sd_mm=m.distance_sd_mm, tip_speed_mm_per_s=m.tip_speed_mm_per_s,
        settling_s=m.settling_s, disturbed_rms_mm=m.disturbed_rms_mm, wall_s=wall_s)


def work(endpoint: str, experiment: str, out: Path) -> int:
    """Take trials from the runner of `experiment` until it says done: 0; 1 when the runner
    cannot be reached or stops answering. The runner starts workers on its machine; one
    started on another (`python -m sim.experiments worker --connect tcp/<runner>:<port>
    --experiment NAME`) takes trials from the same queue."""
    name = worker_name()
    try:
        session = bus.open_session(endpoint, "client")
    except bus.BusError as e:
        print(f"worker: {e}", file=sys.stderr)
        return 1
    token = session.liveliness().declare_token(
        f"{keys.prefix(experiment)}/{keys.EXPERIMENT_WORKERS}/{name}")
    results = session.declare_publisher(keys.EXPERIMENT_RESULT.on(experiment),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
    answered = time.monotonic()
    trials = Trials(out, name)
    try:
        while time.monotonic() - answered < PATIENCE_S:
            replies = list(session.get(f"{keys.EXPERIMENT_NEXT.on(experiment)}?worker={name}",
                                       timeout=ASK_TIMEOUT_S))
            if not replies:
                time.sleep(WAIT_S)
                continue
            answered = time.monotonic()
            reply = replies[0]
            if reply.ok is None:
                if reply.err.payload.to_string() == "done":
                    return 0
                time.sleep(WAIT_S)
                continue
            spec = decode(TrialSpec, reply.ok.payload.to_bytes())
            print(f"worker {name}: trial {spec.index}", flush=True)
            results.put(encode(run_trial(trials, spec, name)))
            answered = time.monotonic()
        print(f"worker {name}: no answer from the runner of {experiment} at {endpoint} for "
              f"{PATIENCE_S:.0f} s: it is gone (its experiment may be over)", file=sys.stderr)
        return 1
    finally:
        trials.close()
        token.undeclare()
        session.close()
