"""The dry run of the real stack, `python launch.py --hardware --emulate`: the real drivers
(drivers.dynamixel, drivers.proximity) against the digital twin's emulated servos and
sensors (sim/twin.py), real router, every agent a process."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tendril import config
from tests.conftest import ROOT, free_endpoint

pytestmark = [pytest.mark.timeout(600), pytest.mark.alone]  # on the wall clock

EPISODE_S = 300
"""Generous: the episode takes about 25 s (2 rotations of 100 steps of 60 ms, then the
reaching at the sensors' ~30 Hz) on an idle 2-core machine."""
ROTATIONS = ("--set", "controller.rotations=2")
"""Two rotations, not the paper's 6: the default target is in view in the first, and the
test, which has the machine to itself, holds the other tests for 25 s less."""
@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    """One whole episode on the twin; (completed process, run folder, wall s)."""
    out = tmp_path_factory.mktemp("emulate") / "run"
    started = time.monotonic()
    run = subprocess.run([sys.executable, "launch.py", "--hardware", "--emulate", "--listen",
                          free_endpoint(), "--out", str(out), "--timeout", str(EPISODE_S),
                          "--quiet", *ROTATIONS], cwd=ROOT, capture_output=True, text=True,
                         timeout=EPISODE_S + 60)
    return run, out, time.monotonic() - started


def log(out: Path, agent: str) -> str:
    return (out / "logs" / f"{agent}.log").read_text()


def test_a_dry_run_calibrates_and_runs_the_real_drivers_through_a_whole_episode(dry_run):
    run, out, wall_s = dry_run
    assert run.returncode == 0, run.stdout + run.stderr
    assert "tendril: calibrating the emulated servos" in run.stdout
    assert any(line.startswith("tendril: episode done") for line in run.stdout.splitlines())
    cfg = config.load(out / "config.toml")
    assert cfg.motors.port == str((out / "dynamixel.tty").resolve())
    assert cfg.motors.calibration_file == str((out / "servos.toml").resolve())
    assert "[servo.9]" in (out / "servos.toml").read_text()
    assert "calibrated servos [1, 2, 3, 4, 5, 6, 7, 8, 9]" in log(out, "calibrate")
    assert f"on {cfg.motors.port} at 57600 baud" in log(out, "dynamixel")
    assert "3 sensors ranging" in log(out, "proximity")
    assert "exploration done after" in log(out, "circumnutation")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ticks"] == 0 and "realtime in" in run.stdout  # on events, as on the arm
    assert summary["best_sensed_mm"] is not None
    assert summary["final_distance_mm"] is not None  # the twin's sim/truth
    assert summary["reached"] is (summary["final_distance_mm"] <= cfg.controller.contact_mm)
    print(f"dry run: {wall_s:.0f} s, final distance {summary['final_distance_mm']:.1f} mm")


def test_a_dry_run_reaches_the_default_target(dry_run):
    """As `--sim` does: within contact of the target, by the twin's truth."""
    run, out, _ = dry_run
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reached"] is True, summary
    assert summary["final_distance_mm"] <= config.load(out / "config.toml").controller.contact_mm
    assert "the least bend touching it" in log(out, "reach")


def test_emulate_without_hardware_is_refused():
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--emulate"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert "--emulate is a dry run of the hardware configuration: use it with --hardware" \
        in run.stderr


def test_a_dry_run_rehearses_another_baud_rate_and_a_multiplexer(launch, tmp_path):
    """The servos at 1 Mbps and the sensors all at 0x29 behind a TCA9548A: both drivers
    come up on the twin's devices as configured."""
    run = launch("--hardware", "--emulate", "--listen", free_endpoint(), "--out",
                 str(tmp_path / "run"), "--quiet", "--only", "twin,dynamixel,proximity",
                 "--set", "motors.baudrate=1000000", "--set", "sensors.mux_address=0x70",
                 "--set", "sensors.mux_channels=[0, 1, 2]",
                 "--set", "sensors.i2c_addresses=[0x29, 0x29, 0x29]")
    run.wait_line("tendril: all 3 agents live", timeout_s=60)
    run.stop()
    dynamixel = log(tmp_path / "run", "dynamixel")
    assert "at 1000000 baud" in dynamixel, dynamixel
    proximity = log(tmp_path / "run", "proximity")
    assert "3 sensors ranging" in proximity and "0x70" in proximity, proximity
