"""The network CLI (`python -m tendril VERB`) as a user runs it, against a real router and
real agents (issue 16): echo, hz, pub, keys, info, their flags and their help."""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import msgspec
import pytest

from tendril import keys
from tendril.bus import free_endpoint
from tendril.lockstep import source_attachment
from tendril.messages import BendCmd, Phase, Pull, as_dict, decode, encode
from tests.conftest import ROOT, Heard, wait_for
from tests.tendril.test_estop_command import live, tendril

VERBS = ("agents", "info", "keys", "echo", "hz", "pub", "estop", "set")
GOAL = '{"pull_mm": [1, 0, 0, 0, 0, 0, 0, 0, 0]}'


def refused(run: subprocess.CompletedProcess, *words: str) -> None:
    """The run ended with exit 2 and one `tendril: ` line on stderr holding `words`."""
    assert run.returncode == 2, run.stdout + run.stderr
    assert run.stdout == "" and run.stderr.startswith("tendril: "), run.stderr
    assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr, run.stderr
    for words_ in words:
        assert words_ in run.stderr, (words_, run.stderr)


@contextlib.contextmanager
def publishing(client, until: subprocess.Popen,
               *sends: tuple[str, bytes, bytes]) -> Iterator[None]:
    """Put each (full key, payload, attachment) of `sends` every 20 ms until `until` exits."""
    def loop() -> None:
        while until.poll() is None:
            for full_key, payload, attachment in sends:
                client.put(full_key, payload, attachment=attachment or None)
            time.sleep(0.02)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield
    finally:
        if until.poll() is None:
            until.kill()
        thread.join()


# -- echo and hz: the key they are given ------------------------------------------------


@pytest.mark.parametrize("verb", ["echo", "hz"])
def test_a_key_of_no_protocol_key_is_refused_naming_the_known_keys(router, verb):
    """Subscribing to it would hear nothing, silently, for ever."""
    refused(tendril(verb, "motor/goals", "--connect", router),
            "no key of the protocol matches 'motor/goals'", "motor/goal, motor/state",
            "pull/*", "tendril keys")
    refused(tendril(verb, "tendril/arm0/motor/goal", "--connect", router),
            "relative to tendril/<arm>/")
    refused(tendril(verb, "knowledge/best", "--connect", router),
            "'knowledge/best' is the key of a queryable", "nothing is published on it")


@pytest.mark.parametrize("verb", ["echo", "hz", "pub", "keys"])
def test_a_malformed_key_expression_is_one_line_not_a_traceback(router, verb):
    for expr, reason in [("motor//goal", "empty chunks"), ("a?b", "forbidden characters"),
                         ("**/**", "canon-form")]:
        args = [verb, expr, *([GOAL] * (verb == "pub")), "--connect", router]
        refused(tendril(*args), f"{expr!r} is not a key expression", reason)


