"""The web viewer the bridge serves (`--rerun serve`), opened from the URL it prints in a
real headless Chromium: the viewer's gRPC read of the live recording is answered (no CORS
refusal) and streams what the arm publishes, as Chromium's network log shows it (the
DevTools protocol, over a pipe); the servers listen on the loopback unless asked to serve
other machines."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import select
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from agents.rerun_bridge.viewer import LOOPBACK, claim
from tendril import bus, keys
from tendril.messages import Proximity, encode
from tests.conftest import free_endpoint, running, wait_for

CHROMIUM = next(filter(None, map(shutil.which, ("chromium", "chromium-browser",
                                                "google-chrome"))), None)
pytestmark = [
    pytest.mark.timeout(240),
    pytest.mark.skipif(CHROMIUM is None, reason="no Chromium for the web viewer test: install "
                       "Debian's chromium (.ci/run does)"),
]
READ_MESSAGES = "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages"
"""The gRPC-web call by which the web viewer reads the bridge's recording."""
LOAD_S = 120.0
"""How long the page may take to load, start its Wasm and stream the recording: a loaded
2-core machine, with a software renderer."""


class Chromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (its fds 3 and 4)."""

    def __init__(self, profile: Path) -> None:
        commands, self._to_chromium = os.pipe()
        self._from_chromium, replies = os.pipe()

        def pipe_fds() -> None:
            os.dup2(commands, 3)
            os.dup2(replies, 4)

        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--remote-debugging-pipe",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run",
             f"--user-data-dir={profile}", "about:blank"],
            preexec_fn=pipe_fds, pass_fds=(3, 4), stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        os.close(commands)
        os.close(replies)
        self._sent = 0
        self._buffer = b""
        self.session = ""

    def send(self, method: str, params: dict[str, Any] | None = None) -> int:
        """Send a command (to the page's session once attached); its id."""
        self._sent += 1
        message = {"id": self._sent, "method": method, "params": params or {}}
        if self.session:
            message["sessionId"] = self.session
        os.write(self._to_chromium, json.dumps(message).encode() + b"\0")
        return self._sent

    def receive(self, deadline: float) -> dict[str, Any] | None:
        """The next reply or event, or None at `deadline` (time.monotonic) or its exit."""
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_chromium], [], [], left)[0]:
                return None
            chunk = os.read(self._from_chromium, 1 << 20)
            if not chunk:
                return None
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def call(self, method: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """Send a command and wait for its result (events meanwhile are let go)."""
        sent, deadline = self.send(method, params), time.monotonic() + 30.0
        while (message := self.receive(deadline)) is not None:
            if message.get("id") == sent:
                return message["result"]
        pytest.fail(f"Chromium did not answer {method}")

    def open(self, url: str) -> None:
        """A new page with its network log on, attached, navigating to `url`."""
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget",
                                 {"targetId": target, "flatten": True})["sessionId"]
        self.call("Network.enable")
        self.send("Page.navigate", {"url": url})

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
        os.close(self._to_chromium)
        os.close(self._from_chromium)


def recording_streamed(url: str, profile: Path, needle: bytes) -> bytes:
    """Open `url` (the web viewer) in headless Chromium and return what its gRPC read of the
    recording received, once that holds `needle`; fail naming how the read failed (a CORS
    refusal, say) or that it never came."""
    chromium = Chromium(profile)
    received, status, read = b"", None, None
    try:
        chromium.open(url)
        deadline = time.monotonic() + LOAD_S
        while needle not in received:
            message = chromium.receive(deadline)
            if message is None:
                pytest.fail(f"no {needle!r} from {url} within {LOAD_S} s: read {read}, "
                            f"status {status}, {len(received)} bytes")
            event, params = message.get("method"), message.get("params", {})
            if "bufferedData" in message.get("result", {}):  # what came before streaming
                received += base64.b64decode(message["result"]["bufferedData"])
            elif (event == "Network.requestWillBeSent" and READ_MESSAGES in params["request"]["url"]
                    and params["request"]["method"] == "POST"):
                read = params["requestId"]  # its body, as it streams, in the events below
                chromium.send("Network.streamResourceContent", {"requestId": read})
            elif params.get("requestId") != read:
                continue
            elif event == "Network.responseReceived":
                status = params["response"]["status"]
            elif event == "Network.dataReceived" and params.get("data"):
                received += base64.b64decode(params["data"])
            elif event == "Network.loadingFailed":
                pytest.fail(f"the viewer's read of the recording failed: {params}")
        assert status == 200
        return received
    finally:
        chromium.close()


def listening(port: int) -> set[str]:
    """The IPv4 addresses a TCP socket listens on at `port` (Linux's /proc/net/tcp)."""
    addresses = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, at = local.split(":")
        if state == "0A" and int(at, 16) == port:  # TCP_LISTEN
            addresses.add(socket.inet_ntoa(bytes.fromhex(address)[::-1]))
    return addresses


