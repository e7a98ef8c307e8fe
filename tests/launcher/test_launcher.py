"""Launcher errors a user meets: unknown names, agents that cannot start, crash loops."""

import re
import subprocess
import sys

import pytest

from launcher import options
from tests.conftest import ROOT, free_endpoint


def run(*args, timeout=60):
    return subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_unknown_agent_names_are_listed_with_the_known_ones():
    out = run("--sim", "--only", "sim,planner")
    assert out.returncode == 1
    assert "--only: unknown agent planner" in out.stderr and "circumnutation" in out.stderr


def test_only_and_without_pick_agents():
    assert list(options.select("sim", "sim,arbiter", None, "")) == ["sim", "arbiter"]
    chosen = options.select("hardware", None, "rerun_bridge,dynamixel", "lab.wiggle")
    assert "rerun_bridge" not in chosen and "dynamixel" not in chosen
    assert chosen["wiggle"] == "lab.wiggle" and chosen["proximity"] == "drivers.proximity"


def test_an_agent_that_cannot_start_is_named_with_its_last_lines(tmp_path):
    out = run("--sim", "--only", "", "--add", "tests.fixtures.nonexistent", "--listen",
              free_endpoint(), "--out", str(tmp_path))
    assert out.returncode == 1
    assert "agent nonexistent (tests.fixtures.nonexistent) could not start" in out.stdout
    assert "No module named tests.fixtures.nonexistent" in out.stdout


def test_a_crash_loop_gives_up_after_max_restarts(tmp_path):
    out = run("--sim", "--only", "", "--add", "tests.fixtures.talker,tests.fixtures.crasher",
              "--listen", free_endpoint(), "--max-restarts", "2", "--out", str(tmp_path))
    assert out.returncode == 1, out.stdout
    assert "agent crasher died 3 times within 60 s; giving up" in out.stdout
    assert "RuntimeError: crasher" in out.stdout
    assert "started crasher (restart 2)" in out.stdout


def test_no_episode_result_within_the_timeout_is_an_error(tmp_path):
    out = run("--sim", "--only", "", "--add", "tests.fixtures.talker", "--listen",
              free_endpoint(), "--timeout", "2", "--out", str(tmp_path))
    assert out.returncode == 1
    assert "no episode result within 2 s" in out.stdout


def test_the_effective_config_is_written_and_handed_to_every_agent(tmp_path):
    out = run("--sim", "--only", "", "--add", "tests.fixtures.talker", "--listen",
              free_endpoint(), "--timeout", "1", "--seed", "9", "--set", "controller.rotations=4",
              "--set", "sim.scenario=paper_100", "--out", str(tmp_path))
    from tendril import config

    cfg = config.load(tmp_path / "config.toml")
    assert (cfg.sim.seed, cfg.controller.rotations, cfg.sim.scenario) == (9, 4, "paper_100")
    assert "no episode result" in out.stdout


def test_a_wrong_set_key_is_named(tmp_path):
    out = run("--sim", "--set", "controller.rotation=4", "--out", str(tmp_path))
    assert out.returncode == 1 and "controller.rotation" in out.stderr


def test_a_used_run_folder_is_refused_unless_overwritten(tmp_path):
    (tmp_path / "knowledge.arm0.msgpack").write_bytes(b"old")
    out = run("--sim", "--only", "", "--add", "tests.fixtures.talker", "--listen",
              free_endpoint(), "--timeout", "1", "--out", str(tmp_path))
    assert out.returncode == 1 and "holds a previous run" in out.stderr
    out = run("--sim", "--only", "", "--add", "tests.fixtures.talker", "--listen",
              free_endpoint(), "--timeout", "1", "--out", str(tmp_path), "--overwrite")
    assert "no episode result" in out.stdout
    assert not (tmp_path / "knowledge.arm0.msgpack").exists()