def test_echo_takes_a_wildcard_that_matches_keys_and_decodes_them(router, client):
    """`**` matches every key; each message is decoded by its own key's message."""
    echo = subprocess.Popen([sys.executable, "-m", "tendril", "echo", "**", "--count", "4",
                             "--connect", router], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    with publishing(client, echo, (keys.PHASE.on("arm0"), encode(Phase(phase="reach")), b""),
                    (keys.pull("wiggle").on("arm0"), encode(Pull(pull_mm=(2.0,) * 9)), b"")):
        out, err = echo.communicate(timeout=60)
    assert echo.returncode == 0 and err == "", err
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 4
    assert {line["key"] for line in lines} == {"phase", "pull/wiggle"}
    assert all(line["phase"] == "reach" for line in lines if line["key"] == "phase")
    assert all(line["pull_mm"] == [2.0] * 9 for line in lines if line["key"] == "pull/wiggle")


@pytest.mark.parametrize("verb", ["echo", "hz"])
def test_a_reader_that_has_enough_ends_the_verb_quietly(router, client, verb):
    """`tendril echo motor/goal | head -3`: once `head` has its lines and closes the pipe,
    the verb exits 0 with nothing on stderr (it printed a BrokenPipeError traceback for
    every message after, and never exited)."""
    shell = subprocess.Popen(["bash", "-o", "pipefail", "-c", f"{sys.executable} -m tendril "
                              f"{verb} phase --connect {router} | head -3"], cwd=ROOT,
                             text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    with publishing(client, shell, (keys.PHASE.on("arm0"), encode(Phase(phase="reach")), b"")):
        out, err = shell.communicate(timeout=60)
    assert shell.returncode == 0 and len(out.splitlines()) == 3, (out, err)  # the verb's too
    assert err == "", err


# -- the network flags, before or after the verb ------------------------------------------


def verb_run(verb: str) -> list[str]:
    """A run of `verb` on arm7 that ends by itself within seconds."""
    return {"agents": ["agents"], "info": ["info", "nobody"], "keys": ["keys", "phase"],
            "echo": ["echo", "phase", "--duration", "0.5"],
            "hz": ["hz", "phase", "--duration", "0.5"],
            "pub": ["pub", "phase", '{"phase": "reach"}'], "estop": ["estop"],
            "set": ["set", "controller.restore_mm", "3"]}[verb]


@pytest.mark.parametrize("where", ["before", "after"])
@pytest.mark.parametrize("verb", VERBS)
def test_every_verb_takes_the_network_flags_before_or_after_it(router, verb, where):
    flags = ["--connect", router, "--arm", "arm7"]
    run = tendril(*flags, *verb_run(verb)) if where == "before" else \
        tendril(*verb_run(verb), *flags)
    assert "cannot reach" not in run.stderr, run.stderr
    expected = {
        "agents": (0, f"no live agents on arm arm7 at {router}", ""),
        "info": (1, "", f"tendril: no live agent 'nobody' on arm arm7 at {router}; live: none"),
        "keys": (0, "published by: -; subscribed by: -", ""),
        "echo": (0, "", ""),
        "hz": (0, "phase: 0.0 Hz over the last", ""),
        "pub": (0, "sent on tendril/arm7/phase: ", ""),
        "estop": (1, "on tendril/arm7/estop", f"no live agent takes estop on arm arm7 at {router}"),
        "set": (1, "", "no live agent on arm arm7 takes controller.restore_mm while it runs"),
    }[verb]
    assert (run.returncode, expected[1] in run.stdout, expected[2] in run.stderr) == \
        (expected[0], True, True), run.stdout + run.stderr


@pytest.mark.parametrize("verb", VERBS)
def test_every_verb_takes_config_after_it(tmp_path, verb):
    """A config with a misspelt key is named with its file, before any router is asked."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nsectons = 3\n")
    run = tendril(*verb_run(verb), "--config", str(bad), "--connect", free_endpoint())
    assert run.returncode == 1, run.stdout + run.stderr
    assert run.stderr.startswith("tendril: ") and run.stderr.count("\n") == 1, run.stderr
    assert "robot.sectons" in run.stderr and "bad.toml" in run.stderr


# -- pub ----------------------------------------------------------------------------------


def test_pub_sends_the_message_stamped_now_and_prints_it(router, client):
    commands = Heard(client, keys.BEND_CMD)
    before = time.time()
    run = tendril("pub", "bend/cmd", '{"direction_rad": 1, "amplitude_mm": 2.5, "source": "cli"}',
                  "--connect", router)
    assert run.returncode == 0 and run.stderr == "", run.stderr
    wait_for(lambda: len(commands) == 1, 10, "the published bend command")
    sent = commands.last
    assert (sent.direction_rad, sent.amplitude_mm, sent.source, sent.tick) == (1.0, 2.5, "cli", -1)
    assert before <= sent.t <= time.time()
    prefix = "sent on tendril/arm0/bend/cmd: "
    assert run.stdout.startswith(prefix) and run.stdout.count("\n") == 1
    assert json.loads(run.stdout.removeprefix(prefix)) == as_dict(sent)


def test_pub_sends_count_messages_at_the_rate_on_the_arm_given(router, client):
    """`t` and `tick` given are kept; every message is checked on the way as a receiver
    checks it."""
    heard = []
    client.declare_subscriber(keys.pull("wiggle").on("arm7"),
                              lambda s: heard.append(decode(Pull, s.payload.to_bytes())))
    fields = '{"t": 5, "tick": 3, "pull_mm": [0, 1, 2, 3, 4, 5, 6, 7, 8]}'
    run = tendril("pub", "pull/wiggle", fields, "--count", "3", "--rate", "20",
                  "--connect", router, "--arm", "arm7")
    assert run.returncode == 0, run.stderr
    assert run.stdout.count("sent on tendril/arm7/pull/wiggle: ") == 3
    wait_for(lambda: len(heard) == 3, 10, "3 pulls")
    assert {(p.t, p.tick, p.pull_mm) for p in heard} == {(5.0, 3, tuple(map(float, range(9))))}


def test_pub_refuses_what_a_receiver_would_drop_and_sends_nothing(router, client, tmp_path):
    goals = Heard(client, keys.MOTOR_GOAL)
    small = tmp_path / "small.toml"
    small.write_text("[network]\nmax_payload_bytes = 100\n")
    big = json.dumps({"direction_rad": 0, "amplitude_mm": 0, "source": "x" * 100})
    refused(tendril("pub", "bend/cmd", big, "--config", str(small), "--connect", router),
            "above network.max_payload_bytes (100)", "nothing sent")
    for message, reason in [
        ('{"pull_mm": [1, 2]}',
         "MotorGoal: Expected `array` of 9 values - at `$.pull_mm`; nothing sent"),
        ('{"pull_mm": [1, 0, 0, 0, 0, 0, 0, 0, "x"]}', "Expected `float`, got `str`"),
        ('{"pull_mm": [1, 0, 0, 0, 0, 0, 0, 0, NaN]}', "a finite `float`"),
        ('{"pull_mm": [1, 0, 0, 0, 0, 0, 0, 0, 0], "speed": 1}', "unknown field `speed`"),
        ('{"tick": 1.5}', "Expected `int`, got `float` - at `$.tick`"),
        ("{}", "missing required field `pull_mm`"),
        ("[1, 2]", "must be a JSON object of MotorGoal's fields"),
        ('{"pull_mm": ', "the message is not JSON"),
    ]:
        refused(tendril("pub", "motor/goal", message, "--connect", router), "tendril: ", reason)
    refused(tendril("pub", "pull/*", GOAL, "--connect", router), "one concrete key")
    refused(tendril("pub", "agents/arbiter/info", "{}", "--connect", router), "a queryable")
    refused(tendril("pub", "motor/goals", GOAL, "--connect", router), "no key of the protocol")
    refused(tendril("pub", "motor/goal", GOAL, "--rate", "0", "--connect", router), "--rate")
    refused(tendril("pub", "motor/goal", GOAL, "--count", "-1", "--connect", router), "--count")
    assert tendril("pub", "motor/goal", GOAL, "--connect", router).returncode == 0
    wait_for(lambda: len(goals) == 1, 10, "the one good goal")
    time.sleep(0.5)
    assert [g.pull_mm[0] for g in goals()] == [1.0]


# -- keys ---------------------------------------------------------------------------------


def test_keys_lists_every_key_with_its_fields_and_the_live_agents_on_it(router, client, spawn):
    spawn("tests.fixtures.talker")
    spawn("tests.fixtures.listener")
    live(client, "talker", "listener")
    run = tendril("keys", "--connect", router)
    assert run.returncode == 0 and run.stderr == "", run.stderr
    for key in (*keys.ALL, *keys.EXPERIMENT_KEYS):
        assert re.search(rf"^{re.escape(key.expr)}  {key.message.__name__}\b", run.stdout, re.M)
    blocks = {block.split("  ")[0]: block for block in re.split(r"\n(?=\S)", run.stdout)}
    assert "pull_mm: float[9]" in blocks["motor/goal"]
    assert "range_mm: (float | nil)[3], status: int[3]" in blocks["sensor/proximity"]
    assert "published by: talker; subscribed by: listener" in blocks["bend/cmd"]
    assert "published by: listener; subscribed by: -" in blocks["pull/*"]
    assert "queryable" in blocks["knowledge/best"]
    assert "under tendril/<experiment>/" in blocks["experiment/result"]
    entries = {e["key"]: e for e in json.loads(tendril("keys", "--json", "--connect",
                                                       router).stdout)}
    bend = entries["bend/cmd"]
    assert (bend["message"], bend["publishers"], bend["subscribers"], bend["queryable"]) == \
        ("BendCmd", ["talker"], ["listener"], False)
    assert bend["fields"] == {"t": "float", "tick": "int", "direction_rad": "float",
                              "amplitude_mm": "float", "source": "str"}
    assert bend["schema"] == msgspec.json.schema(BendCmd)
    assert entries["log/*"]["publishers"] == ["listener", "talker"]


def test_keys_without_agents_or_router_still_lists_the_keys(router):
    run = tendril("keys", "motor/*", "--connect", router)
    assert run.returncode == 0 and run.stderr == "", run.stderr
    assert re.findall(r"^\S+", run.stdout, re.M) == ["motor/goal", "motor/state"]
    assert run.stdout.count("published by: -; subscribed by: -") == 2
    nobody = free_endpoint()
    offline = tendril("keys", "motor/*", "--connect", nobody)
    assert offline.returncode == 0
    assert re.findall(r"^\S+", offline.stdout, re.M) == ["motor/goal", "motor/state"]
    assert "published by" not in offline.stdout
    assert offline.stderr.startswith(f"tendril: cannot reach the Zenoh router at {nobody}")
    assert offline.stderr.count("\n") == 1
    assert "listed without their publishers and subscribers" in offline.stderr
    refused(tendril("keys", "motor/goals", "--connect", router), "no key of the protocol")


# -- hz -----------------------------------------------------------------------------------


def test_hz_gives_the_intervals_and_the_publishers_live_on_the_key(router, client, spawn):
    """Outside lockstep the talker's messages carry its name alone: they count under it."""
    spawn("tests.fixtures.talker")
    live(client, "talker")
    run = tendril("hz", "bend/cmd", "--count", "20", "--connect", router)
    assert run.returncode == 0, run.stderr
    total, *publishers = run.stdout.splitlines()
    assert re.fullmatch(r"bend/cmd: [\d.]+ Hz over the last [\d.]+ s \(\d+ messages; intervals "
                        r"min [\d.]+, mean [\d.]+, max [\d.]+, std [\d.]+ ms\)", total), total
    assert len(publishers) == 1 and re.fullmatch(r"    talker: [\d.]+ Hz", publishers[0]), \
        publishers
    refused(tendril("hz", "bend/cmd", "--window", "0", "--connect", router), "--window")


def test_hz_counts_each_publisher_named_by_its_attachment(router, client):
    """In lockstep every agent's message carries `<agent>#<seq>#<total>`; a tool's none,
    counted under ? with the agents that hold a publisher token of the key; with a
    wildcard each is counted per key."""
    hz = subprocess.Popen([sys.executable, "-m", "tendril", "hz", "pull/*", "--count", "40",
                           "--window", "30", "--connect", router], cwd=ROOT, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    pull = encode(Pull(pull_mm=(0.0,) * 9))
    bend = source_attachment("bend", 0, {"pull/bend": 1})
    resist = source_attachment("resist", 0, {"pull/resist": 1})
    with publishing(client, hz,
                    (keys.pull("bend").on("arm0"), pull, bend),
                    (keys.pull("resist").on("arm0"), pull, resist),
                    (keys.pull("wiggle").on("arm0"), pull, b"")):
        out, err = hz.communicate(timeout=60)
    assert hz.returncode == 0 and err == "", err
    last = out.split("pull/*: ")[-1].splitlines()
    assert re.match(r"[\d.]+ Hz over the last [\d.]+ s \(\d+ messages; intervals", last[0])
    assert [re.sub(r": [\d.]+ Hz$", "", line) for line in last[1:]] == [
        "    ? on pull/wiggle (no source attached; live publishers: -)",
        "    bend on pull/bend", "    resist on pull/resist"], out


# -- info ---------------------------------------------------------------------------------


def test_info_shows_one_live_agents_info(router, client, spawn):
    talker = spawn("tests.fixtures.talker")
    live(client, "talker")
    run = tendril("info", "talker", "--connect", router)
    assert run.returncode == 0 and run.stderr == "", run.stderr
    lines = run.stdout.splitlines()
    assert lines[0] == "talker"
    fields = dict(re.fullmatch(r"    (\w[\w ]*): +(.*)", line).groups() for line in lines[1:])
    assert fields["pid"] == str(talker.pid)
    assert (fields["publishes"], fields["subscribes"], fields["dropped payloads"]) == \
        ("bend/cmd, log/talker", "-", "0")
    assert re.fullmatch(r"[0-9a-f]+", fields["zid"]) and fields["host"]
    info = json.loads(tendril("info", "talker", "--json", "--connect", router).stdout)
    assert (info["name"], info["pid"], info["zid"]) == ("talker", talker.pid, fields["zid"])
    missing = tendril("info", "arbiter", "--connect", router)
    assert missing.returncode == 1 and missing.stdout == ""
    assert missing.stderr == (f"tendril: no live agent 'arbiter' on arm arm0 at {router}; "
                              "live: talker\n")


# -- help ---------------------------------------------------------------------------------


@pytest.mark.parametrize("verb", VERBS)
def test_every_verb_has_help_with_an_example(verb):
    run = tendril(verb, "--help")
    assert run.returncode == 0, run.stderr
    assert re.search(rf"^    tendril {verb}\b", run.stdout, re.M), run.stdout
    assert "--connect ENDPOINT" in run.stdout and "--arm ARM" in run.stdout
    listing = tendril("--help").stdout
    assert re.search(rf"^    {verb} +\S", listing, re.M), listing


@pytest.mark.parametrize(("line", "offered"), [
    ("tendril ec", {"echo"}), ("tendril echo mot", {"motor/goal", "motor/state"}),
    ("tendril set controller.rest", {"controller.restore_mm"}),
    ("tendril logs --si", {"--since"})])
def test_the_shell_completes_verbs_flags_keys_and_config_keys(tmp_path, line, offered):
    """argcomplete's protocol, as bash's `complete` drives it (register-python-argcomplete):
    the line so far in COMP_LINE, the completions written back."""
    out = tmp_path / "completions"
    done = subprocess.run([sys.executable, "-m", "tendril"], cwd=ROOT, capture_output=True,
                          text=True, timeout=30,
                          env={**os.environ, "_ARGCOMPLETE": "1", "_ARGCOMPLETE_IFS": "\v",
                               "COMP_LINE": line, "COMP_POINT": str(len(line)),
                               "_ARGCOMPLETE_STDOUT_FILENAME": str(out)})
    assert done.returncode == 0, done.stderr
    assert {c.strip() for c in out.read_text().split("\v")} == offered  # one: "echo "
