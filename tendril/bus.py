"""Opening Zenoh sessions the one way tendril does: no multicast scouting, explicit endpoints.

Agents open peer sessions connected to the router's endpoint, so that data flows
straight between processes once the router has introduced them (DESIGN section 3);
`client` sends everything through the router instead.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

CONNECT_TIMEOUT_MS = 5000


class BusError(RuntimeError):
    """The Zenoh network cannot be reached or joined; the message says what to check."""


def _config(mode: str, connect: Sequence[str], listen: Sequence[str]) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
        cfg.insert_json5("connect/exit_on_failure", "true")
    return cfg


def peer_listen_endpoint(connect: str) -> str:
    """Where a peer listens for direct links: loopback when its router is local,
    every interface when the router is on another machine."""
    host = connect.split("/", 1)[-1].rsplit(":", 1)[0]
    local = host in ("127.0.0.1", "localhost", "[::1]")
    return "tcp/127.0.0.1:0" if local else "tcp/0.0.0.0:0"


def open_session(connect: str, mode: str = "peer") -> zenoh.Session:
    """A session joined to the router at `connect` (a Zenoh endpoint, e.g. tcp/127.0.0.1:7447)."""
    listen = [peer_listen_endpoint(connect)] if mode == "peer" else []
    try:
        return zenoh.open(_config(mode, [connect], listen))
    except zenoh.ZError as e:
        raise BusError(
            f"cannot reach the Zenoh router at {connect} ({e.__class__.__name__}: "
            f"{str(e).split(' at ')[0]}). Is `python launch.py` running there, listening "
            f"on that endpoint (--listen)?"
        ) from None


def open_router(listen: str) -> zenoh.Session:
    """An in-process Zenoh router listening on `listen`."""
    try:
        return zenoh.open(_config("router", [], [listen]))
    except zenoh.ZError as e:
        raise BusError(
            f"cannot start a Zenoh router on {listen}: {str(e).split(' at ')[0]}. "
            f"Is another launcher already running there? Join it with --connect {listen}, "
            f"or pick another --listen endpoint."
        ) from None
