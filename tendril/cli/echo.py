"""`tendril echo KEY`: the decoded messages of a key, one JSON line each."""

from __future__ import annotations

import argparse
import json

import zenoh

from tendril import keys
from tendril.cli import HELP_FORMAT, Lines, complete_keys, message_key, published
from tendril.messages import BadPayload, as_dict, decode

HELP = """\
Print every message published on KEY, decoded, as one JSON line: {"key": ..., the
message's fields}. KEY is relative to tendril/<arm>/ and may be a Zenoh key expression
(`*` one chunk, `**` any number); one that matches no key of the protocol is refused
(tendril keys lists them). A payload that is not its key's message is printed as
{"bad_payload": reason}.

    tendril echo motor/goal
    tendril echo 'pull/*' --count 5
    tendril echo '**' --duration 2
"""


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    e = verbs.add_parser("echo", help="print the decoded messages of a key", parents=[network],
                         description=HELP, formatter_class=HELP_FORMAT)
    key = e.add_argument("key", help="relative key expression, e.g. motor/goal or pull/*")
    key.completer = complete_keys  # argcomplete: the protocol's keys
    e.add_argument("--count", type=int, help="stop after this many messages")
    e.add_argument("--duration", type=float, help="stop after this many seconds")
    e.set_defaults(run=_echo, prepare=lambda args: published(args.key))


def _echo(session: zenoh.Session, args: argparse.Namespace) -> int:
    lines = Lines(args.count)

    def show(sample: zenoh.Sample) -> None:
        rel = str(sample.key_expr).removeprefix(keys.prefix(args.arm) + "/")
        key = message_key(rel)
        payload = sample.payload.to_bytes()
        try:
            body = as_dict(decode(key.message, payload)) if key else {"raw": payload.hex()}
        except BadPayload as e:
            body = {"bad_payload": str(e)}
        lines.say(json.dumps({"key": rel, **body}))

    sub = session.declare_subscriber(f"{keys.prefix(args.arm)}/{args.key}", show)
    lines.done.wait(args.duration)
    sub.undeclare()
    return 0
