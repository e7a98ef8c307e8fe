"""`tendril logs`: every agent's log of a run merged in time, or followed live."""

from __future__ import annotations

import argparse
import datetime
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh

from tendril import keys
from tendril.cli import HELP_FORMAT, Lines, UsageError
from tendril.messages import BadPayload, Log, decode
from tendril.runs import RUNS, find_runs

HELP = """\
Every agent's log lines of a run folder (its logs/*.log, each episode's in turn), merged in
the order of their times, each as `HH:MM:SS.mmm AGENT LEVEL message`; by default the newest
run under runs/. With -f, the lines the agents publish on log/<agent> as they come, from
the router (no files needed: an agent on another machine too), until Ctrl-C.

    tendril logs                                   the newest run's
    tendril logs runs/20261224-101500-sim --agent sim,reach
    tendril logs --grep 'estop|waiting' --since 10:15
    tendril logs -f --since 5m                     live (and --since filters what comes)

--since takes a time of day (HH:MM or HH:MM:SS, today) or a span back from now (30s, 5m,
2h); a file's lines carry their time of day only, so a run across midnight sorts by it.
"""
LINE = re.compile(r"(\d\d:\d\d:\d\d\.\d{3}) (DEBUG|INFO|WARNING|ERROR|CRITICAL) (.*)")
"""A log line as the launcher keeps it (tendril.runtime.setup_logging)."""
NAMED = re.compile(r"([A-Za-z0-9_]+): (.*)")
"""In a composed process's log, a line's message begins with its agent's name."""
CLOCK = "%H:%M:%S.%f"
"""A line's time of day, cut to milliseconds ([:12])."""
SPAN = re.compile(r"(\d+(?:\.\d+)?)(s|m|h)")
UNIT_S = {"s": 1.0, "m": 60.0, "h": 3600.0}


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    g = verbs.add_parser("logs", help="every agent's log merged in time, or followed live (-f)",
                         parents=[network], description=HELP, formatter_class=HELP_FORMAT)
    g.add_argument("folder", nargs="?", type=Path, metavar="RUN_DIR",
                   help="a run folder (default: the newest under runs/)")
    g.add_argument("-f", "--follow", action="store_true",
                   help="follow the agents' lines live, from the router")
    g.add_argument("--agent", metavar="NAMES", help="only these agents (comma-separated)")
    g.add_argument("--grep", metavar="REGEX", help="only the lines this matches")
    g.add_argument("--since", metavar="WHEN",
                   help="only lines from then on: HH:MM[:SS] today, or 30s, 5m, 2h ago")
    g.add_argument("--count", type=int, help="-f: stop after this many lines")
    g.set_defaults(run=_logs, prepare=_prepare)


@dataclass(frozen=True)
class Line:
    at: str
    """HH:MM:SS.mmm"""
    agent: str
    level: str
    text: str

    def __str__(self) -> str:
        return f"{self.at} {self.agent} {self.level} {self.text}"


def _prepare(args: argparse.Namespace) -> None:
    args.network = args.follow
    try:
        args.pattern = re.compile(args.grep) if args.grep else None
    except re.error as e:
        raise UsageError(f"--grep {args.grep!r}: not a regular expression ({e})") from None
    args.agents = set(args.agent.split(",")) if args.agent else None
    args.since_at = since(args.since, datetime.datetime.now()).strftime(CLOCK)[:12] \
        if args.since else None
    if not args.follow:
        args.folder = args.folder or newest_run()
        if not any(args.folder.glob("logs/*.log")) and \
                not any(args.folder.glob("*/logs/*.log")):
            raise UsageError(f"{args.folder} holds no logs/*.log: give a run folder (python -m "
                             "tendril.runs lists them)")


def since(text: str, now: datetime.datetime) -> datetime.datetime:
    """When --since `text` is: a time of day today, or a span back from `now`."""
    if span := SPAN.fullmatch(text):
        return now - datetime.timedelta(seconds=float(span[1]) * UNIT_S[span[2]])
    for pattern in ("%H:%M:%S", "%H:%M"):
        try:
            clock = datetime.datetime.strptime(text, pattern).time()
        except ValueError:
            continue
        return datetime.datetime.combine(now.date(), clock)
    raise UsageError(f"--since {text!r}: a time of day (10:15 or 10:15:30) or a span back from "
                     "now (30s, 5m, 2h)")


def newest_run() -> Path:
    runs = find_runs(RUNS)
    if not runs:
        raise UsageError(f"no run folder under {RUNS}/: give one (tendril logs RUN_DIR)")
    return runs[-1].path


def read_log(path: Path) -> Iterator[Line]:
    """The lines of one agent's (or a composed process's) log file; a line that is not a
    log record (a traceback's) goes with the record before it."""
    composed = path.stem == "composed"
    last = Line("00:00:00.000", path.stem, "INFO", "")
    for raw in path.read_text(errors="replace").splitlines():
        if record := LINE.fullmatch(raw):
            at, level, text = record.groups()
            agent = path.stem
            if composed and (named := NAMED.fullmatch(text)):
                agent, text = named.groups()
            last = Line(at, agent, level, text)
        else:
            last = Line(last.at, last.agent, last.level, raw)
        yield last


def merged(run: Path) -> Iterator[Line]:
    """Each episode's log lines in order of their times (a stable sort: one file's lines
    of the same millisecond keep their order), episode after episode."""
    folders = sorted(p.parent for p in run.glob("*/logs")) or [run]
    for folder in folders:
        lines = [line for path in sorted(folder.glob("logs/*.log")) for line in read_log(path)]
        yield from sorted(lines, key=lambda line: line.at)


def wanted(line: Line, args: argparse.Namespace) -> bool:
    return ((args.agents is None or line.agent in args.agents)
            and (args.since_at is None or line.at >= args.since_at)
            and (args.pattern is None or args.pattern.search(str(line)) is not None))


def _logs(session: zenoh.Session | None, args: argparse.Namespace) -> int:
    if not args.follow:
        for line in merged(args.folder):
            if wanted(line, args):
                print(line)
        return 0
    return _follow(session, args)


def _follow(session: zenoh.Session, args: argparse.Namespace) -> int:
    lines = Lines(args.count)

    def heard(sample: zenoh.Sample) -> None:
        try:
            log = decode(Log, sample.payload.to_bytes())
        except BadPayload:
            return
        at = datetime.datetime.fromtimestamp(log.t).strftime(CLOCK)[:12]
        line = Line(at, str(sample.key_expr).rsplit("/", 1)[-1], log.level, log.msg)
        if wanted(line, args):
            lines.say(str(line))

    subscriber = session.declare_subscriber(keys.LOG_ANY.on(args.arm), heard)
    try:
        while not lines.done.wait(0.2):
            pass
    finally:
        subscriber.undeclare()
    return 0
