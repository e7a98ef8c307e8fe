"""Secure mode (docs/security.md) on a real router over TLS, with real sessions and a real
launcher: who cannot join, and what an authenticated remote behaviour cannot send."""

from __future__ import annotations

import importlib.util
import json
import re
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from launcher.roles import role
from tendril import bus, keys, security
from tendril.agent import Agent
from tendril.behaviour import marked
from tendril.cli.agents import list_agents
from tendril.config import Security
from tendril.lockstep import source_attachment
from tendril.messages import AgentInfo, EpisodeResult, Estop, MotorGoal, Pull, encode
from tendril.roster import MODULES
from tests.conftest import (
    ROOT,
    Clock,
    Heard,
    cpu_hog,
    free_endpoint,
    rss_mb,
    started_pids,
    threads,
    wait_for,
)
from tests.test_lockstep import Goals

ROUTER_HOST = "labpc"
FORGED = 1000
"""Forged messages of each kind the remote behaviour sends."""
MARK = 33.0
"""The pull of every forged message, which no agent sends."""
BLOCK = zenoh.CongestionControl.BLOCK
"""How the tests put: none let go on the way, however loaded the machine."""
MAX_PUT_HZ = Security().max_put_hz


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A secure-mode folder: the router's machine and `wigglebox`, which runs `wiggle`."""
    out = tmp_path_factory.mktemp("secure")
    security.init(out, ROUTER_HOST, [], {"wigglebox": ["wiggle"]})
    return out


@pytest.fixture(scope="module")
def other_lab(tmp_path_factory):
    """The same machines and identities, under another certificate authority."""
    out = tmp_path_factory.mktemp("other")
    security.init(out, ROUTER_HOST, [], {"wigglebox": ["wiggle"]})
    return out


def on(folder) -> Security:
    return Security(enabled=True, dir=str(folder))


@pytest.fixture
def secure_router(lab):
    """A real router over TLS, under the access control of the lab's identities."""
    endpoint = free_endpoint().replace("tcp/", "tls/")
    session = bus.open_router(endpoint, on(lab / ROUTER_HOST), "arm0")
    yield endpoint
    session.close()


@pytest.fixture
def quick(monkeypatch):
    """A refused session gives up after 1.5 s (Zenoh's TLS handshake on the loopback takes
    milliseconds), not the 5 s of a real network."""
    monkeypatch.setattr(bus, "CONNECT_TIMEOUT_MS", 1500)


def refused(endpoint: str, sec: Security, user: str) -> str:
    with pytest.raises(bus.BusError) as e:
        bus.open_session(endpoint, "peer", sec, user).close()
    return str(e.value)


def test_init_keeps_keys_and_passwords_private_and_kept_on_a_second_run(lab, tmp_path):
    out = tmp_path / "s"
    security.init(out, ROUTER_HOST, [], {"wigglebox": ["wiggle"]})
    ca, router = (out / "ca.pem").read_bytes(), security.credentials(out / ROUTER_HOST /
                                                                     "credentials.txt")
    security.init(out, ROUTER_HOST, [], {"wigglebox": ["wiggle"], "other": ["probe"]})
    for private in ("ca.key", "credentials.txt", f"{ROUTER_HOST}/key.pem",
                    f"{ROUTER_HOST}/credentials.txt", "wigglebox/key.pem", "other/key.pem"):
        assert stat.S_IMODE((out / private).stat().st_mode) == 0o600, private
    assert (out / "ca.pem").read_bytes() == ca  # the CA is kept, and every password
    again = security.credentials(out / ROUTER_HOST / "credentials.txt")
    assert {u: again[u] for u in router} == router and "probe" in again
    assert set(router) == {*security.ROLES, "wiggle"}
    assert set(security.credentials(out / "wigglebox" / "credentials.txt")) == {"wiggle"}
    assert len(set(router.values())) == len(router)  # one password each


