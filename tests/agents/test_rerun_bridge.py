"""The Rerun bridge: one real `launch.py --sim` episode, its recording read back with the
Rerun SDK's reader and compared with what went over the network, and rendered by the real
viewer, headless; a real viewer watching live; bad payloads dropped and counted."""

from __future__ import annotations

import contextlib
import ctypes.util
import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
import warnings
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pyarrow as pa
import pytest
import zenoh
from PIL import Image
from rerun.chunk import RrdReader
from rerun.experimental import ViewerClient

from agents import rerun_bridge as rb
from agents.rerun_bridge.network import CHAR_WIDTH, ROW_STEP
from tendril import config, keys, kinematics
from tendril.cli.agents import list_agents
from tendril.knowledge_store import load
from tendril.messages import AgentInfo, MotorState, Proximity, encode
from tests.conftest import ROOT, free_endpoint, wait_for

AGENTS = ("sim", "circumnutation", "bend", "resist", "knowledge", "reach", "arbiter",
          "rerun_bridge")
Rows = dict[str, list[dict[str, Any]]]
LOG_LINE = re.compile(r"\d\d:\d\d:\d\d\.\d{3} [A-Z]+ ")
"""The start of a line of an agent's log file under the launcher."""

pytestmark = pytest.mark.timeout(600)  # one real episode runs in the first test


def read(path: Path) -> Rows:
    """Entity path -> its rows: `tick`, `sim_time` (ns) and each component's value, static
    rows without either."""
    rows: Rows = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        columns = {}
        for name, column in zip(batch.schema.names, batch.columns, strict=True):
            if name == "rerun.controls.RowId":
                continue
            if pa.types.is_duration(column.type) or pa.types.is_timestamp(column.type):
                column = column.cast(pa.int64())
            columns[name] = column.to_pylist()
        for i in range(chunk.num_rows):
            rows[chunk.entity_path.lstrip("/")].append({k: v[i] for k, v in columns.items()})
    return rows


def by_tick(rows: list[dict[str, Any]], component: str) -> dict[int, list[float]]:
    return {r["tick"]: r[component] for r in rows if "tick" in r}


LOSSES = "arbiter:motor/goal@100,sim:sensor/proximity@200"
"""Messages whose first sending is left out (launch.py --drop): the simulator sends those ticks
again, and every stage what it sent for them."""


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> tuple[Path, dict, Rows]:
    """One short real episode with the bridge saving, two of its ticks sent again: (run
    folder, summary, recording)."""
    out = tmp_path_factory.mktemp("bridge") / "run"
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--listen", free_endpoint(),
                          "--out", str(out), "--set", "controller.rotations=2", "--set",
                          "arbiter.lockstep_timeout_s=0.5", "--timeout", "300", "--quiet",
                          "--drop", LOSSES], cwd=ROOT, capture_output=True, text=True,
                         timeout=360)
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads((out / "summary.json").read_text())
    return out, summary, read(out / rb.RECORDING)


def test_the_recording_holds_the_3d_scene_the_series_the_graph_and_the_logs(episode):
    _, _, rows = episode
    expected = {
        rb.TRUTH_BACKBONE, rb.TRUTH_DISCS, rb.MODEL_BACKBONE,
        rb.MODEL_DISCS, rb.TARGETS, rb.RAYS, rb.CONES, rb.TIP_TRUTH, rb.TIP_MODEL,
        rb.RANGES, rb.DISTANCE, rb.GOAL, rb.PRESENT, rb.CURVATURE, rb.BEND_ANGLE,
        rb.BEND_DIRECTION, rb.BEND_AMPLITUDE, f"{rb.PULLS}/bend", f"{rb.PULLS}/resist",
        rb.PHASE, rb.RESIST_MODE, rb.BEND_SOURCE, rb.NETWORK, f"{rb.LOGS}/episode",
        f"{rb.LOGS}/network",
    }
    assert expected <= rows.keys(), sorted(expected - rows.keys())
    assert [r["StateChange:state"] for r in rows[rb.PHASE]] == [["explore"], ["reach"], ["done"]]
    plates = next(r for r in rows[rb.TRUTH_DISCS] if "tick" in r)["LineStrips3D:strips"]
    assert len(plates) == 7  # the base plate and two per section