def test_hardware_without_its_devices_says_which_is_missing_and_what_to_check(tmp_path):
    """The first run on a bench where the servos' port or the sensors' bus is not there."""
    out = run("--hardware", "--listen", free_endpoint(), "--out", str(tmp_path), "--quiet",
              "--set", 'motors.port="/dev/ttyNOPE"', "--set", "sensors.i2c_bus=99",
              "--timeout", "60", timeout=120)
    assert out.returncode == 1, out.stdout
    servos = "agent dynamixel (drivers.dynamixel) could not start" in out.stdout
    sensors = "agent proximity (drivers.proximity) could not start" in out.stdout
    assert servos or sensors, out.stdout
    if servos:
        assert "/dev/ttyNOPE" in out.stdout and "ls /dev/ttyUSB*" in out.stdout
    if sensors:
        assert "/dev/i2c-99" in out.stdout and "ls /dev/i2c-*" in out.stdout


def test_composed_agents_run_in_one_process_and_are_restarted_together(tmp_path):
    out = run("--sim", "--only", "", "--add", "tests.fixtures.talker,tests.fixtures.crasher",
              "--compose", "talker,crasher", "--listen", free_endpoint(), "--max-restarts", "1",
              "--out", str(tmp_path))
    assert out.returncode == 1, out.stdout
    assert "started composed (talker, crasher)" in out.stdout
    assert "tendril: all 2 agents live" in out.stdout
    assert "started composed (talker, crasher) (restart 1)" in out.stdout
    assert "agent composed died 2 times within 60 s; giving up" in out.stdout
    assert "talker: talker live" in (tmp_path / "logs" / "composed.log").read_text()


def test_a_composition_the_launcher_cannot_run_is_refused_before_anything_starts(tmp_path):
    out = run("--sim", "--compose", "sim,planner", "--out", str(tmp_path / "a"))
    assert out.returncode == 1
    assert "--compose: planner not among the agents of this launcher" in out.stderr
    out = run("--sim", "--compose", "all", "--secure", "--out", str(tmp_path / "b"))
    assert out.returncode == 1 and "run without --compose in secure mode" in out.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_compose_command_refuses_what_it_cannot_host():
    for args, says in ((["agents.bend", "agents.bend"], "an agent listed twice"),
                       (["tendril.keys"], "module tendril.keys defines 0 Agent classes"),
                       (["agents.bend", "--name", "x"], "composed agents keep their own names"),
                       (["agents.nosuch"], "cannot import agent module agents.nosuch")):
        out = subprocess.run([sys.executable, "-m", "tendril.compose", *args], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and says in out.stderr, (args, out.stderr)


@pytest.mark.parametrize(("flags", "says"), [
    (("--scenario", "nope"), "no scenario 'nope': "),
    (("--placement", "9"), "default.toml: no placement 9 (placements: 0 az040-r148-z251)"),
    (("--scenario", "paper_160", "--placement", "front"),
     "paper_160.toml: no placement 'front' (placements: az000-r166-z274, az120-r400-z250"),
])
def test_a_bad_scenario_or_placement_is_refused_in_one_line_before_any_agent_starts(
        tmp_path, flags, says):
    out = run("--sim", *flags, "--listen", free_endpoint(), "--out", str(tmp_path / "run"))
    assert out.returncode == 1
    assert out.stdout == "" and out.stderr.count("\n") == 1 and says in out.stderr, out.stderr
    assert not (tmp_path / "run").exists()


def test_a_negative_episode_count_is_refused():
    out = run("--sim", "--episodes", "-1")
    assert out.returncode == 1 and "--episodes -1: give a count, or 0" in out.stderr


def test_an_agents_console_line_names_it_once_with_the_time_of_day(tmp_path):
    """Under the launcher a line is `[agent] HH:MM:SS.mmm LEVEL message`: no date (the run
    folder has it) and no second name, but in a composed process, which holds several."""
    out = run("--sim", "--only", "", "--add", "tests.fixtures.talker,tests.fixtures.listener",
              "--compose", "listener", "--listen", free_endpoint(), "--timeout", "3",
              "--out", str(tmp_path))
    lines = out.stdout.splitlines()
    assert any(re.fullmatch(r"\[  talker\] \d\d:\d\d:\d\d\.\d{3} INFO talker live on .*", line)
               for line in lines), out.stdout
    assert any(re.fullmatch(r"\[composed\] \d\d:\d\d:\d\d\.\d{3} INFO listener: listener live "
                            r"on .*", line) for line in lines), out.stdout
    assert (tmp_path / "logs" / "talker.log").read_text().startswith(
        next(line.removeprefix("[  talker] ") for line in lines if line.startswith("[  talker]")))
