"""One raw zenoh-python process of a traffic replay (benchmarks/traffic.py; docs/benchmarks.md,
Raw replay): an agent's subscriptions and puts, and nothing else.

    python -m benchmarks.raw_stage ENDPOINT SPEC NAME"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import zenoh

from tendril import bus

PREFIX = "rawbench"


def main() -> None:
    """Replay agent NAME's traffic of SPEC (its file from benchmarks/traffic.py) on the router
    at ENDPOINT. It puts its messages of a tick once it has heard what its agent waited for
    in that tick (the simulator's of tick n+1 once it has heard tick n's), from Zenoh's own
    thread; the simulator starts at `rawbench/go` and, after its last tick, prints the ticks
    per second."""
    endpoint, spec_path, name = sys.argv[1:4]
    spec = msgpack.unpackb(Path(spec_path).read_bytes(), strict_map_key=False)
    session = bus.open_session(endpoint)
    block = zenoh.CongestionControl.BLOCK
    outputs = {int(t): msgs for t, msgs in spec["outputs"].items()}
    needs = {int(t): Counter(n) for t, n in spec["needs"].items()}
    lag, last = spec["lag"], spec["ticks"]
    publishers = {key: session.declare_publisher(f"{PREFIX}/{key}", congestion_control=block)
                  for msgs in outputs.values() for key, _, _ in msgs}
    lock = threading.Lock()
    got: dict[int, Counter] = {}
    fired = [-1 - lag]
    started = [0.0]
    done = threading.Event()

    def fire(tick: int) -> None:
        for key, size, attachment in outputs.get(tick, ()):
            payload = tick.to_bytes(4, "little") + bytes(max(size - 4, 0))
            publishers[key].put(payload, attachment=attachment)

    def advance() -> None:
        """Put every tick whose waits are met, in order."""
        while True:
            heard = fired[0] + 1  # the tick whose messages make the next ones go
            if heard > last:
                done.set()
                return
            if not got.get(heard, Counter()) >= needs.get(heard, Counter()):
                return
            got.pop(heard, None)
            fired[0] = heard
            fire(heard + lag)

    def on_sample(key: str):
        def heard(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            attachment = sample.attachment.to_bytes() if sample.attachment is not None else b""
            tick = int.from_bytes(payload[:4], "little")
            sender = attachment.split(b"#", 1)[0].decode()
            relative = key if "*" not in key else str(sample.key_expr)[len(PREFIX) + 1:]
            with lock:
                got.setdefault(tick, Counter())[f"{sender} {relative}"] += 1
                advance()
        return heard

    subscribers = [session.declare_subscriber(
        f"{PREFIX}/{expr}", zenoh.handlers.Callback(on_sample(expr), indirect=False),
        allowed_origin=zenoh.Locality.REMOTE) for expr in spec["subscribes"]]

    def go(_: zenoh.Sample) -> None:
        with lock:
            started[0] = time.monotonic()
            if lag:
                fired[0] = -1
                fire(0)
                advance()

    starter = session.declare_subscriber(f"{PREFIX}/go", zenoh.handlers.Callback(
        go, indirect=False))
    token = session.liveliness().declare_token(f"{PREFIX}/ready/{name}")
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    while not done.wait(0.1):
        pass
    if lag and fired[0] >= last:
        print(f"ticks/s {last / (time.monotonic() - started[0]):.1f}", flush=True)
    token.undeclare()
    starter.undeclare()
    for s in subscribers:
        s.undeclare()
    session.close()


if __name__ == "__main__":
    main()