def test_every_log_line_after_the_bridge_came_is_a_text_log(episode):
    """Every line from the first one the bridge heard (the others log their start before
    the bridge listens, or before their new session knows of it)."""
    out, _, rows = episode
    for name in ("sim", "circumnutation", "reach", "resist"):
        written = [line.split(" ", 2)[2]  # after the time and the level
                   for line in (out / "logs" / f"{name}.log").read_text().splitlines()
                   if LOG_LINE.match(line)]
        logged = [r["TextLog:text"][0] for r in rows[f"{rb.LOGS}/{name}"]]
        assert logged == written[-len(logged):] and logged, name


def test_the_saved_recording_ends_with_its_footer(episode):
    """The bridge's way out closes the file: an RRD with its footer and manifest, which
    the SDK indexes without reading it all (`store()`)."""
    out, _, _ = episode
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        RrdReader(out / rb.RECORDING).store()
    assert not [w for w in said if "footer" in str(w.message)]


def test_every_tick_of_the_episode_is_logged_at_its_simulated_time(episode):
    _, summary, rows = episode
    ticks = list(range(summary["ticks"] + 1))  # tick 0 to the tick of the result
    every = (rb.RANGES, rb.PRESENT, rb.GOAL, rb.DISTANCE, rb.CURVATURE, rb.BEND_ANGLE)
    commands = (rb.BEND_AMPLITUDE, f"{rb.PULLS}/bend")
    for path in (*every, *commands):  # no bend answers the result's tick; the arbiter does
        logged = sorted({r["tick"] for r in rows[path] if "tick" in r})
        assert logged == (ticks if path in every else ticks[:-1]), path
    shape_ticks = ticks[::10]  # the bridge's default --shape-every
    for path in (rb.TIP_TRUTH, rb.TIP_MODEL, rb.TRUTH_BACKBONE, rb.MODEL_BACKBONE, rb.RAYS):
        assert sorted({r["tick"] for r in rows[path] if "tick" in r}) == shape_ticks, path
    tick_s = 0.02  # the simulator's default tick
    temporal = [r for r in rows[rb.RANGES] if "tick" in r]
    for r in temporal:
        assert r["sim_time"] == pytest.approx(r["tick"] * tick_s * 1e9, abs=1e3)
    assert max(r["sim_time"] for r in temporal) == pytest.approx(summary["t"] * 1e9, abs=1e3)


def test_a_tick_sent_again_is_logged_once(episode):
    """The copies of ticks 100 and 200, and of any other tick a stage sent again, are left
    out: no series has two rows at one tick, nor the phase two changes at one."""
    out, _, rows = episode
    assert "sending it again" in (out / "logs" / "sim.log").read_text()  # the case is made
    for path in (rb.RANGES, rb.PRESENT, rb.GOAL, rb.DISTANCE, rb.CURVATURE, rb.BEND_ANGLE,
                 rb.BEND_AMPLITUDE, rb.BEND_DIRECTION, f"{rb.PULLS}/bend",
                 f"{rb.PULLS}/resist", rb.PHASE, f"{rb.LOGS}/episode"):
        ticks = [r["tick"] for r in rows[path] if "tick" in r]
        assert len(ticks) == len(set(ticks)), (path, [t for t in ticks if ticks.count(t) > 1])
    copies = re.search(r"skipped (\d+) repeats \(a tick's message sent again",
                       (out / "logs" / "rerun_bridge.log").read_text())
    assert copies and int(copies[1]) > 0


def test_the_logged_values_are_the_ones_published_for_that_tick(episode):
    out, _, rows = episode
    records = load(out / "knowledge.arm0.msgpack", logging.getLogger(__name__))
    assert len(records) > 600
    ranges = by_tick(rows[rb.RANGES], "Scalars:scalars")
    present = by_tick(rows[rb.PRESENT], "Scalars:scalars")
    for record in records:
        logged = [None if math.isnan(v) else v for v in ranges[record.tick]]
        assert logged == list(record.range_mm), record.tick
        assert present[record.tick] == list(record.motor_pull_mm), record.tick


def test_the_sections_are_the_models_for_the_motors_of_each_tick(episode):
    _, _, rows = episode
    present = by_tick(rows[rb.PRESENT], "Scalars:scalars")
    curvature = by_tick(rows[rb.CURVATURE], "Scalars:scalars")
    bend = by_tick(rows[rb.BEND_ANGLE], "Scalars:scalars")
    robot = config.load(None).robot
    for tick in (0, 1, 7, max(present)):
        shape = kinematics.forward(present[tick], robot).shape
        assert curvature[tick] == pytest.approx(shape.curvature_per_mm.tolist()), tick
        assert bend[tick] == pytest.approx(np.degrees(shape.bend_rad).tolist()), tick