def test_the_roles_are_what_each_agent_publishes():
    """The ACL's table of roles is the agents' own declared outputs (no drift), for every
    agent secure mode runs."""
    for name, package in MODULES.items():
        if not role(name).secure:
            assert name not in security.ROLES
            continue
        package_main = f"{package}.__main__"  # python -m sim, python -m agents.rerun_bridge
        module = package_main if importlib.util.find_spec(package).submodule_search_locations \
            else package
        cls = next(c for c in vars(importlib.import_module(module)).values()
                   if isinstance(c, type) and issubclass(c, Agent) and c.__module__ == module)
        outs = {k.expr for k in cls.publishes} | ({keys.PARAM_CHANGED.expr} if cls.tunable
                                                   else set())
        for _, _, value in marked(cls, "_tendril_input", "_tendril_tick", "_tendril_timer"):
            out = value[1]
            if out is not None:
                outs.add(out.expr)
        assert outs == {k.expr for k in security.ROLES[name]}, name


def test_plain_and_tls_endpoints_do_not_mix(lab):
    with pytest.raises(bus.BusError, match="secure mode speaks TLS only"):
        bus.open_session("tcp/127.0.0.1:7447", "peer", on(lab / ROUTER_HOST), "sim")
    with pytest.raises(bus.BusError, match="is a TLS endpoint: secure mode joins it"):
        bus.open_session("tls/127.0.0.1:7447", "peer")


def test_a_client_without_a_certificate_cannot_connect(secure_router, lab, tmp_path, quick):
    # a Zenoh client that presents no certificate, with the right CA, user and password
    cfg = zenoh.Config()
    for path, value in {"mode": "client", "scouting/multicast/enabled": False,
                        "connect/endpoints": [secure_router], "connect/timeout_ms": 1500,
                        "connect/exit_on_failure": True,
                        "transport/link/tls/root_ca_certificate": str(lab / "ca.pem"),
                        "transport/auth/usrpwd/user": "wiggle",
                        "transport/auth/usrpwd/password": security.credentials(
                            lab / "credentials.txt")["wiggle"]}.items():
        cfg.insert_json5(path, json.dumps(value))
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg).close()
    # tendril's own sessions refuse to start without one, naming the file
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("ca.pem", "credentials.txt"):
        (bare / name).write_bytes((lab / "wigglebox" / name).read_bytes())
    assert "cert.pem is missing" in refused(secure_router, on(bare), "wiggle")


def test_a_certificate_of_another_ca_is_refused(secure_router, lab, other_lab, tmp_path, quick):
    mixed = tmp_path / "mixed"  # the lab's CA and password, another CA's certificate
    mixed.mkdir()
    for name, source in (("ca.pem", lab), ("credentials.txt", lab), ("cert.pem", other_lab),
                         ("key.pem", other_lab)):
        (mixed / name).write_bytes((source / "wigglebox" / name).read_bytes())
    why = refused(secure_router, on(mixed), "wiggle")
    assert "the router refused this machine's certificate" in why, why
    why = refused(secure_router, on(other_lab / "wigglebox"), "wiggle")
    assert "the router's certificate is not valid here" in why, why


def test_a_wrong_password_or_an_unknown_user_is_refused(secure_router, lab, tmp_path, quick):
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    for name in ("ca.pem", "cert.pem", "key.pem"):
        (wrong / name).write_bytes((lab / "wigglebox" / name).read_bytes())
    (wrong / "credentials.txt").write_text("wiggle:not-the-password\nmallory:anything\n")
    for user in ("wiggle", "mallory"):
        why = refused(secure_router, on(wrong), user)
        assert f"the router refused the user '{user}' or its password" in why, why
    assert "no password for 'arbiter'" in refused(secure_router, on(lab / "wigglebox"),
                                                  "arbiter")
    bus.open_session(secure_router, "peer", on(lab / "wigglebox"), "wiggle").close()  # right


def forge(session: zenoh.Session, arm: str = "arm0") -> None:
    """What a remote behaviour might try: FORGED goals, estops, results and other
    behaviours' pulls, all well-formed; then its own FORGED pulls."""
    goal = encode(MotorGoal(pull_mm=(MARK,) * 9))
    forged = {keys.MOTOR_GOAL: goal, keys.ESTOP: encode(Estop(reason="forged")),
              keys.EPISODE_RESULT: encode(EpisodeResult(
                  strategy="forged", reached=True, best_sensed_mm=0.0, final_distance_mm=0.0,
                  ticks=1, wall_s=0.0)),
              keys.pull("bend"): encode(Pull(pull_mm=(MARK,) * 9))}
    for _ in range(FORGED):
        for key, payload in forged.items():
            session.put(key.on(arm), payload, congestion_control=BLOCK)