@contextlib.contextmanager
def readings(endpoint: str) -> Iterator[None]:
    """Proximity readings of arm0 published on the router at `endpoint`, tick after tick,
    while the context lasts: the live recording's `sensors/range_mm`."""
    session = bus.open_session(endpoint, "client", block_puts=True)

    def publish(stop: threading.Event) -> None:
        for tick in range(1_000_000):
            session.put(keys.SENSOR_PROXIMITY.on("arm0"), encode(Proximity(
                t=0.02 * tick, tick=tick, range_mm=(120.0, None, 80.0), status=(0, 2, 0))))
            if stop.wait(0.05):
                return

    try:
        with running(publish):
            yield
    finally:
        session.close()


def free_port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


def printed_url(lines: list[str]) -> str | None:
    """The web viewer's URL of the bridge's line that says it."""
    return next((m[1] for line in lines if (m := re.search(r"web viewer: (\S+)", line))), None)


def test_the_printed_url_opens_the_live_recording_served_on_the_loopback(launch, tmp_path):
    """By default: `launch.py --rerun serve`; its page and its gRPC server on 127.0.0.1."""
    endpoint, grpc, web = free_endpoint(), free_port(), free_port()
    launcher = launch("--sim", "--only", "rerun_bridge", "--episodes", "0", "--listen",
                      endpoint, "--out", str(tmp_path / "run"), "--rerun", "serve",
                      "--rerun-url", f"rerun+http://127.0.0.1:{grpc}/proxy",
                      "--rerun-web-port", str(web))
    launcher.wait_line("rerun_bridge live", 60)
    url = printed_url(launcher.lines)
    with readings(endpoint):
        streamed = recording_streamed(url, tmp_path / "chromium", b"sensors/range_mm")
    assert b"tendril" in streamed  # the recording's application id
    assert url == (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}"
                   "%2Fproxy"), launcher.output()
    assert listening(grpc) == listening(web) == {"127.0.0.1"}


def test_one_served_viewer_shows_every_episode_of_a_run(launch, tmp_path):
    """`--episodes` with `--rerun serve`: the web viewer stays up from episode to episode
    (the second says it is the same), and the browser that opens it once is sent each
    episode's recording, a recording of its own (named by its episode's folder)."""
    grpc, web = free_port(), free_port()
    launcher = launch("--sim", "--episodes", "0", "--compose", "all", "--listen",
                      free_endpoint(), "--out", str(tmp_path / "run"), "--rerun", "serve",
                      "--rerun-url", f"rerun+http://127.0.0.1:{grpc}/proxy",
                      "--rerun-web-port", str(web), "--set", "controller.rotations=1")
    launcher.wait_line("the same as the episode before's", 120)
    url = printed_url(launcher.lines)
    streamed = recording_streamed(url, tmp_path / "chromium", b"episode-001")
    assert b"episode-000" in streamed  # the first episode's recording, too
    assert "Address already in use" not in launcher.output()


def test_serving_other_machines_names_this_host_in_both_urls(spawn, router, tmp_path):
    """`--rerun-url rerun+http://0.0.0.0:<port>/proxy`: every interface, the URLs named by
    the host name, whose page origin the gRPC server allows."""
    host = socket.gethostname()
    try:
        socket.gethostbyname(host)
    except OSError:
        pytest.skip(f"this machine's host name {host!r} does not resolve here")
    grpc, web = free_port(), free_port()
    bridge = spawn("agents.rerun_bridge", "--run-dir", str(tmp_path / "run"), "--rerun",
                   "serve", "--rerun-url", f"rerun+http://0.0.0.0:{grpc}/proxy",
                   "--web-port", str(web))
    lines: list[str] = []

    def collect() -> None:
        for line in bridge.stdout:
            lines.append(line)

    threading.Thread(target=collect, daemon=True).start()
    url = wait_for(lambda: printed_url(lines), 60, "the bridge to print the web viewer's URL")
    with readings(router):
        recording_streamed(url, tmp_path / "chromium", b"sensors/range_mm")
    assert url == (f"http://{host}:{web}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{grpc}%2Fproxy")
    assert listening(grpc) == listening(web) == {"0.0.0.0"}


def test_a_port_a_browser_just_left_is_free_one_in_use_is_not():
    """After a served session a browser watched, the ports' last connections sit in
    TIME-WAIT for a minute: the viewer takes them, as its servers can (it said "Address
    already in use; saving only" for 60 s, the second episode of --episodes too). A port
    a server listens on is refused."""
    with socket.socket() as server:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((LOOPBACK, 0))
        server.listen()
        port = server.getsockname()[1]
        with pytest.raises(OSError):
            claim(LOOPBACK, port)
        browser = socket.create_connection((LOOPBACK, port))
        served, _ = server.accept()
        served.close()  # the server's side closes first: its port goes to TIME-WAIT
        browser.recv(1)
        browser.close()
    assert time_wait(port), "the server's side of the port is not in TIME-WAIT"
    claim(LOOPBACK, port)


def time_wait(port: int) -> bool:
    """Whether a TCP socket on local `port` is in TIME-WAIT (state 06 of /proc/net/tcp)."""
    rows = [line.split() for line in Path("/proc/net/tcp").read_text().splitlines()[1:]]
    return any(int(row[1].split(":")[1], 16) == port and row[3] == "06" for row in rows)
