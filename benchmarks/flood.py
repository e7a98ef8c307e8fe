"""The rate of a secure lockstep episode's ticks while an admitted identity floods its own key,
against the rate with the flood off, in the same episode; a part of `python -m benchmarks`
(docs/benchmarks.md, Flood). What the flood must leave the same, byte for byte, and the
memory and the count it leaves, are tests/test_secure.py's; the rate is the wall clock's."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from benchmarks import defence
from benchmarks.lockstep import ROOT
from tendril import bus, keys, security
from tendril.config import Security
from tendril.messages import MOTORS, Pull, encode

ROUTER_HOST, REMOTE_HOST, REMOTE = "labpc", "remote", "extra_agent"


class Flood(defence.Attack):
    """Valid pulls of no tick on the remote behaviour's own key, 1000 to a send and no wait
    between sends: as fast as one zenoh-python session puts. It comes from a process of its
    own with the credentials of `extra_agent`, a remote behaviour that takes part in the
    episode (benchmarks/extra_agent.py), on for defence.PHASE_S and off for as long
    (defence.slowdown compares them)."""

    period_s = 0.0

    def __init__(self) -> None:
        self.payload = encode(Pull(pull_mm=(0.0,) * MOTORS))
        self.publisher = None

    def send(self, client, i: int) -> None:
        if self.publisher is None:
            self.publisher = client.declare_publisher(keys.pull(REMOTE).on("arm0"))
        for _ in range(1000):
            self.publisher.put(self.payload)

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.undeclare()


class Spin(defence.Attack):
    """The flood's peer: the same process as busy, putting nothing. On a machine of two
    cores the flooder takes one from the arm whatever it sends; what the flood costs beyond
    that is its rate over this one's."""

    period_s = 0.0

    def send(self, client, i: int) -> None:
        end = time.perf_counter() + 0.001
        while time.perf_counter() < end:
            pass


def episode(lab: Path, attack: type[defence.Attack], max_put_hz: float,
            say: Callable[[str], None]) -> tuple[float, float, int]:
    """(ratio, bound, phases on) of `attack` on a secure episode of 3 rotations with
    `extra_agent` added, the router's put limit at `max_put_hz`."""
    config = lab / f"{attack.__name__}.toml"
    config.write_text(f'[security]\nenabled = true\ndir = "{lab / ROUTER_HOST}"\n'
                      f"max_put_hz = {max_put_hz}\n")
    endpoint = bus.free_endpoint().replace("tcp/", "tls/")
    launcher = subprocess.Popen(
        [sys.executable, "launch.py", "--sim", "--secure", "--config", str(config), "--listen",
         endpoint, "--out", str(lab / attack.__name__), "--quiet", "--timeout", "600",
         "--without", "rerun_bridge", "--add", "benchmarks.extra_agent", "--wait-for",
         "operator", *defence.ROTATIONS],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(launcher.stdout), daemon=True)
    reader.start()
    while not any(f"started {REMOTE}" in line for line in lines):
        if launcher.poll() is not None:
            raise RuntimeError(f"launch.py --secure failed:\n{''.join(lines)[-3000:]}")
        time.sleep(0.05)
    operator = bus.open_session(endpoint, "client", Security(enabled=True,
                                                             dir=str(lab / ROUTER_HOST)))
    clock, switched = defence.Ticks(operator), []
    remote = (Security(enabled=True, dir=str(lab / REMOTE_HOST)), REMOTE)
    say(f"flood: a secure episode, security.max_put_hz = {max_put_hz:g}, {attack.__name__} "
        f"on and off")
    with defence.on_and_off(attack, endpoint, switched, remote):
        held = operator.liveliness().declare_token(f"{keys.prefix('arm0')}/"
                                                   f"{keys.agent(security.OPERATOR)}")
        code = launcher.wait(900)
    reader.join(10)
    held.undeclare()
    operator.close()
    if code != 0:
        raise RuntimeError(f"launch.py --secure failed:\n{''.join(lines)[-3000:]}")
    return defence.slowdown(clock, switched)


def rates(say: Callable[[str], None]) -> dict[str, tuple[float, float, int]]:
    """name -> (ratio, bound, phases on) of a secure episode beside each attack (Flood and
    its peer Spin), with the router's put limit at its default. With none (0) the arm
    stalls: the 300k puts a second reach every agent that hears the key, and 10 minutes
    did not see the episode end."""
    with tempfile.TemporaryDirectory() as folder:
        lab = Path(folder)
        security.init(lab, ROUTER_HOST, [], {REMOTE_HOST: [REMOTE]})
        return {attack.__name__: episode(lab, attack, Security().max_put_hz, say)
                for attack in (Flood, Spin)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.flood",
                                description=__doc__.split("\n\n")[0])
    p.parse_args(argv)
    found = rates(lambda line: print(line, file=sys.stderr, flush=True))
    print(f"security.max_put_hz = {Security().max_put_hz:g}\n")
    print("| beside | ticks/s on over off | bound at 99% | phases on |")
    print("|---|---:|---:|---:|")
    for name, (ratio, bound, phases) in found.items():
        print(f"| {name} | {ratio:.3f} | {bound:.3f} | {phases} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
