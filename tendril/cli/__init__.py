"""The verbs of `tendril` (`python -m tendril`, tendril/__main__.py), one module each, and
what they share: the network flags, and the keys of the protocol a key expression names.
A verb module's `register(verbs, network)` adds its parser and sets its defaults: `run(session,
args) -> exit code`; optionally `prepare(args)`, its checks before any session opens
(UsageError), and `offline`, what it leaves out when no router answers."""

from __future__ import annotations

import argparse
import os
import sys
import threading

import zenoh

from tendril import keys

ARM = "arm0"
ENDPOINT = "tcp/127.0.0.1:7447"
HELP_FORMAT = argparse.RawDescriptionHelpFormatter
"""Every verb's description keeps its examples' lines."""

PROTOCOL = (*keys.ALL, *keys.EXPERIMENT_KEYS)
"""Every key with a message: an arm's, and an experiment's (under `tendril/<experiment>/`,
given as --arm)."""


class UsageError(ValueError):
    """Arguments a verb cannot act on; the text says why and what to give instead. A verb's
    `prepare(args)` raises it, checking its arguments (and `args.cfg`, the config loaded)
    before any session opens: exit 2."""


def reader_gone() -> None:
    """Stdout's reader has closed it (`tendril echo KEY | head`): stdout goes to the null
    device, so that nothing more written, nor the flush at exit, raises BrokenPipeError."""
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, sys.stdout.fileno())
    os.close(null)


class Lines:
    """A verb's output, printed from Zenoh's threads one line at a time until `count` lines
    (0 or None: no end) or until its reader closes the pipe; `done` is set then, and a
    line that comes after is not printed."""

    def __init__(self, count: int | None) -> None:
        self.count = count
        self.printed = 0
        self.done = threading.Event()
        self._lock = threading.Lock()

    def say(self, line: str) -> None:
        with self._lock:
            if self.done.is_set():
                return
            try:
                print(line, flush=True)
            except BrokenPipeError:  # in Zenoh's thread: the main one ends the verb
                reader_gone()
                self.done.set()
                return
            self.printed += 1
            if self.count and self.printed >= self.count:
                self.done.set()


def network_flags(parser: argparse.ArgumentParser, default: bool) -> None:
    """--arm, --connect, --config; `default` False for a verb's own copy (the `network`
    parser each verb's parser takes as a parent), so that they may come before or after the
    verb and one given before is kept."""
    unset = argparse.SUPPRESS
    parser.add_argument("--arm", default=ARM if default else unset,
                        help=f"arm name, or an experiment's name for its keys (default: {ARM})")
    parser.add_argument("--connect", default=ENDPOINT if default else unset, metavar="ENDPOINT",
                        help=f"Zenoh router endpoint (default: {ENDPOINT})")
    parser.add_argument("--config", default=None if default else unset, metavar="FILE",
                        help="TOML config; with security.enabled, join a secure router (tls/...) "
                        "as security.user from security.dir (docs/security.md)")


def key_expression(text: str) -> zenoh.KeyExpr:
    """`text` as a Zenoh key expression, or UsageError saying why Zenoh refuses it."""
    try:
        return zenoh.KeyExpr(text)
    except zenoh.ZError as e:
        reason = str(e).split(" at /")[0]
        raise UsageError(f"{text!r} is not a key expression ({reason}): give one such as "
                         "motor/goal, pull/* or ** (tendril keys lists the keys)") from None


def complete_keys(prefix: str, **_: object) -> list[str]:
    """Shell completion (argcomplete) of a key argument: the protocol's keys."""
    return [key.expr for key in PROTOCOL if key.expr.startswith(prefix)]


def matching(text: str) -> list[keys.Key]:
    """The keys of the protocol that the relative key expression `text` intersects;
    UsageError when there is none."""
    expr = key_expression(text)
    found = [key for key in PROTOCOL if zenoh.KeyExpr(key.expr).intersects(expr)]
    if found:
        return found
    relative = (f"; keys are relative to {keys.ROOT}/<arm>/ (the arm is --arm)"
                if text.startswith(f"{keys.ROOT}/") else "")
    raise UsageError(f"no key of the protocol matches {text!r}{relative}; the keys: "
                     f"{', '.join(key.expr for key in PROTOCOL)} (tendril keys shows their "
                     "messages)")


def published(text: str) -> list[keys.Key]:
    """The keys `text` intersects on which messages are published; UsageError when there
    is none, or only queryables' keys."""
    found = matching(text)
    topics = [key for key in found if not key.queryable]
    if not topics:
        raise UsageError(f"{text!r} is the key of a queryable ({', '.join(k.expr for k in found)}"
                         "): nothing is published on it (tendril keys lists the published keys)")
    return topics


def message_key(relative_key: str) -> keys.Key | None:
    """The key of the protocol that includes the concrete `relative_key`."""
    concrete = zenoh.KeyExpr(relative_key)
    return next((key for key in PROTOCOL if zenoh.KeyExpr(key.expr).includes(concrete)), None)
