"""Opening Zenoh sessions the one way tendril does: no multicast scouting, explicit endpoints;
the agents peers of their router (docs/protocol.md, Transport), or in secure mode its clients
over TLS (docs/security.md)."""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Callable, Sequence

import zenoh

from tendril import config, security
from tendril.security import Identity

CONNECT_TIMEOUT_MS = 5000
"""How long a session's first connection may take: no router there by then is a BusError."""
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
"""How a session tries its router again once the connection is lost (the router died): after
0.25 s, 0.5 s, then every second, for as long as the session lives, so that it is back within
a second of a restarted router (Zenoh's default backs off to every 4 s). The same tries pace
the first connection, within CONNECT_TIMEOUT_MS."""


HISTORY_QUIET_S = 0.1
"""The liveliness history has come in once no token came for this long..."""
HISTORY_WAIT_S = 2.0
"""...or after this long in all."""


def await_history(changes: Callable[[], object], stopping: Callable[[], bool] = lambda: False,
                  quiet_s: float = HISTORY_QUIET_S, wait_s: float = HISTORY_WAIT_S) -> None:
    """Wait until the liveliness history a new session asked for has come in: until
    `changes()` (a count or a snapshot of the tokens heard) stays the same for `quiet_s`,
    or `wait_s` in all, or `stopping()`."""
    end = time.monotonic() + wait_s
    seen, quiet_since = changes(), time.monotonic()
    while (now := time.monotonic()) < end and now - quiet_since < quiet_s and not stopping():
        if (state := changes()) != seen:
            seen, quiet_since = state, now
        time.sleep(0.01)


