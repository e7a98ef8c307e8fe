"""`tendril hz KEY`: the rate of a key's messages, their intervals, and each publisher's rate."""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import threading
import time
from collections import Counter, deque

import zenoh

from tendril import keys
from tendril.cli import HELP_FORMAT, UsageError, complete_keys, published
from tendril.lockstep import publisher

HELP = """\
Print once a second the rate of the messages on KEY over the last --window seconds, the
intervals between them (min, mean, max and standard deviation), and the rate of each
publisher: the agent a message's attachment names (every agent's message carries its
name, in lockstep as `<agent>#<seq>#<total>`), or ? for a message that names none (a
tool's, such as `tendril pub`), shown with the agents that hold a publisher token of the
key. With a wildcard KEY each publisher's rate is given per key.

    tendril hz sensor/proximity
    tendril hz 'pull/*' --window 5
    tendril hz motor/goal --count 100      stop after 100 messages
"""
UNNAMED = "?"
"""The publisher of a message whose attachment names no source."""


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    h = verbs.add_parser("hz", help="print the message rate of a key once a second",
                         parents=[network], description=HELP, formatter_class=HELP_FORMAT)
    key = h.add_argument("key", help="relative key expression, e.g. sensor/proximity or pull/*")
    key.completer = complete_keys  # argcomplete: the protocol's keys
    h.add_argument("--window", type=float, default=2.0,
                   help="averaging window in seconds (default: %(default)s)")
    h.add_argument("--count", type=int, help="stop after this many messages")
    h.add_argument("--duration", type=float, help="stop after this many seconds")
    h.set_defaults(run=_hz, prepare=_prepare)


def _prepare(args: argparse.Namespace) -> None:
    if args.window <= 0:
        raise UsageError(f"--window is seconds, more than 0, not {args.window:g}")
    args.topics = published(args.key)


Arrival = tuple[float, str, str]
"""When a message came (monotonic seconds), its publisher, its relative key."""


class _LivePublishers:
    """The agents holding a publisher token (keys.publisher_token) of each key of `topics`,
    as their liveliness tokens come and go."""

    def __init__(self, session: zenoh.Session, arm: str, topics: list[keys.Key]) -> None:
        self._prefix = keys.prefix(arm) + "/"
        self._lock = threading.Lock()
        self._held: set[tuple[str, str]] = set()
        self._subscribers = [
            session.liveliness().declare_subscriber(
                self._prefix + keys.publisher_token("*", key), self._change, history=True)
            for key in topics]

    def _change(self, sample: zenoh.Sample) -> None:
        _, agent, _, key = str(sample.key_expr).removeprefix(self._prefix).split("/", 3)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._held.add((agent, key))
            else:
                self._held.discard((agent, key))

    def on(self, key: str) -> list[str]:
        """The agents live on the relative `key`."""
        with self._lock:
            return sorted(agent for agent, held in self._held if held == key)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def _hz(session: zenoh.Session, args: argparse.Namespace) -> int:
    prefix = keys.prefix(args.arm) + "/"
    heard: deque[Arrival] = deque()
    lock = threading.Lock()
    done = threading.Event()
    count = 0

    def arrive(sample: zenoh.Sample) -> None:
        nonlocal count
        attachment = sample.attachment
        agent = publisher(attachment.to_bytes() if attachment is not None else None)
        with lock:
            heard.append((time.monotonic(), agent or UNNAMED,
                          str(sample.key_expr).removeprefix(prefix)))
            count += 1
            if args.count and count >= args.count:
                done.set()

    live = _LivePublishers(session, args.arm, args.topics)
    subscriber = session.declare_subscriber(prefix + args.key, arrive)
    started = time.monotonic()
    end = started + (args.duration or math.inf)
    next_line = started + 1.0
    try:
        while True:
            stopped = done.wait(max(0.0, min(next_line, end) - time.monotonic()))
            now = time.monotonic()
            with lock:
                while heard and now - heard[0][0] > args.window:
                    heard.popleft()
                recent = list(heard)
            for line in _report(args.key, recent, min(args.window, now - started), live):
                print(line, flush=True)
            if stopped or now >= end:
                return 0
            next_line += 1.0
    finally:
        subscriber.undeclare()
        live.close()


def _report(expr: str, heard: list[Arrival], span_s: float, live: _LivePublishers) -> list[str]:
    """The rate line of `expr` and a line per publisher, of the messages `heard` in the
    last `span_s` seconds."""
    times = [t for t, _, _ in heard]
    line = (f"{expr}: {len(times) / span_s:.1f} Hz over the last {span_s:.3g} s "
            f"({len(times)} message{'' if len(times) == 1 else 's'}")
    if len(times) > 1:
        gaps = [(b - a) * 1e3 for a, b in itertools.pairwise(times)]
        line += (f"; intervals min {min(gaps):.1f}, mean {statistics.fmean(gaps):.1f}, "
                 f"max {max(gaps):.1f}, std {statistics.pstdev(gaps):.1f} ms")
    lines = [line + ")"]
    wildcard = "*" in expr
    for (source, key), count in sorted(Counter((s, k) for _, s, k in heard).items()):
        label = source + f" on {key}" * wildcard
        if source == UNNAMED:
            label += f" (no source attached; live publishers: {', '.join(live.on(key)) or '-'})"
        lines.append(f"    {label}: {count / span_s:.1f} Hz")
    return lines
