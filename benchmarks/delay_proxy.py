"""A TCP proxy that delays what it carries by a fixed one-way time, each way: a remote
agent's link to the router as a slow network would have it (tests/test_remote_agents.py,
and the remote-latency rows of `python -m benchmarks`).

    python -m benchmarks.delay_proxy --upstream tcp/127.0.0.1:7447 --delay-ms 5"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import itertools
import socket
import threading
import time
from collections.abc import Iterator

CHUNK = 65536


class DelayProxy:
    """Listens on the loopback; every connection is carried to `upstream` (host, port),
    delayed by `delay_s` each way. The agent connects to the proxy's `endpoint` (printed)
    instead of the router's, in client mode so that all of its traffic takes the proxy."""

    def __init__(self, upstream: tuple[str, int], delay_s: float) -> None:
        self.upstream = upstream
        self.delay_s = delay_s
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.closed = threading.Event()
        self._links: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while not self.closed.is_set():
            try:
                near, _ = self.server.accept()
            except OSError:
                return
            far = socket.create_connection(self.upstream)
            for link in (near, far):
                link.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._links += [near, far]
            for source, sink in ((near, far), (far, near)):
                _Carry(source, sink, self.delay_s, self.closed).start()

    def close(self) -> None:
        self.closed.set()
        for link in (self.server, *self._links):
            with contextlib.suppress(OSError):
                link.close()


class _Carry:
    """One direction of one connection: a reader that stamps what comes, and a writer that
    sends each chunk once its time is up. Bytes keep their order; each chunk read leaves
    `delay_s` after it came."""

    def __init__(self, source: socket.socket, sink: socket.socket, delay_s: float,
                 closed: threading.Event) -> None:
        self.source, self.sink, self.delay_s, self.closed = source, sink, delay_s, closed
        self.queue: list[tuple[float, int, bytes]] = []
        self.order = itertools.count()
        self.ready = threading.Condition()

    def start(self) -> None:
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._write, daemon=True).start()

    def _read(self) -> None:
        while not self.closed.is_set():
            try:
                data = self.source.recv(CHUNK)
            except OSError:
                data = b""
            with self.ready:
                heapq.heappush(self.queue, (time.monotonic() + self.delay_s, next(self.order),
                                            data))
                self.ready.notify()
            if not data:
                return

    def _write(self) -> None:
        for data in self._due():
            if not data:
                with contextlib.suppress(OSError):
                    self.sink.shutdown(socket.SHUT_WR)
                return
            try:
                self.sink.sendall(data)
            except OSError:
                return

    def _due(self) -> Iterator[bytes]:
        while not self.closed.is_set():
            with self.ready:
                while not self.queue:
                    self.ready.wait()
                due, _, data = self.queue[0]
                if (wait := due - time.monotonic()) > 0:
                    self.ready.wait(wait)
                    continue
                heapq.heappop(self.queue)
            yield data


def parse_endpoint(endpoint: str) -> tuple[str, int]:
    host, _, port = endpoint.split("/", 1)[-1].rpartition(":")
    return host.strip("[]"), int(port)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.delay_proxy",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--upstream", required=True, metavar="ENDPOINT",
                   help="the router's endpoint, tcp/HOST:PORT")
    p.add_argument("--delay-ms", type=float, default=5.0,
                   help="one-way delay, each way (default: %(default)s)")
    args = p.parse_args(argv)
    proxy = DelayProxy(parse_endpoint(args.upstream), args.delay_ms / 1000.0)
    print(f"{proxy.endpoint} -> {args.upstream}, {args.delay_ms:g} ms each way; Ctrl-C stops",
          flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        proxy.closed.wait()
    proxy.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
