"""Where the recording goes: `<run dir>/recording.rrd`, and a viewer as `--rerun` says
(docs/rerun.md, Watching live)."""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path
from typing import Any, NamedTuple

import rerun as rr

from agents.rerun_bridge.blueprint import blueprint
from agents.rerun_bridge.entities import APP_ID, RECORDING
from tendril.files import unused
from tendril.zygote import die_with_parent

GRPC_PORT = 9876
"""The gRPC port of a `--rerun-url` without one."""
LOOPBACK = "127.0.0.1"
EVERY_INTERFACE = "0.0.0.0"
ALLOWED_HOSTS = ("localhost", LOOPBACK)
"""Hosts of the page origins Rerun's gRPC server allows without being told (re_grpc_server's
DEFAULT_CORS_PATTERNS, with rerun.io)."""


SERVED: dict[tuple[str, int, int], subprocess.Popen] = {}
"""The web viewers this process serves, by (bind, gRPC port, page port): kept across
episodes, each dying with the process."""
SERVER_START_S = 10.0
"""How long the Rerun CLI may take to listen for the recording."""


class Address(NamedTuple):
    """Where a server listens (`bind`, an IP address) and the host its URLs name."""

    bind: str
    host: str

    @property
    def local(self) -> str:
        """The address this machine reaches the server on."""
        return LOOPBACK if self.bind == EVERY_INTERFACE else self.bind


def serving_address(url_host: str | None) -> Address:
    """Where `spawn` and `serve` listen, from `--rerun-url`'s host (127.0.0.1 by default,
    this machine only): 0.0.0.0 every interface, named by this machine's host name; any
    other host its address (OSError if it has none), named as given.

    A browser's web viewer reads the gRPC server from the page's origin, which Rerun's
    server allows for localhost and 127.0.0.1 only (CORS): serving other machines, the page
    and the gRPC URL are named by the same host, whose page origin the server allows."""
    host = url_host or LOOPBACK
    if host == EVERY_INTERFACE:
        return Address(EVERY_INTERFACE, socket.gethostname())
    return Address(socket.gethostbyname(host), host)


def open_recording(args: argparse.Namespace, arm: str, log: logging.Logger
                   ) -> rr.RecordingStream:
    """The recording, saved to the run folder and shown as `--rerun` says. A viewer that
    cannot be had leaves the file alone, with an error line."""
    run_dir = Path(args.run_dir)
    rec = rr.RecordingStream(APP_ID, recording_id=f"{arm}-{run_dir.resolve().name}")
    run_dir.mkdir(parents=True, exist_ok=True)
    path = unused(run_dir / RECORDING)  # a restarted bridge keeps what its predecessor saved
    sinks: list[Any] = [rr.FileSink(str(path))]
    try:
        if args.rerun != "save":
            sinks += viewer(args, log)
    except OSError as e:  # the viewer is an extra: the file goes on without it
        log.error("no Rerun viewer (%s, %s): %s; saving only", args.rerun, args.rerun_url, e)
    rec.set_sinks(*sinks)
    rec.set_log_time_enabled(False)
    rec.send_recording_name(f"tendril {arm} {run_dir.name}")
    rec.send_blueprint(blueprint())
    log.info("recording to %s", path)
    return rec


def claim(bind: str, port: int) -> None:
    """OSError when a server could not listen on `bind`:`port`: it is in use. A port whose
    last connection is in TIME-WAIT (for a minute after a browser watched) is free, as it
    is for the servers, which bind with SO_REUSEADDR."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind((bind, port))
        probe.listen()


def viewer(args: argparse.Namespace, log: logging.Logger) -> list[Any]:
    """The sinks of the chosen viewer; OSError when there can be none. `spawn` hosts a gRPC
    server that the native viewer started here connects to (with no display, the web
    viewer is served instead), and that never holds up the exit; `serve` sends to the web
    viewer this process serves (`served`), once per process: it stays up from episode to
    episode of `--episodes`, each episode's recording a recording of its own in the viewer;
    `connect` sends to a running viewer."""
    mode, url = args.rerun, args.rerun_url
    parts = urllib.parse.urlsplit(url)
    port = parts.port or GRPC_PORT
    if mode == "spawn" and not (sys.platform == "darwin" or os.environ.get("DISPLAY")
                                or os.environ.get("WAYLAND_DISPLAY")):
        log.warning("no display for the native viewer: serving the web viewer instead")
        mode = "serve"
    if mode == "connect":
        socket.create_connection((parts.hostname, port), timeout=1.0).close()
        return [rr.GrpcSink(url)]
    at = serving_address(parts.hostname)
    local = f"rerun+http://{at.local}:{port}/proxy"
    if mode == "serve":
        served(at, port, args.web_port, log)
        return [rr.GrpcSink(local)]
    claim(at.bind, port)  # the server would only log that the port is taken
    subprocess.Popen([rerun_cli(), "--connect", local], stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)
    log.info("native viewer started, connected to %s", local)
    return [rr.GrpcServerSink(bind_ip=at.bind, port=port)]


def served(at: Address, port: int, web_port: int, log: logging.Logger) -> None:
    """The web viewer this process serves on `at` (gRPC `port`, page `web_port`): started,
    and listening, the first time (OSError when a port is taken or it does not come up);
    kept after. Its URL is said each time."""
    key = (at.bind, port, web_port)
    grpc = f"rerun+http://{at.host}:{port}/proxy"
    origin = f"http://{at.host}:{web_port}"
    kept = key in SERVED and SERVED[key].poll() is None
    if not kept:
        for taken in (port, web_port):
            claim(at.bind, taken)  # the CLI would only log that the port is taken
        SERVED[key] = web_viewer(at.bind, port, web_port,
                                 [] if at.host in ALLOWED_HOSTS else [origin])
        listening(at.local, port, SERVED[key])
    log.info("web viewer: %s/?url=%s (native: rerun %s)%s", origin,
             urllib.parse.quote(grpc, safe=""), grpc,
             "; the same as the episode before's" if kept else "")


def web_viewer(bind: str, port: int, web_port: int, allowed: list[str]) -> subprocess.Popen:
    """The Rerun CLI serving the web viewer's page (HTML, JS, Wasm) on `bind`:`web_port`, and
    on `bind`:`port` the gRPC server the recordings are sent to and the page reads
    (admitting the page origins `allowed` beyond the local ones); a child that dies with
    the bridge."""
    cors = [a for origin in allowed for a in ("--cors-allow-origin", origin)]
    return subprocess.Popen([rerun_cli(), "--serve-web", "--bind", bind, "--port", str(port),
                             "--web-viewer-port", str(web_port), *cors],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=lambda: die_with_parent(signal.SIGTERM))


def listening(host: str, port: int, server: subprocess.Popen) -> None:
    """Once `server` accepts connections on `host`:`port`; OSError when it exits first or
    takes more than SERVER_START_S (a recording sent before would wait for it)."""
    end = time.monotonic() + SERVER_START_S
    while True:
        try:
            socket.create_connection((host, port), timeout=0.5).close()
            return
        except OSError:
            if server.poll() is not None or time.monotonic() > end:
                raise OSError(f"the Rerun CLI serving the web viewer did not listen on "
                              f"{host}:{port}") from None
            time.sleep(0.05)


def rerun_cli() -> str:
    """The Rerun CLI of this environment's SDK (its binary, not the Python script that runs
    it), else `rerun` on the PATH."""
    spec = importlib.util.find_spec("rerun_cli")
    binary = Path(spec.origin).parent / "rerun" if spec and spec.origin else None
    return str(binary) if binary and binary.exists() else "rerun"


