"""The rate of a lockstep episode's ticks while a stranger on the network attacks it, against
the rate with the attack off, in the same episode; a part of `python -m benchmarks`
(docs/benchmarks.md, Defence). What the attacks must leave the same, byte for byte, is
tests/test_defence.py's; the rate is the wall clock's, which a loaded machine moves."""

from __future__ import annotations

import argparse
import contextlib
import itertools
import math
import multiprocessing
import statistics
import sys
import time
from collections.abc import Callable, Iterator

import msgpack
import scipy.stats

from benchmarks import lockstep
from tendril import bus, keys
from tendril.config import Security
from tendril.messages import Clock, MotorGoal, SimDisturb, Target, encode

RATE_TOLERANCE = 0.10
CONFIDENCE = 0.99
"""The attack misses the target when, at this confidence, it slows the ticks by more than
RATE_TOLERANCE."""
EXPLORATION_TICKS = 900
"""The rates are compared over the exploration (3 rotations of 100 steps of 3 ticks), whose
ticks all cost alike; the reaching's cost otherwise, so that which of on or off it fell
in weighed on their rates as much as the attack (seen: 0.88)."""

PHASE_S = 0.25
"""The attack is on for this long, then off for as long, all through the episode: each
phase with it on is compared with the phases with it off on either side, in the same
episode, so that the machine's load (other processes on 2 cores, which come and go over
seconds) weighs on both alike. Half a second gave 5 phases of each to compare, and a
median of them a CI run's machine moved by more than 10% (0.898 for a 30-byte message
every 0.1 s)."""


class Attack:
    """What a stranger sends: `send(client, i)` every `period_s` while the attack is on
    (from its start), and `switch(client, on)` when it turns on or off."""

    period_s = PHASE_S

    def send(self, client, i: int) -> None:
        pass

    def switch(self, client, on: bool) -> None:
        pass

    def close(self) -> None:
        """Take back what the attack left on the network."""


class FarTicks(Attack):
    """Goals of 100 mm for ticks 2^62 and on, a new tick every 20 ms: held, each would stay
    in the simulator's barrier for good, and every tick would look through them all."""

    period_s = 0.02

    def send(self, client, i: int) -> None:
        client.put(keys.MOTOR_GOAL.on("arm0"),
                   encode(MotorGoal(t=0.0, tick=2**62 + i, pull_mm=(100.0,) * 9)))


class FarClock(Attack):
    """`clock` of tick 2^62, which the launcher's stall check would take for the newest
    tick and then wait for in vain (the episode runs with `--stall 3`)."""

    period_s = 0.1

    def send(self, client, i: int) -> None:
        client.put(keys.CLOCK.on("arm0"), encode(Clock(t=0.0, tick=2**62)))


class StrayTokens(Attack):
    """Publisher tokens, on inputs of the simulator and of the arbiter, of agents that hold
    no `agents/<name>` token: "ghost"'s all through the episode, tick 0 included,
    "phantom"'s on and off. No stage may wait for either."""

    def __init__(self) -> None:
        self.held: dict[str, list] = {}

    def declare(self, client, agent: str) -> None:
        self.held[agent] = [client.liveliness().declare_token(
            f"{keys.prefix('arm0')}/agents/{agent}/pub/{key}")
            for key in (keys.MOTOR_GOAL.expr, keys.pull(agent).expr)]

    def undeclare(self, agent: str) -> None:
        for token in self.held.pop(agent, []):
            token.undeclare()

    def switch(self, client, on: bool) -> None:
        if "ghost" not in self.held:
            self.declare(client, "ghost")
        if on:
            self.declare(client, "phantom")
        else:
            self.undeclare("phantom")

    def close(self) -> None:
        for agent in list(self.held):
            self.undeclare(agent)


class BigPayload(Attack):
    """A 10 MB resist/mode: a valid map whose `mode`, unpacked, would be quoted whole into
    the decode error's log line."""

    def __init__(self) -> None:
        self.payload = msgpack.packb({"t": 0.0, "tick": 5, "mode": "x" * 10_000_000,
                                      "restore_mm": 0.0})

    def send(self, client, i: int) -> None:
        client.put(keys.RESIST_MODE.on("arm0"), self.payload)


class ManyTargets(Attack):
    """A disturbance of 200 000 targets (9 MB): a world the simulator would take seconds to
    decode and then to step."""

    def __init__(self) -> None:
        self.payload = encode(SimDisturb(tendon_offset_mm=(0.0,) * 9, targets=tuple(
            Target(center_mm=(float(i % 1000), 0.0, 300.0), radius_mm=10.0)
            for i in range(200_000))))

    def send(self, client, i: int) -> None:
        client.put(keys.SIM_DISTURB.on("arm0"), self.payload)


ATTACKS: dict[str, tuple[Callable[[], Attack], str, str]] = {
    "far_tick": (FarTicks, "sim", "more than arbiter.lockstep_window ticks after"),
    "far_clock": (FarClock, "", ""),
    "stray_token": (StrayTokens, "", ""),
    "10_MB": (BigPayload, "resist", "bytes, above network.max_payload_bytes (65536)"),
    "200k_targets": (ManyTargets, "sim", "bytes, above network.max_payload_bytes (65536)"),
}
"""Each attack, the agent that must say it dropped it, and what it says."""


class Ticks:
    """(wall time, tick) of every `clock` heard."""

    def __init__(self, client) -> None:
        self.heard: list[tuple[float, int]] = []
        self.subscriber = client.declare_subscriber(keys.CLOCK.on("arm0"), self.hear)

    def hear(self, sample) -> None:
        tick = msgpack.unpackb(sample.payload.to_bytes())["tick"]
        if tick < 2**62:  # not the FarClock attack's
            self.heard.append((time.monotonic(), tick))

    def tick_at(self, at: float) -> int:
        """The newest tick heard by `at`."""
        return max((tick for t, tick in self.heard if t <= at), default=0)