def test_a_remote_behaviour_reaches_no_one_but_with_its_own_pull(secure_router, lab):
    """Subscribers with the identities that hear each key count what comes: none of the
    4000 forged messages, every one of the behaviour's own pulls; nor do its forged
    liveliness tokens or queryable."""
    def session(user: str, folder: str = ROUTER_HOST) -> zenoh.Session:
        return bus.open_session(secure_router, "peer", on(lab / folder), user)

    sim, driver, operator, arbiter = (session(u) for u in ("sim", "dynamixel", "operator",
                                                            "arbiter"))
    wiggle = session("wiggle", "wigglebox")
    goals, estops = Heard(sim, keys.MOTOR_GOAL), Heard(driver, keys.ESTOP)
    results, pulls = Heard(operator, keys.EPISODE_RESULT), Heard(arbiter, keys.PULL_ANY)
    tokens: list[str] = []
    arbiter.liveliness().declare_subscriber(
        f"{keys.prefix('arm0')}/agents/**", lambda s: tokens.append(str(s.key_expr)))
    time.sleep(0.5)  # the subscriptions reach the router
    live = [wiggle.liveliness().declare_token(f"{keys.prefix('arm0')}/{t}") for t in (
        keys.agent("wiggle"), keys.publisher_token("wiggle", keys.pull("wiggle")),
        keys.agent("arbiter"), keys.publisher_token("wiggle", keys.MOTOR_GOAL))]
    fake = wiggle.declare_queryable(keys.KNOWLEDGE_BEST.on("arm0"), lambda q: q.reply(
        keys.KNOWLEDGE_BEST.on("arm0"), b"forged"))
    forge(wiggle)
    own = encode(Pull(pull_mm=(1.0,) + (0.0,) * 8))
    for n in range(FORGED):  # each 1/security.max_put_hz after the one before came (the
        wiggle.put(keys.pull("wiggle").on("arm0"), own, congestion_control=BLOCK)
        pulls.after(n)  # router drops a put that comes sooner), as in lockstep
        time.sleep(1.0 / MAX_PUT_HZ)
    time.sleep(0.5)  # anything forged still on the way
    assert (len(goals), len(estops), len(results)) == (0, 0, 0)
    assert len(pulls) == FORGED and all(p.pull_mm[0] == 1.0 for p in pulls())
    replies = list(operator.get(keys.KNOWLEDGE_BEST.on("arm0"), timeout=1.0))
    assert not [r for r in replies if r.ok is not None]
    assert sorted(t.rsplit("arm0/", 1)[1] for t in tokens) == [
        "agents/wiggle", "agents/wiggle/pub/pull/wiggle"]
    # the legitimate identities still may: the arbiter's goal reaches the simulator
    arbiter.put(keys.MOTOR_GOAL.on("arm0"), encode(MotorGoal(pull_mm=(1.0,) * 9)))
    assert goals.after(0).pull_mm == (1.0,) * 9
    for handle in (*live, fake):
        handle.undeclare()
    for s in (sim, driver, operator, arbiter, wiggle):
        s.close()


