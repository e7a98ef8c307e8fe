"""Benchmark of the Rerun bridge (agents/rerun_bridge/; docs/rerun.md, Never in the way of the
control loop): the rate its logging sustains in process, and a short episode's wall time
with the bridge against without it (it may cost at most 10%).

A report, not a test: it always exits 0 (other load on the machine shows in the figures)."""

from __future__ import annotations

import argparse
import json
import math
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

from agents.rerun_bridge import Recorder
from tendril import config, keys, kinematics
from tendril.messages import (
    BendCmd,
    Clock,
    Message,
    MotorGoal,
    MotorState,
    Proximity,
    Pull,
    SimTruth,
    Target,
    encode,
)

ROOT = Path(__file__).resolve().parent.parent
TICKS_PER_SEND = 150
"""Ticks the loop runs in the bridge's FLUSH_S, at about 300 ticks a second."""
MAX_SLOWDOWN = 1.10

Tick = list[tuple[keys.Key, str, Message]]


def lockstep_ticks(cfg: config.Config, count: int) -> list[Tick]:
    """`count` ticks of what the network carries in lockstep while the arm circles."""
    robot, target = cfg.robot, Target(center_mm=(120.0, 60.0, 230.0), radius_mm=50.0)
    beta = np.asarray(robot.route_angle_rad)
    ticks = []
    for n in range(count):
        t, phi = n * cfg.sim.tick_s, 2.0 * math.pi * n / 300.0
        share = np.clip(np.cos(phi - beta), 0.0, None)
        pull = np.concatenate([share * 4.0 * (j + 1) for j in range(robot.sections)])
        arm = kinematics.forward(pull, robot, cfg.sensors)
        ranges = (150.0 + 20.0 * math.sin(phi), None, 300.0 + n % 7)
        ticks.append([
            (keys.MOTOR_STATE, "motor/state", MotorState(
                t=t, tick=n, pull_mm=pull, current_ma=(80.0,) * 9, temperature_c=(31.0,) * 9,
                hw_error=(0,) * 9, torque_on=True)),
            (keys.SENSOR_PROXIMITY, "sensor/proximity", Proximity(
                t=t, tick=n, range_mm=ranges, status=(0, 2, 0))),
            (keys.SIM_TRUTH, "sim/truth", SimTruth(
                t=t, tick=n, backbone_mm=arm.backbone_mm, tip_mm=arm.tip_mm,
                targets=(target,), distance_mm=80.0, contact=False, slack=(False,) * 9,
                clamped=(False,) * 3)),
            (keys.CLOCK, "clock", Clock(t=t, tick=n)),
            (keys.BEND_CMD, "bend/cmd", BendCmd(t=t, tick=n, direction_rad=phi,
                                                amplitude_mm=4.0, source="circumnutation")),
            (keys.PULL_ANY, "pull/bend", Pull(t=t, tick=n, pull_mm=pull)),
            (keys.PULL_ANY, "pull/resist", Pull(t=t, tick=n, pull_mm=0.1 * pull)),
            (keys.MOTOR_GOAL, "motor/goal", MotorGoal(t=t, tick=n, pull_mm=pull)),
        ])
    return ticks


def feed(ticks: list[Tick], cfg: config.Config, folder: Path, from_bytes: bool
         ) -> tuple[float, Recorder]:
    """Seconds the bridge's logging takes for `ticks` (saving to `folder`), and its recorder."""
    rec = rr.RecordingStream("tendril-bench")
    rec.save(str(folder / f"bench-{from_bytes}.rrd"))
    recorder = Recorder(rec, cfg, shape_every=10)
    wire = [[(rel, encode(msg)) for _, rel, msg in tick] for tick in ticks]
    start = time.perf_counter()
    for n in range(len(ticks)):
        if from_bytes:
            for rel, payload in wire[n]:
                recorder.accept(rel, payload)
        else:
            for key, rel, msg in ticks[n]:
                recorder.handle(key, rel, msg)
        if n % TICKS_PER_SEND == TICKS_PER_SEND - 1:
            recorder.send()
    recorder.close()
    elapsed = time.perf_counter() - start
    rec.flush()
    return elapsed, recorder