def free_endpoint() -> str:
    """A TCP endpoint on 127.0.0.1 at a port free now, for a router of this machine alone."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class BusError(RuntimeError):
    """The Zenoh network cannot be reached or joined; the message says what to check."""


def _config(mode: str, connect: Sequence[str], listen: Sequence[str]) -> zenoh.Config:
    if os.environ.get("RUST_LOG"):  # Zenoh's own log (links, leases) to stderr, on request
        zenoh.init_log_from_env_or("error")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    # Zenoh's open waits scouting/delay (0.5 s) for scouted peers before it returns; with
    # no multicast and named endpoints there is nothing to wait for: the links to the other
    # peers come up meanwhile, and a new agent waits for the tokens they bring (await_history)
    cfg.insert_json5("scouting/delay", "0")
    if mode != "client":
        # Peers and the router pass on what they hear of others' links (multihop gossip),
        # so that a link lost between two agents that both keep their router's (a lease run
        # out while one was stopped, a connection reset) is made again within a second. With
        # one hop nobody hears of the loss, and the two never speak again (eclipse-zenoh
        # 1.10.2; tests/test_faults.py cuts such links).
        cfg.insert_json5("scouting/gossip/multihop", "true")
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:  # exit_on_failure: a peer's open waits for its router, or fails
        cfg.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
        cfg.insert_json5("connect/exit_on_failure", "true")
        cfg.insert_json5("connect/retry", json.dumps(RECONNECT))
    return cfg


def _secure(cfg: zenoh.Config, me: Identity, side: str) -> None:
    """Zenoh's TLS with mutual authentication and its user/password authentication;
    `side` is `listen` (the router) or `connect` (a client)."""
    tls = "transport/link/tls"
    cfg.insert_json5(f"{tls}/root_ca_certificate", json.dumps(me.file(security.CA_FILE)))
    cfg.insert_json5(f"{tls}/{side}_certificate", json.dumps(me.file(security.CERT_FILE)))
    cfg.insert_json5(f"{tls}/{side}_private_key", json.dumps(me.file(security.KEY_FILE)))
    cfg.insert_json5(f"{tls}/enable_mtls", "true")
    cfg.insert_json5(f"{tls}/verify_name_on_connect", "true")
    cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(me.user))
    cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(me.password))


def _identity(endpoint: str, sec: config.Security | None, user: str) -> Identity | None:
    """The identity to present at `endpoint`, or None outside secure mode."""
    tls = endpoint.startswith("tls/")
    if sec is None or not sec.enabled:
        if tls:
            raise BusError(f"{endpoint} is a TLS endpoint: secure mode joins it (launch.py "
                           f"--secure, or a --config with security.enabled = true)")
        return None
    if not tls:
        raise BusError(f"secure mode speaks TLS only; {endpoint} is not a tls/HOST:PORT "
                       f"endpoint (e.g. tls/127.0.0.1:7447)")
    try:
        return security.identity(sec, user)
    except security.SecurityError as e:
        raise BusError(str(e)) from None


def peer_listen_endpoint(connect: str) -> str:
    """Where a peer listens for direct links: loopback when its router is local,
    every interface when the router is on another machine."""
    host = connect.split("/", 1)[-1].rsplit(":", 1)[0]
    local = host in ("127.0.0.1", "localhost", "[::1]")
    return "tcp/127.0.0.1:0" if local else "tcp/0.0.0.0:0"


def open_session(connect: str, mode: str = "peer", secure: config.Security | None = None,
                 user: str | None = None, *, block_puts: bool = False) -> zenoh.Session:
    """A session joined to the router at `connect` (a Zenoh endpoint, e.g. tcp/127.0.0.1:7447).
    A `peer`, as agents are, so that data flows straight between processes once the router
    has introduced them; a `client` sends everything through the router instead. With
    `secure` enabled: a client over TLS as identity `user` (default `secure.user`),
    presenting its machine's certificate and its identity's password, so that every message
    passes the router's access control (a peer link between agents would bypass it).
    `block_puts`: every put of the session waits for room in a full queue instead of being
    let go (Zenoh's default for a put): for a tool whose every message must arrive."""
    me = _identity(connect, secure, user or (secure.user if secure else ""))
    mode = "client" if me else mode
    cfg = _config(mode, [connect], [peer_listen_endpoint(connect)] if mode == "peer" else [])
    if block_puts:  # whatever each put asks for (the qos/network overwrite, zenoh 1.x)
        cfg.insert_json5("qos/network", json.dumps([{
            "messages": ["put"], "flows": ["egress"],
            "overwrite": {"congestion_control": "block"}}]))
    if me:
        _secure(cfg, me, "connect")
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        if me:
            raise BusError(f"cannot join the secure Zenoh router at {connect} as "
                           f"'{me.user}': {security.diagnose(connect, me)}") from None
        raise BusError(
            f"cannot reach the Zenoh router at {connect} ({e.__class__.__name__}: "
            f"{str(e).split(' at ')[0]}). Is `python launch.py` running there, listening "
            f"on that endpoint (--listen)?"
        ) from None


def open_router(listen: str, secure: config.Security | None = None,
                arm: str = "arm0") -> zenoh.Session:
    """An in-process Zenoh router listening on `listen`. With `secure` enabled: over TLS,
    admitting only the identities of its credentials file, under their access control
    for `arm` (tendril.security.acl), each session's puts on each key limited to
    `secure.max_put_hz` (tendril.security.put_limit)."""
    me = _identity(listen, secure, secure.user if secure else "")
    cfg = _config("router", [], [listen])
    if me:
        _secure(cfg, me, "listen")
        dictionary = me.file(security.CREDENTIALS_FILE)
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(dictionary))
        users = list(security.credentials(me.folder / security.CREDENTIALS_FILE))
        cfg.insert_json5("access_control", json.dumps(security.acl(arm, users)))
        if secure.max_put_hz > 0:
            cfg.insert_json5("downsampling", json.dumps(
                security.put_limit(arm, users, secure.max_put_hz)))
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        raise BusError(
            f"cannot start a Zenoh router on {listen}: {str(e).split(' at ')[0]}. "
            f"Is another launcher already running there? Join it with --connect {listen}, "
            f"or pick another --listen endpoint."
        ) from None


ROUTER_LOOK_S = 1.0
"""How often a session's router is looked for (`RouterWatch`)."""


class RouterWatch:
    """Whether the router a session joined is there, looked at once every ROUTER_LOOK_S:
    `look` says when it went (GONE) and when it came back (BACK)."""

    GONE, BACK = "gone", "back"

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.gone_at: float | None = None
        """When it went, while it is away."""
        self.away_s = 0.0
        """How long it was away, once BACK."""
        self._next_look = 0.0

    def look(self, now: float) -> str | None:
        if now < self._next_look:
            return None
        self._next_look = now + ROUTER_LOOK_S
        if self.session.info.routers_zid():
            if self.gone_at is None:
                return None
            self.away_s, self.gone_at = now - self.gone_at, None
            return self.BACK
        if self.gone_at is not None:
            return None
        self.gone_at = now
        return self.GONE