def test_the_graph_held_every_agent_that_ran_with_its_keys(episode):
    _, _, rows = episode
    graphs = [r for r in rows[rb.NETWORK] if r.get("GraphNodes:node_ids")]
    everyone = {f"agent:{name}" for name in AGENTS}
    full = [g for g in graphs if everyone <= set(g["GraphNodes:node_ids"])]
    assert full, [g["GraphNodes:node_ids"] for g in graphs]
    edges = {tuple(e.values()) if isinstance(e, dict) else tuple(e)
             for e in full[-1]["GraphEdges:edges"]}
    assert ("agent:arbiter", "key:motor/goal") in edges
    assert ("key:motor/goal", "agent:sim") in edges
    assert ("key:pull/bend", "agent:arbiter") in edges
    assert ("key:**", "agent:rerun_bridge") in edges
    joined = [r["TextLog:text"][0] for r in rows[f"{rb.LOGS}/network"]]
    assert all(any(line.startswith(f"{name} (") for line in joined) for name in AGENTS)


def test_no_two_labels_of_the_graph_overlap(episode):
    """Each label's box, as wide as its characters at most, clear of every other's."""
    _, _, rows = episode
    graphs = [r for r in rows[rb.NETWORK] if r.get("GraphNodes:node_ids")]
    for drawn in graphs:
        boxes = [(x, y, len(label) * CHAR_WIDTH / 2.0) for (x, y), label in
                 zip(drawn["GraphNodes:positions"], drawn["GraphNodes:labels"], strict=True)]
        for i, (x, y, half_width) in enumerate(boxes):
            for x2, y2, half_width2 in boxes[i + 1:]:
                assert (abs(x - x2) >= half_width + half_width2
                        or abs(y - y2) >= 0.8 * ROW_STEP), drawn["GraphNodes:labels"]
    assert len(graphs[-1]["GraphNodes:node_ids"]) > 2 * len(AGENTS)


def blueprint_rows(path: Path) -> Rows:
    """The blueprint's entity paths -> their rows, as `read` gives a recording's."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    rows: Rows = defaultdict(list)
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]  # components, not the indexes
        rows[chunk.entity_path.lstrip("/")] += [{n: batch.column(n)[i].as_py() for n in names}
                                                for i in range(chunk.num_rows)]
    return rows


def test_the_recording_holds_the_default_blueprint_whose_plots_show_no_legend(episode):
    """No legend covers a plot; hovering a line names it, every tendon's too."""
    out, _, rows = episode
    blueprint = blueprint_rows(out / rb.RECORDING)
    plots = [path for path, r in blueprint.items()
             if r[0].get("ViewBlueprint:class_identifier") == ["TimeSeries"]]
    assert len(plots) == 7
    for plot in plots:
        assert blueprint[f"{plot}/PlotLegend"] == [{"PlotLegend:visible": [False]}], plot
    for path in (rb.GOAL, rb.PRESENT, f"{rb.PULLS}/bend", f"{rb.PULLS}/resist"):
        (style,) = [r for r in rows[path] if "SeriesLines:names" in r]
        assert style["SeriesLines:names"] == [f"s{m // 3}r{m % 3}" for m in range(9)], path


def vulkan_missing() -> str | None:
    """Why the viewer cannot render here, or None."""
    if sys.platform != "linux":
        return None
    icds = [p for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")
            for p in Path(d).glob("*.json")]
    if ctypes.util.find_library("vulkan") is None or not icds:
        return ("no Vulkan driver for the headless viewer: install Debian's "
                "mesa-vulkan-drivers (.ci/run does)")
    return None


def free_port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


