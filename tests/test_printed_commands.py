"""Every command docs/hardware.md prints runs as printed (issue 30): pasted into a shell
at the repository's root, each is taken as it stands and does what the page says, here
against the digital twin's emulated servos and sensors (`launch.py --hardware --emulate
--only twin,dynamixel,proximity`), or, where the page means the bench with no device
here, it stops with the error that names the device and what to check.

Two things a reader fills in are filled in: the placeholders (<host>, <out>, arm.toml),
and, for a command that relies on the default router endpoint, the twin's (a test
cannot own port 7447). A benchmark of many minutes runs with `--runs 0`: its start, its
hogs and its report, without the episodes the dry run's tests run. The system's own
commands (`sudo`, `ls`, `i2cdetect`, `tee`) are the system's. The commands the drivers'
errors print are run as printed by the drivers' tests (tests/drivers: the calibration,
the doctor, the estop's clear)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tendril import bus
from tests.conftest import ROOT, free_endpoint, typed, wait_for

pytestmark = pytest.mark.timeout(300)

PAGE = ROOT / "docs" / "hardware.md"
LIVE_S = 120.0
"""The twin and its drivers live, on a loaded machine."""
PROGRAMS = ("python ", "tendril ")


def printed_commands(text: str) -> set[str]:
    """The project's commands a page prints: each line of a code block, and each inline
    code span, that starts with `python ` or `tendril `, without its comment."""
    found = set()
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, re.S)
    for line in (line for block in blocks for line in block.splitlines()):
        command = re.split(r"\s#", line)[0].strip()
        if command.startswith(PROGRAMS):
            found.add(command)
    outside = re.sub(r"```.*?```", "", text, flags=re.S)
    found |= {span for span in re.findall(r"`([^`]+)`", outside.replace("\n", " "))
              if span.startswith(PROGRAMS)}
    return found


def run(command: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(typed(command), cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout_s)


def usage_error(done: subprocess.CompletedProcess) -> bool:
    return done.returncode == 2 or "usage:" in done.stderr or "Traceback" in done.stderr


class Bench:
    """The twin with the real drivers, from the launcher: its router, run folder, output."""

    def __init__(self, tmp: Path) -> None:
        self.endpoint = free_endpoint()
        self.out = tmp / "bench"
        self.proc = subprocess.Popen(
            [sys.executable, "launch.py", "--hardware", "--emulate", "--only",
             "twin,dynamixel,proximity", "--listen", self.endpoint, "--out", str(self.out),
             "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        wait_for(self.live, LIVE_S, "the twin and its drivers live")

    def live(self) -> bool:
        if self.proc.poll() is not None:
            pytest.fail("the bench stopped: " + "".join(self.lines) + self.proc.stdout.read())
        line = self.proc.stdout.readline()
        self.lines.append(line)
        return line.startswith("tendril: all 3 agents live")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        self.proc.communicate(timeout=60)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    bench = Bench(tmp_path_factory.mktemp("printed"))
    yield bench
    bench.stop()


def missing_port(done: subprocess.CompletedProcess) -> None:
    """Stopped, naming the default servo port, which this machine does not have, and the
    doctor that finds it."""
    out = done.stdout + done.stderr
    assert done.returncode == 1 and not usage_error(done), out
    assert "cannot open the servo port /dev/ttyUSB0" in out, out


ON_THE_BENCH = {
    # no device here: each stops naming it, with what to check
    "python -m drivers.doctor": lambda b: doctor_without_servos(run("python -m drivers.doctor")),
    "python -m drivers.dynamixel --calibrate": lambda b: calibrate_without_servos(
        run("python -m drivers.dynamixel --calibrate")),
    "python launch.py --hardware": lambda b: missing_port(
        run(f"python launch.py --hardware --listen {free_endpoint()} --out {b.out}-hw --quiet")),
    "python -m drivers.dynamixel --connect tcp/<host>:7447": lambda b: driver_elsewhere(b),
    "python -m drivers.proximity --readdress": lambda b: readdress_without_bus(
        run("python -m drivers.proximity --readdress")),
    # the twin's
    "python -m drivers.dynamixel --calibrate --config <out>/config.toml": lambda b:
        calibrated_by_the_launcher(b),
    "python -m tendril echo motor/state": lambda b: echoed(b),
    "tendril estop": lambda b: heard_by_the_driver(run(f"tendril estop --connect {b.endpoint}")),
    'tendril estop "why"': lambda b: heard_by_the_driver(
        run(f'tendril estop "why" --connect {b.endpoint}')),
    "tendril estop --clear": lambda b: heard_by_the_driver(
        run(f"tendril estop --clear --connect {b.endpoint}")),
    "python launch.py --hardware --emulate": lambda b: brought_up(
        f"python launch.py --hardware --emulate --listen {free_endpoint()} --out {b.out}-dry"),
    "python launch.py --hardware --emulate --config arm.toml": lambda b: brought_up(
        f"python launch.py --hardware --emulate --config {arm_toml(b)} --listen "
        f"{free_endpoint()} --out {b.out}-arm"),
    "python -m benchmarks.bench_servo_bus": lambda b: benchmarked(
        run("python -m benchmarks.bench_servo_bus", timeout_s=240)),
    "python -m benchmarks.twin_reach": lambda b: reported(
        run("python -m benchmarks.twin_reach --runs 0")),
}


def doctor_without_servos(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 1 and not usage_error(done), done.stdout + done.stderr
    assert "cannot open the servo port /dev/ttyUSB0" in done.stdout
    assert "serial ports here:" in done.stdout


def calibrate_without_servos(done: subprocess.CompletedProcess) -> None:
    missing_port(done)
    assert "`python -m drivers.doctor` lists the serial ports" in done.stdout + done.stderr


def driver_elsewhere(b: Bench) -> None:
    """The driver alone, on a machine with no servos, joined to a launcher's router (one
    whose arm has no servo driver yet: the bench's has its own)."""
    endpoint = free_endpoint()
    router = bus.open_router(endpoint)
    try:
        calibrate_without_servos(
            run(f"python -m drivers.dynamixel --connect {endpoint} --run-dir {b.out}-driver"))
    finally:
        router.close()