def in_process(count: int) -> None:
    """How many messages, and Rerun calls, the bridge's logging sustains, fed a lockstep
    tick's messages (motor/state, sensor/proximity, sim/truth, clock, bend/cmd, pull/bend,
    pull/resist, motor/goal) tick after tick and sending what it gathered every
    TICKS_PER_SEND, saving to a file as it does by default: decoded, then from the payload
    bytes (key lookup, decoding, and the sampling of sim/truth at the 3D rate included),
    the bridge's whole work per message."""
    cfg = config.load(None)
    ticks = lockstep_ticks(cfg, count)
    messages = sum(len(t) for t in ticks)
    print(f"In process: {count} lockstep ticks, {messages} messages "
          f"({messages // count} a tick), saved to a file")
    with tempfile.TemporaryDirectory() as folder:
        for from_bytes, what in ((False, "decoded messages"), (True, "payload bytes")):
            seconds, recorder = feed(ticks, cfg, Path(folder), from_bytes)
            print(f"  from {what:<16} {messages / seconds:>9,.0f} messages/s  "
                  f"{recorder.calls / seconds:>8,.0f} Rerun calls/s  "
                  f"{count / seconds:>7,.0f} ticks/s  ({seconds * 1e6 / count:.0f} us a tick)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def episode_wall_s(with_bridge: bool, folder: Path, index: int) -> float | None:
    """The wall_s of one short lockstep episode, with or without the bridge; None (and the
    launcher's last line) if it failed."""
    out = folder / f"{'with' if with_bridge else 'without'}-{index}"
    args = [sys.executable, "launch.py", "--sim", "--set", "controller.rotations=2",
            "--listen", f"tcp/127.0.0.1:{free_port()}", "--out", str(out), "--quiet",
            "--timeout", "60", *([] if with_bridge else ["--without", "rerun_bridge"])]
    run = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    if run.returncode != 0:
        print(f"  a run {'with' if with_bridge else 'without'} the bridge failed: "
              f"{(run.stdout + run.stderr).strip().splitlines()[-1]}")
        return None
    return json.loads((out / "summary.json").read_text())["wall_s"]


def closed_loop(runs: int) -> None:
    """`launch.py --sim --set controller.rotations=2` with the bridge and without it
    (`--without rerun_bridge`), alternately, `runs` times with it: the medians of the
    episode's wall_s side by side, and the ratio (at most MAX_SLOWDOWN), the median, over
    the runs with the bridge, of each one's wall_s against the mean of the two runs without
    it either side."""
    print(f"Closed loop: launch.py --sim --set controller.rotations=2, {runs} runs with the "
          f"bridge between {runs + 1} without")
    walls: dict[bool, list[float | None]] = {True: [], False: []}
    with tempfile.TemporaryDirectory() as folder:
        for i in range(runs + 1):
            walls[False].append(episode_wall_s(False, Path(folder), i))
            if i < runs:
                walls[True].append(episode_wall_s(True, Path(folder), i))
    # each run with the bridge against the two without it either side: the machine's load
    # drifts over minutes, and this cancels it
    pairs = [w / ((a + b) / 2) for w, a, b in zip(walls[True], walls[False], walls[False][1:],
                                                  strict=False) if w and a and b]
    if not pairs:
        print("  no comparison: runs failed")
        return
    medians = {}
    print(f"  {'':<16}{'median wall_s':>14}  runs")
    for name, b in (("without bridge", False), ("with bridge", True)):
        done = [w for w in walls[b] if w is not None]
        medians[b] = statistics.median(done)
        print(f"  {name:<16}{medians[b]:>14.2f}  " + " ".join(f"{w:.2f}" for w in done))
    ratio = statistics.median(pairs)
    low, _, high = statistics.quantiles(pairs, n=4) if len(pairs) > 1 else (ratio,) * 3
    verdict = "within" if ratio <= MAX_SLOWDOWN else "OVER"
    print(f"  ratio with/without {ratio:.3f} ({verdict} the {MAX_SLOWDOWN:.2f} allowed): the "
          f"median of {len(pairs)} runs, each against the runs either side (quartiles "
          f"{low:.3f}-{high:.3f}); of the medians {medians[True] / medians[False]:.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_rerun_bridge",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ticks", type=int, default=2000, help="in-process ticks (default: 2000)")
    p.add_argument("--runs", type=int, default=16,
                   help="closed-loop runs with the bridge (default: 16)")
    p.add_argument("--skip-loop", action="store_true", help="only the in-process figures")
    args = p.parse_args(argv)
    in_process(args.ticks)
    if not args.skip_loop:
        closed_loop(args.runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