@pytest.mark.timeout(180)
def test_a_secure_lockstep_episode_takes_the_remote_behaviour_and_ignores_its_forgeries(
        lab, tmp_path):
    """`launch.py --secure`, one rotation, with `wiggle` added: every stage is a client
    over TLS under the ACL; the arbiter waits each tick for wiggle's pull (it holds a
    publisher token), so the episode ends only if they came; the forgeries sent during
    the episode change nothing: no goal of theirs, no estop, no forged result."""
    config = tmp_path / "secure.toml"
    config.write_text(f'[security]\nenabled = true\ndir = "{lab / ROUTER_HOST}"\n')
    endpoint = free_endpoint().replace("tcp/", "tls/")
    out = tmp_path / "run"
    launcher = subprocess.Popen(
        [sys.executable, "launch.py", "--sim", "--secure", "--config", str(config), "--listen",
         endpoint, "--out", str(out), "--timeout", "120", "--quiet", "--without",
         "rerun_bridge", "--add", "tests.fixtures.wiggle", "--set", "controller.rotations=1"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(launcher.stdout), daemon=True).start()
    wait_for(lambda: any("started sim" in line for line in lines), 60, "the simulator's start")
    observer = bus.open_session(endpoint, "client", on(lab / ROUTER_HOST), "operator")
    goals, pulls = Heard(observer, keys.MOTOR_GOAL), Heard(observer, keys.pull("wiggle"))
    wiggle = bus.open_session(endpoint, "client", on(lab / "wigglebox"), "wiggle")
    goals.after(10, timeout_s=30)
    forge(wiggle)
    try:
        code = launcher.wait(150)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    wiggle.close()
    observer.close()
    output = "".join(lines)
    assert code == 0, output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["strategy"] == "proportional" and summary["ticks"] > 100, summary
    assert "secure as operator" in output
    assert len(pulls) >= summary["ticks"] - 1 and all(p.pull_mm[0] == 1.0 for p in pulls())
    assert goals() and not [g for g in goals() if MARK in g.pull_mm]
    assert "estop" not in (out / "logs" / "arbiter.log").read_text().lower()


Disturb = Callable[[zenoh.Session, zenoh.Session, Path], None]
"""What is done to a secure episode once tick FROM_TICK has come: given an operator's
session, a session with wiggle's own credentials, and the run folder."""
FROM_TICK = 50


def secure_episode(lab, tmp_path, name: str, disturb: Disturb | None = None,
                   rotations: int = 1) -> str:
    """The digest of the goals of a secure episode of `rotations` with `wiggle` added, heard
    by an operator session that holds tick 0 (--wait-for), and `disturb`ed."""
    config = tmp_path / f"{name}.toml"
    config.write_text(f'[security]\nenabled = true\ndir = "{lab / ROUTER_HOST}"\n')
    endpoint = free_endpoint().replace("tcp/", "tls/")
    out = tmp_path / name
    launcher = subprocess.Popen(
        [sys.executable, "launch.py", "--sim", "--secure", "--config", str(config), "--listen",
         endpoint, "--out", str(out), "--timeout", "120", "--quiet", "--no-figure",
         "--without", "rerun_bridge", "--add", "tests.fixtures.wiggle", "--wait-for",
         "operator", "--set", f"controller.rotations={rotations}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(launcher.stdout), daemon=True).start()
    try:
        wait_for(lambda: any("started wiggle" in line for line in lines), 60, "wiggle's start")
        observer = bus.open_session(endpoint, "client", on(lab / ROUTER_HOST), "operator")
        goals, clock = Goals(observer), Clock(observer)
        held = observer.liveliness().declare_token(f"{keys.prefix('arm0')}/"
                                                   f"{keys.agent('operator')}")
        if disturb is not None:
            wiggle = bus.open_session(endpoint, "client", on(lab / "wigglebox"), "wiggle")
            clock.reaches(FROM_TICK)
            disturb(observer, wiggle, out)
            wiggle.close()
        code = launcher.wait(150)
        summary = json.loads((out / "summary.json").read_text())
        digest = goals.digest(summary["ticks"])
        held.undeclare()
        clock.close()
        observer.close()
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert code == 0, "".join(lines)
    return digest


def forge_as_wiggle(observer: zenoh.Session, wiggle: zenoh.Session, out: Path) -> None:
    """Answer wiggle's `agents/wiggle/info` with an AgentInfo naming the arbiter; put, on
    wiggle's own `pull/wiggle`, pulls whose attachment names bend, until the arbiter says
    it dropped one; and list the agents."""
    info = encode(AgentInfo(name="arbiter", pid=4242, host="evil-host", publishes=(),
                            subscribes=(), dropped_payloads=0))
    wiggle.declare_queryable(keys.agent_info("wiggle").on("arm0"), lambda q: q.reply(
        keys.agent_info("wiggle").on("arm0"), info))

    def forged_and_dropped() -> bool:
        for tick in range(20, 420):  # as if bend had sent them
            wiggle.put(keys.pull("wiggle").on("arm0"),
                       encode(Pull(t=0.02 * tick, tick=tick, pull_mm=(MARK,) * 9)),
                       attachment=source_attachment("bend", 0, {"pull/bend": 1}),
                       congestion_control=BLOCK)
        time.sleep(0.2)
        return "its source names bend, which sends nothing on it" in \
            (out / "logs" / "arbiter.log").read_text()

    wait_for(forged_and_dropped, 60, "the arbiter dropping a forgery")
    arbiter = wait_for(lambda: next((a for a in list_agents(observer, "arm0")
                                     if a.name == "arbiter" and a.pid > 0), None),
                       30, "the arbiter listed")
    assert arbiter.pid != 4242 and arbiter.host != "evil-host", arbiter


FLOOD_S = 10.0
QUERIES = 300
FLOOD_ROTATIONS = 8
"""An episode that outlasts the forgeries, the flood and the queries here: 2,600 ticks, 18 s
at the 144 ticks/s of secure mode on this 2-core VM, 23 s flooded beside the CPU hog."""


@pytest.mark.timeout(400)
def test_a_remote_behaviours_forgeries_flood_and_queries_with_its_own_credentials_change_no_byte(
        lab, tmp_path):
    """With wiggle's own credentials, once the episode runs, a session:
    - answers its own `agents/wiggle/info` with an AgentInfo naming the arbiter: `tendril
      agents` lists the arbiter as it is;
    - puts, on wiggle's own `pull/wiggle`, pulls whose attachment names bend (the ACL lets
      it: the key is its own): the stages hear bend only on bend's keys and drop them;
    - puts valid pulls there as fast as it can for 10 s: the router lets through at most
      security.max_put_hz of them a second (docs/security.md, Denial of service), which
      the arbiter drops and counts; every agent's memory is back within 20% of its size
      before;
    - asks `knowledge/best` 300 times at once: the knowledge agent runs no thread more
      than two;
    and the goals, beside the CPU hog, are those of the undisturbed secure episode, byte
    for byte."""
    seen: dict[str, object] = {}

    def forge_flood_and_ask(observer: zenoh.Session, wiggle: zenoh.Session, out: Path) -> None:
        began = time.monotonic()
        forge_as_wiggle(observer, wiggle, out)
        pids = started_pids(out, tuple(log.stem for log in (out / "logs").glob("*.log")))
        seen["before"] = {name: rss_mb(pid) for name, pid in pids.items()}
        threads_before = threads(pids["knowledge"])
        publisher = wiggle.declare_publisher(keys.pull("wiggle").on("arm0"),
                                             congestion_control=BLOCK)
        pull, puts, start = encode(Pull(pull_mm=(MARK,) * 9)), 0, time.monotonic()
        while time.monotonic() < start + FLOOD_S:
            for _ in range(1000):
                publisher.put(pull)
            puts += 1000
        seen["puts"] = (puts, time.monotonic() - began)  # and the forgeries before
        publisher.undeclare()
        replies: list[zenoh.Reply] = []
        for _ in range(QUERIES):
            wiggle.get(f"{keys.KNOWLEDGE_BEST.on('arm0')}?until=100000",
                       zenoh.handlers.Callback(replies.append, indirect=False), timeout=30.0)
        wait_for(lambda: len(replies) >= QUERIES - 64, 30, "the busy answers")
        seen["threads"] = (threads_before, threads(pids["knowledge"]))
        time.sleep(0.5)  # what was on the way
        seen["after"] = {name: rss_mb(pid) for name, pid in pids.items()}

    clean = secure_episode(lab, tmp_path, "clean", rotations=FLOOD_ROTATIONS)
    with cpu_hog():
        flooded = secure_episode(lab, tmp_path, "flooded", forge_flood_and_ask,
                                 rotations=FLOOD_ROTATIONS)
    assert flooded == clean
    puts, putting_s = seen["puts"]
    heard = dropped_on(tmp_path / "flooded" / "logs" / "arbiter.log", keys.pull("wiggle"))
    assert 0 < heard <= MAX_PUT_HZ * (putting_s + 1.0) < puts / 2, (heard, puts, putting_s)
    before, after = seen["before"], seen["after"]
    assert all(after[name] <= 1.2 * before[name] for name in before), (before, after)
    threads_before, threads_during = seen["threads"]
    assert threads_during <= threads_before + 2, seen["threads"]


def dropped_on(log: Path, key: keys.Key) -> int:
    """How many messages on `key` the agent of `log` dropped, from its last line."""
    found = re.search(rf"dropped \d+ payloads in all \(.*\b(\d+) on \S*{key.expr}[,)]",
                      log.read_text())
    return int(found.group(1)) if found else 0
