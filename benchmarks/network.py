"""Hops across processes: the Agent base's against raw zenoh-python's, side by side, each
timed from a pinger through a chain of relay processes and back (docs/benchmarks.md, Hop
and Realtime chain)."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

import numpy as np
import zenoh

from benchmarks.relay import RELAY_ENV
from tendril import bus, keys
from tendril.messages import MOTORS, MotorGoal, encode

ROUNDS = 6
START_S = 30.0


@dataclass(frozen=True)
class Latency:
    """Round trips, in microseconds."""

    samples_us: np.ndarray

    @property
    def p50_us(self) -> float:
        return float(np.percentile(self.samples_us, 50))

    @property
    def p99_us(self) -> float:
        return float(np.percentile(self.samples_us, 99))


class Pinger:
    """Puts on `first`, waits for the same count to come back on `last`."""

    def __init__(self, session: zenoh.Session, first: str, last: str) -> None:
        self.back: queue.SimpleQueue = queue.SimpleQueue()
        self.publisher = session.declare_publisher(
            first, congestion_control=zenoh.CongestionControl.BLOCK)
        self.subscriber = session.declare_subscriber(last, zenoh.handlers.Callback(
            lambda _: self.back.put(time.perf_counter()), indirect=False))
        self.payload = encode(MotorGoal(t=1.0, pull_mm=(1.5,) * MOTORS))

    def ping(self, count: int, timeout_s: float = 5.0) -> list[float]:
        times = []
        for _ in range(count):
            sent = time.perf_counter()
            self.publisher.put(self.payload)
            times.append((self.back.get(timeout=timeout_s) - sent) * 1e6)
        return times

    def ready(self, timeout_s: float = START_S) -> None:
        """Until a ping comes back: every relay of the chain is live and linked."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.publisher.put(self.payload)
            try:
                self.back.get(timeout=0.5)
            except queue.Empty:
                continue
            time.sleep(0.5)  # the answers to earlier tries come in, and are let go
            while not self.back.empty():
                self.back.get_nowait()
            return
        raise RuntimeError(f"the relays did not answer within {timeout_s:g} s; run them by "
                           f"hand to see why")


@contextmanager
def chains(endpoint: str, length: int) -> Iterator[tuple[Pinger, Pinger]]:
    """(Agent-base pinger, raw pinger), each at the head of `length` relay processes: a
    pinger in this process puts a MotorGoal on the chain's first key and times its return
    from the last. One relay is a hop there and back; four are the realtime chain of a
    reading to a goal (circumnutation, bend, resist, arbiter) and, with the pinger, a ring
    of the lockstep's five processes. The Agent chain (benchmarks/relay.py) and the raw one
    (benchmarks/raw_relay.py) run at the same time, on one router."""
    with ExitStack() as stack, tempfile.TemporaryDirectory() as run_dir:
        session = bus.open_session(endpoint)
        stack.callback(session.close)
        procs = []
        for i in range(length):
            env = {**os.environ, RELAY_ENV: f"bench/{i},bench/{i + 1}"}
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "benchmarks.relay", "--arm", "agentchain", "--name",
                 f"relay{i}", "--connect", endpoint, "--run-dir", run_dir,
                 "--log-level", "WARNING"], env=env, stdout=subprocess.DEVNULL))
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "benchmarks.raw_relay", endpoint,
                 f"rawchain/bench/{i}", f"rawchain/bench/{i + 1}"], stdout=subprocess.DEVNULL))
        for proc in procs:
            stack.callback(_stop, proc)
        agent = Pinger(session, f"{keys.prefix('agentchain')}/bench/0",
                       f"{keys.prefix('agentchain')}/bench/{length}")
        raw = Pinger(session, "rawchain/bench/0", f"rawchain/bench/{length}")
        agent.ready()
        raw.ready()
        yield agent, raw


def side_by_side(agent: Pinger, raw: Pinger, count: int) -> tuple[Latency, Latency]:
    """`count` round trips of each, in ROUNDS alternate rounds after a warm-up, so that the
    machine's load falls on both."""
    agent.ping(100)
    raw.ping(100)
    a, r = [], []
    for _ in range(ROUNDS):
        a += agent.ping(count // ROUNDS)
        r += raw.ping(count // ROUNDS)
    return Latency(np.array(a)), Latency(np.array(r))


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