def readdress_without_bus(done: subprocess.CompletedProcess) -> None:
    out = done.stdout + done.stderr
    assert done.returncode == 1 and not usage_error(done), out
    assert "I2C bus 1 (/dev/i2c-1) does not exist" in out, out


def calibrated_by_the_launcher(b: Bench) -> None:
    """The dry run runs the calibration step as the page prints it."""
    command = f"python -m drivers.dynamixel --calibrate --config {b.out.resolve()}/config.toml"
    assert f"tendril: calibrating the emulated servos: {command}\n" in b.lines
    assert "calibrated servos [1, 2, 3, 4, 5, 6, 7, 8, 9]" in \
        (b.out / "logs" / "calibrate.log").read_text()


def echoed(b: Bench) -> None:
    done = run(f"python -m tendril echo motor/state --connect {b.endpoint} --count 3")
    assert done.returncode == 0, done.stdout + done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(lines) == 3 and all(m["key"] == "motor/state" and len(m["pull_mm"]) == 9
                                   for m in lines), lines


def heard_by_the_driver(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 0, done.stdout + done.stderr
    assert "heard by dynamixel" in done.stdout, done.stdout


def arm_toml(b: Bench) -> Path:
    """An arm's own config, as a lab writes one: its servos at another baud rate."""
    path = b.out.parent / "arm.toml"
    path.write_text("[motors]\nbaudrate = 1000000\n")
    return path


def brought_up(command: str) -> None:
    """A whole dry run, started as printed: every agent live, then stopped with Ctrl-C."""
    proc = subprocess.Popen(typed(command + " --quiet"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []

    def live() -> bool:
        line = proc.stdout.readline()
        lines.append(line)
        return line.startswith("tendril: all ") or proc.poll() is not None

    try:
        wait_for(live, LIVE_S, f"every agent of `{command}` live")
        assert proc.poll() is None, "".join(lines)
    finally:
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    assert "calibrated the emulated servos" in "".join(lines), "".join(lines) + rest


def benchmarked(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 0, done.stdout + done.stderr
    assert "57600" in done.stdout and "1000000" in done.stdout, done.stdout


def reported(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 hog(s) busy beside the runs" in done.stdout, done.stdout


def test_the_page_prints_no_command_this_test_does_not_run():
    assert printed_commands(PAGE.read_text()) == set(ON_THE_BENCH)


@pytest.mark.parametrize("command", sorted(ON_THE_BENCH))
def test_each_command_of_the_page_runs_as_printed(bench, command):
    ON_THE_BENCH[command](bench)