@contextlib.contextmanager
def headless_viewer(size: str = "1600x1000"
                    ) -> Iterator[tuple[ViewerClient, int, subprocess.Popen]]:
    """The real viewer, headless (no window, no display), its port and its process (the
    leader of its process group); skips the test when this machine has no Vulkan driver
    for it."""
    reason = vulkan_missing()
    if reason:
        pytest.skip(reason)
    port = free_port()
    beside = Path(sys.executable).parent / "rerun"
    viewer = subprocess.Popen([str(beside) if beside.exists() else "rerun", "--headless",
                               "--port", str(port), "--window-size", size,
                               "--hide-welcome-screen"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)

    def connected() -> ViewerClient | None:
        try:
            client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            client.get_state()
            return client
        except Exception:
            return None

    try:
        yield wait_for(connected, 30, "the headless viewer"), port, viewer
    finally:  # the `rerun` script runs the viewer binary as its child: stop them both
        with contextlib.suppress(ProcessLookupError):
            os.killpg(viewer.pid, signal.SIGCONT)
            os.killpg(viewer.pid, signal.SIGTERM)
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait()


def render(rrd: Path, png: Path, tick: int, size: str = "1600x1000") -> None:
    """Render the recording `rrd` at `tick` with the headless viewer into `png` (also how
    docs/rerun.png is made)."""
    with headless_viewer(size) as (client, _, _):
        client.open(str(rrd))
        wait_for(lambda: not client.get_state().loading, 30, "the recording to load")
        client.set_time(rb.TICK, sequence=tick, play_state="paused")
        time.sleep(3.0)  # the graph's layout settles over a few frames
        client.save_screenshot(str(png))


def test_the_recording_renders_headless_into_a_picture_of_the_arm(episode, tmp_path):
    out, summary, _ = episode
    png = tmp_path / "bridge.png"
    render(out / rb.RECORDING, png, summary["ticks"])
    pixels = np.asarray(Image.open(png).convert("RGB")).reshape(-1, 3).astype(int)
    colours, counts = np.unique(pixels, axis=0, return_counts=True)
    assert len(colours) > 1000 and counts.max() < 0.9 * len(pixels)  # not blank
    orange = np.abs(pixels - rb.TRUTH_COLOUR).max(axis=1) < 40
    assert orange.sum() > 200  # the arm, drawn in the truth's colour


def bridge_info(client) -> AgentInfo:
    return next(a for a in list_agents(client, "arm0") if a.name == "rerun_bridge")


def bridge_live(client) -> AgentInfo:
    """The bridge's info, once it answers as live."""
    return wait_for(lambda: next((a for a in list_agents(client, "arm0")
                                  if a.name == "rerun_bridge" and a.pid > 0), None),
                    20, "the bridge to be live")


@pytest.mark.alone
def test_a_bad_payload_is_dropped_and_counted_and_the_bridge_goes_on(spawn, client, tmp_path):
    bridge = spawn("agents.rerun_bridge", "--run-dir", str(tmp_path))
    bridge_live(client)
    state = MotorState(t=0.5, tick=-1, pull_mm=(1.0,) * 9, current_ma=(0.0,) * 9,
                       temperature_c=(30.0,) * 9, hw_error=(0,) * 9, torque_on=True)
    key = keys.MOTOR_STATE.on("arm0")

    def dropped() -> int:
        return bridge_info(client).dropped_payloads

    def garbage_counted() -> bool:  # sent again until the bridge's subscription is known
        client.put(keys.SENSOR_PROXIMITY.on("arm0"), b"\xc1 not msgpack")
        time.sleep(0.2)
        return dropped() > 0

    wait_for(garbage_counted, 10, "the bridge to count a payload that is not msgpack")
    first = dropped()  # garbage still on its way is counted after: on another key, though
    client.put(key, msgpack.packb({"t": 1.0, "tick": -1, "pull_mm": [1.0]}))
    client.put(key, encode(state))
    wait_for(lambda: dropped() >= first + 1, 10, "a dropped payload of 1 pull, not 9")
    assert bridge.poll() is None
    bridge.send_signal(signal.SIGTERM)
    assert bridge.wait(5) == 0
    said = bridge.stdout.read()
    assert "dropped payload #1 on motor/state: MotorState: Expected `array` of 9 values" in \
        said, said
    rows = read(tmp_path / rb.RECORDING)
    logged = [r for r in rows[rb.PRESENT] if "sim_time" in r]
    assert [r["Scalars:scalars"] for r in logged] == [[1.0] * 9]
    assert logged[0]["sim_time"] == 500_000_000 and "tick" not in logged[0]  # realtime


@pytest.mark.alone
def test_a_bridge_that_falls_behind_lets_the_oldest_go_counts_it_and_goes_on(
        spawn, client, tmp_path):
    """More messages in one round than may wait (`--queue 50`): the newest are logged."""
    bridge = spawn("agents.rerun_bridge", "--run-dir", str(tmp_path), "--queue", "50")
    bridge_live(client)
    key = keys.MOTOR_STATE.on("arm0")

    def state(n: int) -> bytes:
        return encode(MotorState(t=0.02 * n, tick=n, pull_mm=(float(n),) * 9,
                                 current_ma=(0.0,) * 9, temperature_c=(30.0,) * 9,
                                 hw_error=(0,) * 9, torque_on=True))

    burst = [state(n) for n in range(2000)]
    # none let go before the bridge's ring, however loaded the machine
    publisher = client.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    for payload in burst:  # far faster than the bridge's round of 0.5 s
        publisher.put(payload)
    wait_for(lambda: bridge_info(client).dropped_payloads > 0, 10,
             "the bridge to count what it let go")
    assert bridge.poll() is None
    bridge.send_signal(signal.SIGTERM)
    assert bridge.wait(10) == 0
    ticks = [r["tick"] for r in read(tmp_path / rb.RECORDING)[rb.PRESENT] if "tick" in r]
    assert 0 < len(ticks) < len(burst) and ticks[-1] == len(burst) - 1  # the newest kept


@pytest.mark.parametrize("stop", [signal.SIGKILL, signal.SIGSTOP], ids=["quits", "hangs"])
def test_a_viewer_that_goes_away_leaves_the_recording_whole(stop, spawn, client, tmp_path):
    """The viewer dies, or stops reading: the bridge goes on, and exits in time with every
    message in the saved recording, which has its footer when the viewer died."""
    with headless_viewer("800x600") as (viewer, viewer_port, process):
        bridge = spawn("agents.rerun_bridge", "--run-dir", str(tmp_path), "--rerun", "connect",
                       "--rerun-url", f"rerun+http://127.0.0.1:{viewer_port}/proxy")
        bridge_live(client)

        def sent(tick: int) -> bytes:
            return encode(Proximity(t=0.02 * tick, tick=tick, range_mm=(120.0, None, 80.0),
                                    status=(0, 2, 0)))

        def tick_shown() -> int | None:
            client.put(keys.SENSOR_PROXIMITY.on("arm0"), sent(7))
            return next((t.end for r in viewer.get_state().recordings for t in r.timelines
                         if t.name == rb.TICK), None)

        wait_for(tick_shown, 20, "the viewer to show tick 7")
        os.killpg(process.pid, stop)
        for tick in range(8, 2000):
            client.put(keys.SENSOR_PROXIMITY.on("arm0"), sent(tick))
        time.sleep(1.5)  # three of the bridge's rounds
        assert bridge.poll() is None
        bridge.send_signal(signal.SIGTERM)
        assert bridge.wait(10) == 0
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        ticks = {r["tick"] for r in read(tmp_path / rb.RECORDING)[rb.RANGES] if "tick" in r}
    assert set(range(8, 2000)) <= ticks
    if stop == signal.SIGKILL:
        assert not [w for w in said if "footer" in str(w.message)]


@pytest.mark.parametrize("output", ["connect", "serve"])
def test_a_viewer_watches_live(output, spawn, client, tmp_path):
    """`connect`: the bridge sends to a running viewer; `serve`: a viewer (or the web
    viewer, whose page is served too) connects to the bridge."""
    with headless_viewer("800x600") as (viewer, viewer_port, _):
        grpc_port, web_port = free_port(), free_port()
        url = f"rerun+http://127.0.0.1:{viewer_port if output == 'connect' else grpc_port}/proxy"
        spawn("agents.rerun_bridge", "--run-dir", str(tmp_path), "--rerun", output,
              "--rerun-url", url, "--web-port", str(web_port))
        bridge_live(client)
        if output == "serve":
            page = urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5).read()
            assert b"<html" in page.lower()
            viewer.open(url)

        def ticks_shown() -> int | None:
            client.put(keys.SENSOR_PROXIMITY.on("arm0"), encode(Proximity(
                t=0.02 * 7, tick=7, range_mm=(120.0, None, 80.0), status=(0, 2, 0))))
            return next((t.end for r in viewer.get_state().recordings for t in r.timelines
                         if t.name == rb.TICK), None)

        assert wait_for(ticks_shown, 20, f"the viewer to show tick 7 ({output})") == 7
