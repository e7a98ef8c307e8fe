"""Every message on an arm's keys for a view of the network (the Rerun and Foxglove
bridges), kept in a ring for its main thread to take in rounds."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import zenoh

from tendril import keys


class Tap:
    """A subscription to all of `arm`'s keys whose ring holds `size` samples: when more
    wait, Zenoh lets the oldest go."""

    def __init__(self, session: zenoh.Session, arm: str, size: int, limit_bytes: int) -> None:
        self.size = size
        self.limit_bytes = limit_bytes
        """network.max_payload_bytes: a larger payload is not read."""
        self._prefix_len = len(keys.prefix(arm)) + 1
        self._ring = session.declare_subscriber(f"{keys.prefix(arm)}/**",
                                                zenoh.handlers.RingChannel(size))

    def round(self, drop: Callable[[str, str], None]) -> Iterator[tuple[str, zenoh.Sample]]:
        """(key relative to the arm, sample) of what waits, oldest first, at most `size`; a
        payload above `limit_bytes` is `drop`ped (key, reason) unread, and a round that took
        `size` says the bridge fell behind (its ring was full: the oldest were let go)."""
        for _ in range(self.size):
            if (sample := self._ring.try_recv()) is None:
                return
            key = str(sample.key_expr)[self._prefix_len:]
            if (size := len(sample.payload)) > self.limit_bytes:
                drop(key, f"{size} bytes, above network.max_payload_bytes; not read")
            else:
                yield key, sample
        drop("**", f"the bridge fell behind by {self.size} messages; older ones were let go")
