"""The Agent base through real processes: lifecycle, bad input, --help."""

import argparse
import signal
import subprocess
import sys
import time

import msgpack
import pytest
import zenoh

from tendril import config, keys
from tendril.agent import Agent
from tendril.cli.agents import list_agents
from tendril.messages import AgentInfo, BendCmd, Pull, decode, encode
from tendril.process import add_common_arguments
from tests.conftest import ROOT, rss_mb, wait_for

FLOOD = 10_000
SLOW_CONFIG = ROOT / "tests" / "fixtures" / "inbox_100.toml"




def malformed(i: int) -> bytes:
    """Ten kinds of bad payload in turn: garbage, wrong fields, types, lengths, NaN, inf."""
    good = {"t": 0.0, "tick": -1, "direction_rad": 0.0, "amplitude_mm": 1.0, "source": "x"}
    kind = i % 10
    if kind == 0:
        return bytes([0xC1, i % 256])
    if kind == 1:
        return b""
    if kind == 2:
        return msgpack.packb([1, 2, 3])
    bad = dict(good)
    if kind == 3:
        bad["direction_rad"] = float("nan")
    elif kind == 4:
        bad["amplitude_mm"] = float("inf")
    elif kind == 5:
        bad["source"] = 17
    elif kind == 6:
        del bad["t"]
    elif kind == 7:
        bad["pull_mm"] = [0.0] * 9
    elif kind == 8:
        bad["direction_rad"] = [0.0, 1.0]
    else:
        bad["tick"] = True
    return msgpack.packb(bad)


def info_of(session, name):
    return next((a for a in list_agents(session, "arm0") if a.name == name), None)


def test_an_agent_flooded_with_malformed_payloads_stays_alive_and_counts_them(spawn, client):
    agent = spawn("tests.fixtures.listener")
    info = wait_for(lambda: info_of(client, "listener"), 15, "the listener to come up")
    assert info.dropped_payloads == 0
    publishers = {k: client.declare_publisher(f"tendril/arm0/{k}",
                                              congestion_control=zenoh.CongestionControl.BLOCK)
                  for k in info.subscribes}
    for pub in publishers.values():
        for i in range(FLOOD):
            pub.put(malformed(i))
    total = FLOOD * len(publishers)
    wait_for(lambda: (i := info_of(client, "listener")) and i.dropped_payloads >= total, 60,
             f"{total} dropped payloads counted")
    assert info_of(client, "listener").dropped_payloads == total
    assert agent.poll() is None
    # and it still does its job: a good command still gets its pull
    pulls = []
    client.declare_subscriber(keys.pull("listener").on("arm0"),
                              lambda s: pulls.append(decode(Pull, s.payload.to_bytes())))
    publishers["bend/cmd"].put(encode(BendCmd(direction_rad=0.0, amplitude_mm=4.5, source="t")))
    wait_for(lambda: pulls, 10, "a pull answering a good command")
    assert pulls[0].pull_mm[0] == 4.5


def test_a_payload_above_the_bound_is_dropped_unread_and_every_drop_is_one_short_line(
        spawn, client):
    """A 1 MB bend/cmd is dropped before it is unpacked; a 60 kB one (under the 64 KiB
    bound) whose source quotes itself into the decode error is logged in one short line."""
    agent = spawn("tests.fixtures.listener")
    wait_for(lambda: info_of(client, "listener"), 15, "the listener to come up")
    key = keys.BEND_CMD.on("arm0")
    client.put(key, b"\x00" * 1_000_000)  # the client's puts block: none is let go
    quoting = {"t": 0.0, "tick": -1, "direction_rad": 0.0, "amplitude_mm": 1.0,
               "source": "x", "x" * 60_000: 1}  # "unknown field `...`" names it
    client.put(key, msgpack.packb(quoting))
    wait_for(lambda: info_of(client, "listener").dropped_payloads == 2, 10, "2 drops")
    agent.send_signal(signal.SIGTERM)
    out, _ = agent.communicate(timeout=10)
    drops = [line for line in out.splitlines() if "dropped payload" in line]
    assert len(drops) == 2, out[-2000:]
    assert "1000000 bytes, above network.max_payload_bytes (65536)" in drops[0]
    assert "unknown field `xxx" in drops[1]
    assert all(len(line) < 400 for line in out.splitlines()), max(map(len, out.splitlines()))


