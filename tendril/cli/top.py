"""`tendril top`: each live agent's CPU, memory, restarts and how far it is behind."""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from tendril.cli import HELP_FORMAT, UsageError
from tendril.cli.agents import list_agents
from tendril.messages import AgentInfo

HELP = """\
Every --interval seconds, each live agent of the arm as its info says (AgentInfo): its
host and pid, its process's CPU (percent of one core over the interval) and resident
memory, the messages waiting for it (how far it is behind), the payloads it dropped, and
how many times its launcher started it again. Composed agents share a process, and so its
CPU and memory. Until Ctrl-C, or --count refreshes.

    tendril top
    tendril top --interval 5 --connect tcp/192.168.1.10:7447
    tendril top --count 1                  one table, for a script
"""
CLEAR = "\x1b[H\x1b[2J"
"""A terminal's clear screen: a refresh replaces the table (not when piped)."""


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    t = verbs.add_parser("top", help="each live agent's CPU, memory, restarts, backlog",
                         parents=[network], description=HELP, formatter_class=HELP_FORMAT)
    t.add_argument("--interval", type=float, default=2.0,
                   help="seconds between refreshes (default: %(default)s)")
    t.add_argument("--count", type=int, help="stop after this many refreshes")
    t.set_defaults(run=_top, prepare=_prepare)


def _prepare(args: argparse.Namespace) -> None:
    if args.interval <= 0:
        raise UsageError(f"--interval is seconds, more than 0, not {args.interval:g}")


def table(now: list[AgentInfo], before: dict[tuple[str, int], tuple[float, float]],
          at: float) -> list[str]:
    """The rows of `now`, CPU from each process's `cpu_s` at `before[(host, pid)]` =
    (cpu_s, when)."""
    rows = [f"{'AGENT':<16} {'HOST':<14} {'PID':>7} {'CPU%':>6} {'RSS MB':>7} "
            f"{'BEHIND':>6} {'DROPPED':>7} {'RESTARTS':>8}"]
    for a in now:
        if a.pid < 0:
            rows.append(f"{a.name:<16} (live, no answer to its info query)")
            continue
        was = before.get((a.host, a.pid))
        cpu = "-" if was is None or at <= was[1] else \
            f"{100 * (a.cpu_s - was[0]) / (at - was[1]):.1f}"
        rows.append(f"{a.name:<16} {a.host[:14]:<14} {a.pid:>7} {cpu:>6} {a.rss_mb:>7.1f} "
                    f"{a.behind:>6} {a.dropped_payloads:>7} {a.restarts:>8}")
    return rows


def _top(session: zenoh.Session, args: argparse.Namespace) -> int:
    before: dict[tuple[str, int], tuple[float, float]] = {}
    shown = 0
    while args.count is None or shown < args.count:
        at = time.monotonic()
        agents = list_agents(session, args.arm, min(args.interval, 2.0))
        rows = table(agents, before, at) if agents else \
            [f"no live agents on arm {args.arm} at {args.connect}"]
        before = {(a.host, a.pid): (a.cpu_s, at) for a in agents if a.pid >= 0}
        clear = CLEAR if sys.stdout.isatty() else ("\n" if shown else "")
        print(clear + "\n".join(rows), flush=True)
        shown += 1
        if args.count is None or shown < args.count:
            time.sleep(max(args.interval - (time.monotonic() - at), 0.0))
    return 0
