"""`tendril pub KEY JSON`: publish a message given as JSON, checked as any receiver checks it."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import msgspec
import zenoh

from tendril import keys
from tendril.cli import HELP_FORMAT, UsageError, complete_keys, key_expression, published
from tendril.messages import BadPayload, Message, as_dict, decode, encode

HELP = """\
Publish on KEY the message given as JSON: an object of the key's message's fields
(tendril keys shows them); `t` is the time of sending and `tick` -1 unless given, every
other field is required. It is checked as every receiver checks a payload
(docs/protocol.md, Transport): a message a receiver would drop is refused, with the
reason, and nothing is sent. KEY is one concrete key (pull/wiggle, not pull/*), not a
queryable's. Each message sent is printed. Agents take some keys only from their own
publishers (the arbiter's inputs, in lockstep): pub just publishes.

    tendril pub phase '{"phase": "reach"}'
    tendril pub resist/mode '{"mode": "constant", "restore_mm": 2}'
    tendril pub pull/wiggle '{"pull_mm": [1, 0, 0, 0, 0, 0, 0, 0, 0]}' --count 50 --rate 10
"""


def register(verbs: argparse._SubParsersAction, network: argparse.ArgumentParser) -> None:
    p = verbs.add_parser("pub", help="publish a message given as JSON", parents=[network],
                         description=HELP, formatter_class=HELP_FORMAT)
    key = p.add_argument("key", help="relative concrete key, e.g. phase or pull/wiggle")
    key.completer = complete_keys  # argcomplete: the protocol's keys
    p.add_argument("message", metavar="JSON", help="the message's fields as a JSON object")
    p.add_argument("--count", type=int, default=1,
                   help="how many times to send it, 0 until Ctrl-C (default: %(default)s)")
    p.add_argument("--rate", type=float, default=1.0, metavar="HZ",
                   help="messages a second when sending more than one (default: %(default)s)")
    p.set_defaults(run=_pub, prepare=_prepare)


def _prepare(args: argparse.Namespace) -> None:
    """The key (args.topic) and the fields (args.fields), checked: UsageError if not a
    concrete published key, or not its message, or above the payload bound."""
    if "*" in str(key_expression(args.key)):
        raise UsageError(f"pub takes one concrete key, not the expression {args.key!r} (e.g. "
                         "pull/wiggle for pull/*)")
    if args.count < 0:
        raise UsageError(f"--count is how many messages, 0 for until Ctrl-C, not {args.count}")
    if args.rate <= 0:
        raise UsageError(f"--rate is messages a second, more than 0, not {args.rate:g}")
    args.topic = published(args.key)[0]
    try:
        args.fields = json.loads(args.message)
    except json.JSONDecodeError as e:
        raise UsageError(f"the message is not JSON ({e}): give an object of "
                         f"{args.topic.message.__name__}'s fields (tendril keys {args.key})"
                         ) from None
    if not isinstance(args.fields, dict):
        raise UsageError(f"the message must be a JSON object of {args.topic.message.__name__}'s "
                         f"fields, not {args.message} (tendril keys {args.key})")
    size = len(encode(_message(args.topic, args.fields)))
    limit = args.cfg.network.max_payload_bytes
    if size > limit:
        raise UsageError(f"the message is {size} bytes, above network.max_payload_bytes ({limit}) "
                         "that every receiver drops; nothing sent")


def _message(topic: keys.Key, fields: dict[str, Any]) -> Message:
    """The message of `topic` with `fields`, `t` now and `tick` -1 unless given, decoded from
    their msgpack map as any receiver decodes a payload."""
    try:
        return decode(topic.message, msgspec.msgpack.encode({"t": time.time(), "tick": -1,
                                                             **fields}))
    except BadPayload as e:
        raise UsageError(f"{e}; nothing sent (tendril keys {topic.expr} shows its fields)"
                         ) from None


def _pub(session: zenoh.Session, args: argparse.Namespace) -> int:
    full_key = f"{keys.prefix(args.arm)}/{args.key}"
    publisher = session.declare_publisher(full_key,
                                          congestion_control=zenoh.CongestionControl.BLOCK)
    start = time.monotonic()
    sent = 0
    while not args.count or sent < args.count:
        time.sleep(max(0.0, start + sent / args.rate - time.monotonic()))
        msg = _message(args.topic, args.fields)
        publisher.put(encode(msg))
        sent += 1
        print(f"sent on {full_key}: {json.dumps(as_dict(msg))}", flush=True)
    _flush(session, full_key)
    publisher.undeclare()
    return 0


def _flush(session: zenoh.Session, full_key: str) -> None:
    """Wait until the router has what was put on `full_key`: a query there, which no
    queryable answers (pub takes no queryable's key), comes back from the router once it
    has had the puts before it on the same route, so they have left before the session
    closes."""
    for _ in session.get(full_key, timeout=5.0):
        pass
