"""Record a lockstep episode's network (`launch.py --record`), then play its readings back
into the behaviours (`launch.py --replay`): the same goals byte for byte, beside a CPU hog
too; changed behaviours are driven by the recorded sensors, open loop (issue 16). Real
router, every agent a process, the recording a real MCAP file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from launcher.summary import EXIT_EPISODE_FAILED
from tendril import keys, recording
from tendril.figure import folder_figure
from tendril.messages import MotorGoal, decode
from tests.conftest import ROOT, cpu_hog, free_endpoint

pytestmark = pytest.mark.timeout(600)

SHORT = ("--seed", "5", "--set", "controller.rotations=1", "--without", "rerun_bridge",
         "--quiet", "--record", "--compose", "all")
"""Short episodes, recorded; the agents composed into one process (the same episode byte for
byte as separate processes, tests/test_lockstep.py): the recording holds everything they
publish, on Zenoh as ever."""


def launch(out: Path, *args: str, code: int = 0) -> subprocess.CompletedProcess:
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--listen", free_endpoint(),
                          "--timeout", "300", "--out", str(out), *SHORT, *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=400)
    assert run.returncode == code, run.stdout + run.stderr
    return run


def per_tick(out: Path, key: keys.Key) -> dict[int, set[bytes]]:
    """The payloads of `key` in the episode's recording, per tick."""
    ticks: dict[int, set[bytes]] = {}
    for m in recording.read(out / "network.mcap", [key.expr]):
        ticks.setdefault(decode(key.message, m.payload).tick, set()).add(m.payload)
    return ticks


@pytest.fixture(scope="module")
def original(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "original"
    launch(out, "--scenario", "paper_160", "--placement", "2")
    return out


def test_the_replayed_readings_drive_the_behaviours_to_the_same_goals_beside_a_cpu_hog(
        original, tmp_path):
    """Replayed beside a hog with the recording's own config: every tick's goal is the
    recording's, byte for byte; so are the knowledge base and the summary (but its time and
    backend); the replay's own recording holds the same readings."""
    with cpu_hog():
        launch(tmp_path, "--replay", str(original / "network.mcap"))
    goals = per_tick(original, keys.MOTOR_GOAL)
    assert len(goals) > 400 and all(len(g) == 1 for g in goals.values())
    assert per_tick(tmp_path, keys.MOTOR_GOAL) == goals
    for key in (keys.SENSOR_PROXIMITY, keys.MOTOR_STATE, keys.SIM_TRUTH):
        assert per_tick(tmp_path, key) == per_tick(original, key), key.expr
    kb = "knowledge.arm0.msgpack"
    assert (tmp_path / kb).read_bytes() == (original / kb).read_bytes()
    replayed, recorded = (json.loads((o / "summary.json").read_text()) for o in
                          (tmp_path, original))
    assert (replayed.pop("backend"), recorded.pop("backend")) == ("replay", "kinematic")
    assert replayed.pop("replay") == str(original / "network.mcap")
    assert {k: v for k, v in replayed.items() if k != "wall_s"} == \
        {k: v for k, v in recorded.items() if k != "wall_s"}


def test_changed_behaviours_get_the_recorded_sensors_and_the_replay_fails_saying_where_it_left(
        original, tmp_path):
    """Without resistance (strategy off) the reaching commands other pulls: the simulator
    logs the first tick whose goal is not the recording's; the readings stay the recorded
    ones, tick by tick. The recording's truth is no result of these goals: the episode
    fails (exit 3), summary.json and the figure's title saying where the replay left it."""
    launch(tmp_path, "--replay", str(original / "network.mcap"), "--strategy", "off",
           code=EXIT_EPISODE_FAILED)
    before, after = per_tick(original, keys.MOTOR_GOAL), per_tick(tmp_path, keys.MOTOR_GOAL)
    first = min(t for t in after if after[t] != before.get(t))
    sim_log = (tmp_path / "logs" / "composed.log").read_text()
    assert f"sim: the replay diverged at tick {first}: its goal is not the recording's" in \
        sim_log
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["replay_diverged_at"] == first
    assert summary["failure"].startswith(f"replay diverged at tick {first}: "), summary
    title = folder_figure(tmp_path, "arm0")._suptitle.get_text()
    assert f"replay diverged at tick {first}" in title, title
    assert all(decode(MotorGoal, next(iter(after[t]))).pull_mm ==
               decode(MotorGoal, next(iter(before[t]))).pull_mm for t in range(first))
    recorded = per_tick(original, keys.SENSOR_PROXIMITY)
    replayed = per_tick(tmp_path, keys.SENSOR_PROXIMITY)
    assert replayed and all(replayed[t] == recorded[t] for t in replayed)


def test_rerun_reads_the_recording_as_mcap_and_converts_it(original, tmp_path):
    """An independent reader, Rerun's MCAP tools (`rerun mcap check`, `convert`): every
    channel ok, and a recording of it converted."""
    rerun = str(Path(sys.executable).parent / "rerun")
    check = subprocess.run([rerun, "mcap", "check", str(original / "network.mcap")],
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    rows = [row for row in map(str.split, check.stdout.splitlines())
            if row[:1] in (["ok"], ["warn"], ["error"])]
    assert {row[3] for row in rows} >= {"sensor/proximity", "motor/goal", "sim/truth"}
    assert {row[0] for row in rows} == {"ok"}, check.stdout
    rrd = tmp_path / "network.rrd"
    convert = subprocess.run([rerun, "mcap", "convert", str(original / "network.mcap"), "-o",
                              str(rrd)], capture_output=True, text=True, timeout=120)
    assert convert.returncode == 0 and rrd.stat().st_size > 0, convert.stderr


def test_a_replay_that_cannot_be_is_refused_before_any_agent_starts(tmp_path):
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a recording")
    for args, says in ((("--replay", str(tmp_path / "none.mcap")), "No such file"),
                       (("--replay", str(not_mcap)), "not an MCAP file (no MCAP header"),
                       (("--replay", str(not_mcap), "--episodes", "2"), "one recorded episode")):
        run = subprocess.run([sys.executable, "launch.py", "--sim", *args, "--out",
                              str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True,
                             timeout=60)
        assert run.returncode == 1 and says in run.stderr and run.stdout == "", run.stderr
    assert not (tmp_path / "run").exists()


def test_the_recording_shows_the_arm_in_3d_for_foxglove(original):
    """Beside every key's channel, `scene`: Foxglove's SceneUpdate (protobuf, its schema
    recorded) at each sim/truth, the arm's backbone, the target and the rays in it; read by
    the mcap library, and left out of what is replayed."""
    with (original / "network.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: (c, summary.schemas[c.schema_id]) for c in summary.channels.values()}
        scenes = [m.data for _, _, m in reader.iter_messages(topics=["scene"])]
    channel, schema = topics["scene"]
    assert (channel.message_encoding, schema.name, schema.encoding) == (
        "protobuf", "foxglove.SceneUpdate", "protobuf")
    assert b"google/protobuf" in schema.data or b"foxglove" in schema.data
    truths = list(recording.read(original / "network.mcap", [keys.SIM_TRUTH.expr]))
    # one a truth (a copy sent again too), and one at tick 0's motors' state if it came first
    assert len(truths) <= len(scenes) <= len(truths) + 1 and len(truths) > 400
    assert b"arm" in scenes[-1] and b"base" in scenes[-1]
    assert topics["tf"][1].name == "foxglove.FrameTransform"
    assert "scene" not in {m.key for m in recording.read(original / "network.mcap")}
