"""`tendril record` and `tendril replay`: the arm's network to an MCAP file and back
(tendril.recording)."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

import zenoh

from tendril import keys, recording
from tendril.cli import HELP_FORMAT, UsageError, published
from tendril.files import DiskError

RECORD_HELP = """\
Record every message put on the arm's keys (or on KEY...) into an MCAP file, with the time
each was heard, until Ctrl-C, SIGTERM, SIGHUP or --duration (each closes the file whole; a
file cut by SIGKILL or a power loss replays to its last whole chunk, at most a second
short): one channel per key, the protocol's messages as JSON with their schemas, which
Foxglove and Rerun show; anything else as the msgpack it came as. Every message replays
byte for byte. Queries and their replies (knowledge/best, agents/*/info) are not
recorded. A launcher records its own episodes with `launch.py --record`, the run's config
in the file.

    tendril record                               every key, into recording-<time>.mcap
    tendril record sensor/proximity motor/state -o bench.mcap --duration 60
"""
REPLAY_HELP = """\
Put the messages of a recording on the arm's keys again, at the pace they were heard
(--speed 2 twice as fast, 0 as fast as it can), all of them or those of KEY...: e.g. a
hardware run's sensors into behaviours that changed. The messages are the recorded bytes,
with their recorded `t` and `tick`; agents in lockstep take a replayed message of a tick
only if they have not moved past it. To re-drive the behaviours of a recorded lockstep
episode tick by tick, replay it in the simulator's place: launch.py --sim --replay FILE.

    tendril replay bench.mcap
    tendril replay bench.mcap --keys sensor/proximity,motor/state --speed 0.5
"""


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    r = verbs.add_parser("record", help="record the arm's keys into an MCAP file",
                         parents=[network], description=RECORD_HELP, formatter_class=HELP_FORMAT)
    r.add_argument("keys", nargs="*", metavar="KEY", help="relative key expressions (default: all)")
    r.add_argument("-o", "--out", type=Path, metavar="FILE",
                   help="the MCAP file (default: recording-<date>-<time>.mcap)")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    r.set_defaults(run=_record, prepare=_prepare_record)
    p = verbs.add_parser("replay", help="put a recording's messages on the arm's keys again",
                         parents=[network], description=REPLAY_HELP, formatter_class=HELP_FORMAT)
    p.add_argument("file", type=Path, help="an MCAP recording (tendril record, launch.py --record)")
    p.add_argument("--keys", metavar="KEYS", help="only these relative key expressions "
                   "(comma-separated; default: every recorded key)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="the recorded pace times this; 0 as fast as it can (default: %(default)s)")
    p.set_defaults(run=_replay, prepare=_prepare_replay)


def _prepare_record(args: argparse.Namespace) -> None:
    for expr in args.keys:
        published(expr)
    args.out = args.out or Path(time.strftime("recording-%Y%m%d-%H%M%S.mcap"))
    if args.out.exists():
        raise UsageError(f"{args.out} exists: give another file with -o")


def _record(session: zenoh.Session, args: argparse.Namespace) -> int:
    for sig in (signal.SIGTERM, signal.SIGHUP):  # kill, timeout, systemd, a closed terminal
        signal.signal(sig, _interrupt)
    try:
        recorder = recording.Recorder(session, args.arm, args.out, args.cfg,
                                      args.keys or ("**",))
        print(f"recording arm {args.arm} into {args.out}; Ctrl-C stops", flush=True)
        try:
            time.sleep(args.duration) if args.duration else _until_interrupted()
        except KeyboardInterrupt:
            pass
        finally:
            recorder.close()
    except DiskError as e:
        print(f"tendril: {e}", file=sys.stderr)
        return 1
    n = len(recorder.counts)
    print(f"recorded {recorder.counts.total()} messages on {n} key{'s' * (n != 1)}"
          f" ({recorder.raw.total()} as msgpack: not a valid message of their key)"
          * bool(recorder.counts) + f" -> {args.out}")
    return 0


def _interrupt(*_: object) -> None:
    """SIGTERM and SIGHUP stop the recording as Ctrl-C does: the file closed whole."""
    raise KeyboardInterrupt


def _until_interrupted() -> None:
    """Until Ctrl-C."""
    while True:
        time.sleep(3600)


def _prepare_replay(args: argparse.Namespace) -> None:
    args.exprs = [e.strip() for e in args.keys.split(",") if e.strip()] if args.keys else None
    for expr in args.exprs or ():
        published(expr)
    if args.speed < 0:
        raise UsageError(f"--speed is a factor of the recorded pace, 0 or more, not {args.speed}")
    if not args.file.exists():
        raise UsageError(f"no recording {args.file}")


def _replay(session: zenoh.Session, args: argparse.Namespace) -> int:
    """Each message at its recorded time after the first, divided by --speed."""
    start = first = None
    sent = 0
    prefix = keys.prefix(args.arm)
    try:
        for message in recording.read(args.file, args.exprs):
            now = time.monotonic()
            start, first = start or now, first or message.log_time_ns
            if args.speed:
                due = start + (message.log_time_ns - first) / 1e9 / args.speed
                time.sleep(max(due - now, 0.0))
            session.put(f"{prefix}/{message.key}", message.payload)
            sent += 1
    except recording.RecordingError as e:
        print(f"tendril: {e} (after {sent} messages)", file=sys.stderr)
        return 1
    took = time.monotonic() - start if start is not None else 0.0
    print(f"replayed {sent} messages of {args.file} on arm {args.arm} in {took:.1f} s")
    return 0
