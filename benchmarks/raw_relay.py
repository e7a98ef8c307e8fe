"""The raw zenoh-python peer of benchmarks/relay.py: every payload heard on one key is put
on the next from Zenoh's own thread, unread, as the least a hop can cost.

    python -m benchmarks.raw_relay ENDPOINT HEARD SENT
"""

from __future__ import annotations

import signal
import sys
import threading

import zenoh

from tendril import bus


def main() -> None:
    endpoint, heard, sent = sys.argv[1:4]
    session = bus.open_session(endpoint)
    publisher = session.declare_publisher(sent, congestion_control=zenoh.CongestionControl.BLOCK)
    subscriber = session.declare_subscriber(heard, zenoh.handlers.Callback(
        lambda sample: publisher.put(sample.payload), indirect=False))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print("ready", flush=True)
    stop.wait()
    subscriber.undeclare()
    session.close()


if __name__ == "__main__":
    main()
