"""The Foxglove bridge (agents/foxglove_bridge.py) under a real launcher, watched by the
Foxglove WebSocket protocol's own client (@foxglove/ws-protocol from npm, run with node,
tests/fixtures/foxglove_probe.js); its recording read back by the mcap library."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

from launcher.summary import EXIT_EPISODE_FAILED
from tests.conftest import ROOT, Launch, free_endpoint

pytestmark = pytest.mark.timeout(300)

CLIENT = ("@foxglove/ws-protocol@0.8.0", "ws@8")
"""The protocol's client library and the WebSocket it runs on."""
SUBPROTOCOL = "foxglove.sdk.v1"
"""The Foxglove SDK's name for the WebSocket protocol (the library's, v1, under another)."""


@pytest.fixture(scope="module")
def probe(tmp_path_factory) -> Path:
    """The probe script beside the client library, installed by npm."""
    if not (shutil.which("node") and shutil.which("npm")):
        pytest.skip("node and npm are needed for the Foxglove protocol's client (apt: nodejs "
                    "npm; .ci/run installs them)")
    folder = tmp_path_factory.mktemp("foxglove-client")
    done = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--silent", *CLIENT],
                          cwd=folder, capture_output=True, text=True, timeout=240)
    if done.returncode != 0:
        pytest.skip(f"npm could not install {', '.join(CLIENT)}: {done.stderr.strip()[-300:]}")
    shutil.copy(ROOT / "tests" / "fixtures" / "foxglove_probe.js", folder)
    return folder / "foxglove_probe.js"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def watch(probe: Path, port: int, seconds: float, **more: object) -> list[dict]:
    """The probe's events, connected to the bridge on `port` for `seconds`."""
    ask = {"url": f"ws://127.0.0.1:{port}", "subprotocol": SUBPROTOCOL, "seconds": seconds,
           **more}
    seen = subprocess.run(["node", str(probe), json.dumps(ask)], cwd=probe.parent,
                          capture_output=True, text=True, timeout=seconds + 60)
    assert seen.returncode == 0, seen.stderr
    events = [json.loads(line) for line in seen.stdout.splitlines()]
    assert events[-1] == {"done": True} and not [e for e in events if "error" in e], events
    return events


def test_a_foxglove_client_sees_every_key_the_arm_in_3d_sets_a_parameter_and_estops(
        probe, tmp_path):
    port, out = free_port(), tmp_path / "run"
    launcher = Launch("--sim", "--listen", free_endpoint(), "--out", str(out), "--without",
                      "rerun_bridge", "--foxglove", "--foxglove-port", str(port),
                      "--set", "controller.rotations=6")
    try:
        launcher.wait_line("agents live", timeout_s=60)
        events = watch(probe, port, 6, set={"name": "controller.restore_mm", "value": 3.5},
                       estop="from a Foxglove client")
        code = launcher.wait(120)
    finally:
        launcher.stop()
    channels = {e["channel"]: e for e in events if "channel" in e}
    assert {"motor/state", "motor/goal", "sensor/proximity", "sim/truth", "bend/cmd", "phase",
            "estop", "param/set", "scene"} <= set(channels), sorted(channels)
    assert channels["scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["tf"]["schemaName"] == "foxglove.FrameTransform"
    assert channels["motor/state"] == {"channel": "motor/state", "schemaName": "MotorState",
                                       "encoding": "json", "schemaEncoding": "jsonschema"}
    messages = {e["message"]: e for e in events if "message" in e}
    assert messages["scene"]["bytes"] > 100
    assert len(messages["motor/state"]["json"]["pull_mm"]) == 9
    offered = next(e["parameters"] for e in events if e.get("id") == "all")
    assert {"name": "controller.restore_mm", "type": "float64", "value": 2.0} in offered
    output = launcher.output()
    assert "set controller.restore_mm = 3.5 (was 2.0)" in output  # the reach agent's log
    assert code == EXIT_EPISODE_FAILED, output  # the client's estop stopped the episode
    summary = json.loads((out / "summary.json").read_text())
    assert [e["reason"] for e in summary["estops"]] == ["from a Foxglove client"]
    with (out / "foxglove.mcap").open("rb") as f:  # the recording shows the arm in 3D too
        reader = make_reader(f)
        summary_section = reader.get_summary()
        topics = {c.topic: summary_section.schemas[c.schema_id]
                  for c in summary_section.channels.values()}
        scenes = sum(1 for _, channel, _ in reader.iter_messages(topics=["scene"]))
    assert topics["scene"].name == "foxglove.SceneUpdate"
    assert topics["scene"].encoding == "protobuf" and topics["scene"].data
    assert topics["sim/truth"].encoding == "jsonschema"
    assert json.loads(topics["sim/truth"].data)["title"] == "SimTruth"
    assert scenes > 10


def test_one_client_watches_every_episode_of_a_run(probe, tmp_path):
    """The server stays up from episode to episode (`--episodes 4`): a client connected
    while the run begins is sent the scene and two episodes' results while a later one runs
    (it may connect after the first result on a loaded machine; the last result may go out
    as the process ends, too late for a client)."""
    port = free_port()
    launcher = Launch("--sim", "--listen", free_endpoint(), "--out", str(tmp_path / "run"),
                      "--without", "rerun_bridge", "--foxglove", "--foxglove-port", str(port),
                      "--episodes", "4", "--set", "controller.rotations=1")
    try:
        launcher.wait_line("Foxglove: open ws://", timeout_s=60)
        events = watch(probe, port, 90, until={"topic": "episode/result", "count": 2})
        assert launcher.wait(60) == 0, launcher.output()
    finally:
        launcher.stop()
    counts = next(e["counts"] for e in events if "counts" in e)
    assert counts["episode/result"] == 2 and counts["scene"] > 20, counts
    for n in range(4):  # each episode's agent is torn down before the next begins
        with (tmp_path / "run" / f"episode-{n:03d}" / "foxglove.mcap").open("rb") as f:
            results = sum(1 for _ in make_reader(f).iter_messages(topics=["episode/result"]))
        assert results == 1, f"episode {n}'s recording holds {results} results"