def test_sigterm_and_sigint_close_the_session_and_exit_0_within_1_s(spawn, client):
    for sig in (signal.SIGTERM, signal.SIGINT):
        agent = spawn("tests.fixtures.talker")
        wait_for(lambda: info_of(client, "talker"), 15, "the talker to come up")
        start = time.monotonic()
        agent.send_signal(sig)
        assert agent.wait(5) == 0
        assert time.monotonic() - start < 1.0
        wait_for(lambda: info_of(client, "talker") is None, 5, "the talker's token to go")


def test_an_unreachable_router_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "tests.fixtures.talker", "--connect",
                          "tcp/127.0.0.1:9"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 1
    assert "cannot reach the Zenoh router at tcp/127.0.0.1:9" in out.stderr
    assert "launch.py" in out.stderr


def test_a_bad_config_is_named_before_anything_starts(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nsectons = 3\n")
    out = subprocess.run([sys.executable, "-m", "tests.fixtures.talker", "--config", str(bad)],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert "robot.sectons" in out.stderr and "bad.toml" in out.stderr


@pytest.mark.parametrize("command", [
    ["launch.py"], ["-m", "tendril"], ["-m", "tendril", "echo"], ["-m", "tests.fixtures.talker"],
    ["-m", "sim.fit_physics"], ["-m", "benchmarks.bench_physics"],
    ["-m", "benchmarks.defence"],
])
def test_every_command_has_help(command):
    out = subprocess.run([sys.executable, *command, "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0 and "usage:" in out.stdout, out.stderr
    assert "--" in out.stdout


def test_a_misspelt_tunable_key_is_named_as_the_agent_is_made():
    class Tuned(Agent):
        tunable = ("controller.restor_mm",)

    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    with pytest.raises(config.ConfigError, match=r"no config key 'controller\.restor_mm'"):
        Tuned(config.load(), parser.parse_args([]))


def test_an_info_is_taken_from_the_key_of_the_agent_it_names(spawn, client):
    """A stranger answering `agents/wiggle/info` with an AgentInfo naming the arbiter (pid
    4242 on evil-host): `tendril agents` lists the arbiter with its own pid, every time."""
    arbiter = spawn("agents.arbiter")
    wait_for(lambda: (i := info_of(client, "arbiter")) and i.pid > 0, 30, "the arbiter's info")
    forged = encode(AgentInfo(name="arbiter", pid=4242, host="evil-host", publishes=(),
                              subscribes=(), dropped_payloads=0))
    token = client.liveliness().declare_token(f"{keys.prefix('arm0')}/{keys.agent('wiggle')}")
    fake = client.declare_queryable(keys.agent_info("wiggle").on("arm0"), lambda q: q.reply(
        keys.agent_info("wiggle").on("arm0"), forged))
    try:
        for _ in range(5):
            listed = {a.name: a for a in list_agents(client, "arm0")}
            assert listed["arbiter"].pid == arbiter.pid and listed["arbiter"].host != "evil-host"
            assert listed["wiggle"].pid == -1  # it answered as another: not taken
    finally:
        fake.undeclare()
        token.undeclare()


def test_a_flood_waits_for_an_agent_only_up_to_its_inbox_and_leaves_no_memory_behind(
        spawn, client):
    """100,000 valid bend commands put at once on an agent that takes 2 ms over each: at
    most network.inbox_per_key (100 here) wait for it, the rest are dropped and counted,
    its memory stays within 20% of what it was, and it still answers its info."""
    agent = spawn("tests.fixtures.slow", "--config", str(SLOW_CONFIG))
    before = wait_for(lambda: (i := info_of(client, "slow")) and i, 15, "the slow agent")
    rss = rss_mb(agent.pid)
    cmd = encode(BendCmd(direction_rad=0.0, amplitude_mm=1.0, source="flood"))
    publisher = client.declare_publisher(keys.BEND_CMD.on("arm0"),
                                         congestion_control=zenoh.CongestionControl.BLOCK)
    for _ in range(100_000):
        publisher.put(cmd)
    after = wait_for(lambda: (i := info_of(client, "slow")) and i.dropped_payloads > 90_000
                     and i, 60, "the flood's drops counted")
    assert before.dropped_payloads == 0 and after.dropped_payloads <= 100_000
    assert rss_mb(agent.pid) <= 1.2 * rss, (rss, rss_mb(agent.pid))
    assert agent.poll() is None