def stranger(make: Callable[[], Attack], endpoint: str, stop, switches,
             identity: tuple[Security, str] | None = None) -> None:
    """The stranger's process: its own session on the router (in secure mode, as `identity`:
    its machine's folder and its user), the attack `make()` on, then off, each for
    PHASE_S, over and over until `stop`; (when, on) of each switch goes to `switches`."""
    secure, user = identity or (None, "")
    attack, client = make(), bus.open_session(endpoint, "client", secure, user)
    i, on = 0, True
    while not stop.is_set():
        attack.switch(client, on)
        switches.put((time.monotonic(), on))  # CLOCK_MONOTONIC: one clock for all processes
        end = time.monotonic() + PHASE_S
        while (now := time.monotonic()) < end and not stop.is_set():
            if on:
                attack.send(client, i)
                i += 1
            stop.wait(min(attack.period_s, end - now))
        on = not on
    attack.close()
    client.close()
    switches.put(None)


@contextlib.contextmanager
def on_and_off(make: Callable[[], Attack], endpoint: str, switched: list[tuple[float, bool]],
               identity: tuple[Security, str] | None = None) -> Iterator[None]:
    """The attack, on and off, from a process of its own for as long as the block runs, as
    a stranger's would be: its puts of megabytes share no interpreter with the router and
    the listeners of this test's process (a CI run beside them gave 0.66 of the rate off
    for 200k_targets, where runs here give 0.95 to 1.16); `switched` gets its switches.
    The block runs once the attack is on: a stranger's process that a loaded machine starts
    late would otherwise miss a short episode."""
    context = multiprocessing.get_context("spawn")  # no fork of a process running Zenoh
    stop, switches = context.Event(), context.Queue()
    process = context.Process(target=stranger,
                              args=(make, endpoint, stop, switches, identity))
    process.start()
    try:
        switched.append(switches.get(timeout=60))
        yield
    finally:
        stop.set()
        switched.extend(iter(lambda: switches.get(timeout=30), None))
        process.join(10)
        assert process.exitcode == 0, process.exitcode


def slowdown(clock: Ticks, switched: list[tuple[float, bool]]) -> tuple[float, float, int]:
    """The rate of ticks with the attack on over the rate with it off, while the episode
    explored (its first clock to that of EXPLORATION_TICKS), as (its geometric mean, the
    upper bound of that at CONFIDENCE, the phases on): each phase on against the mean of
    the phases off on either side, their log ratios taken as a Student-t sample. 40 runs
    of these attacks, 30 of them beside a load that comes and goes (two processes busy,
    then idle, for 0.2 to 2 s at random), gave means of 0.905 to 1.08 and bounds of 0.985
    and up, on 7 to 16 phases; a stranger that spun a core all through each phase on gave
    0.74 to 0.86, its bound under 0.9 alone on the machine and up to 0.97 beside the load."""
    first = clock.heard[0][0]
    last = min((t for t, tick in clock.heard if tick >= EXPLORATION_TICKS),
               default=clock.heard[-1][0])
    phases = [(on, (clock.tick_at(end) - clock.tick_at(start)) / (end - start))
              for (start, on), (end, _) in itertools.pairwise([*switched, (math.inf, False)])
              if first <= start and end <= last]
    logs = [math.log(rate / statistics.mean(phases[j][1] for j in (i - 1, i + 1)
                                            if 0 <= j < len(phases)))
            for i, (on, rate) in enumerate(phases) if on]
    mean, n = statistics.mean(logs), len(logs)
    bound = mean + scipy.stats.t.ppf(CONFIDENCE, n - 1) * statistics.stdev(logs) / math.sqrt(n)
    return math.exp(mean), math.exp(bound), n


ROTATIONS = ("--set", "controller.rotations=3")
"""900 ticks of exploration (EXPLORATION_TICKS), then the reaching: about 10 s of ticks."""


def rates(endpoint: str, say: Callable[[str], None]) -> list[tuple[str, float, float, int]]:
    """(attack, ratio, its bound at CONFIDENCE, phases on) of each attack's episode on the
    router at `endpoint` (a client session of its own hears the clock): each attack of
    ATTACKS from a process of its own (`on_and_off`), all through a 3-rotation episode of
    one process per agent, compared phase by phase (`slowdown`)."""
    client = bus.open_session(endpoint, "client")
    found = []
    try:
        for name in ATTACKS:
            say(f"defence: an episode with the {name} attack on and off")
            clock, switched = Ticks(client), []
            with on_and_off(ATTACKS[name][0], endpoint, switched):
                lockstep.episode(endpoint, "--without", "rerun_bridge", *ROTATIONS, "--stall",
                                 "3")
            clock.subscriber.undeclare()
            found.append((name, *slowdown(clock, switched)))
    finally:
        client.close()
    return found


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.defence",
                                description=__doc__.split("\n\n")[0])
    p.parse_args(argv)
    endpoint = bus.free_endpoint()
    router = bus.open_router(endpoint)
    try:
        found = rates(endpoint, lambda line: print(line, file=sys.stderr, flush=True))
    finally:
        router.close()
    print("| attack | ticks/s on over off | bound at 99% | phases on | target |")
    print("|---|---:|---:|---:|---|")
    for name, ratio, bound, phases in found:
        verdict = "met" if bound >= 1.0 - RATE_TOLERANCE else "missed"
        print(f"| {name} | {ratio:.3f} | {bound:.3f} | {phases} | bound >= "
              f"{1.0 - RATE_TOLERANCE:.2f}: {verdict} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
