"""An I2C bus served to another process over a Unix socket: `I2CServer` serves an emulated
bus, and `connect` is the bus factory a driver opens it with (`--bus-factory
sim.i2c_link:connect`)."""

from __future__ import annotations

import os
import socket
import socketserver
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgpack

SOCKET_ENV = "TENDRIL_I2C_SOCKET"
"""The environment variable with the socket path `connect` opens."""
METHODS = frozenset({"read_byte_data", "write_byte_data", "read_i2c_block_data",
                     "write_i2c_block_data", "read_byte", "write_byte"})
"""The smbus2.SMBus methods served."""


class I2CLinkError(ConnectionError):
    """The link cannot be opened or was lost; the message says what to check."""


class I2CServer:
    """Serves `bus` on the Unix socket `path` until `close` (also a context manager): an
    emulated bus, or any object with the smbus2.SMBus methods `I2CLink` has, in a thread,
    one connection per client. The server holds `lock` during each call: hold it too to
    change the devices between two transfers."""

    def __init__(self, bus: Any, path: str | Path) -> None:
        self.bus = bus
        self.path = Path(path)
        self.lock = threading.Lock()
        server = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self) -> None:
                unpacker = msgpack.Unpacker()
                while data := self.request.recv(4096):
                    unpacker.feed(data)
                    for method, args in unpacker:
                        self.request.sendall(msgpack.packb(server.call(method, args)))

        self.path.unlink(missing_ok=True)
        self._server = socketserver.ThreadingUnixStreamServer(str(self.path), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name=f"i2c-link {self.path}")
        self._thread.start()

    def call(self, method: str, args: Sequence[Any]) -> list[Any]:
        """One request's response. A client sends one request and waits for its response:
        msgpack `[method, [args...]]`, answered `["ok", result]`, `["oserror", errno,
        strerror]` or `["valueerror", message]`, so the client raises the OSError (121 for
        no acknowledge) or ValueError the bus raised."""
        if method not in METHODS:
            return ["valueerror", f"{method} is not an smbus2 method the link serves"]
        try:
            with self.lock:
                result = getattr(self.bus, method)(*args)
        except OSError as e:
            return ["oserror", e.errno, e.strerror]
        except ValueError as e:
            return ["valueerror", str(e)]
        return ["ok", result]

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> I2CServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class I2CLink:
    """The client end: the smbus2.SMBus methods over the socket `path`."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._socket.connect(self.path)
        except OSError as e:
            self._socket.close()
            raise I2CLinkError(f"no I2C link at {self.path} ({SOCKET_ENV}): {e}; is the "
                               "process serving the emulated bus running?") from e
        self._unpacker = msgpack.Unpacker()

    def _call(self, method: str, *args: Any) -> Any:
        self._socket.sendall(msgpack.packb([method, list(args)]))
        while True:
            for response in self._unpacker:
                return self._result(response)
            data = self._socket.recv(4096)
            if not data:
                raise I2CLinkError(f"the I2C link at {self.path} closed")
            self._unpacker.feed(data)

    @staticmethod
    def _result(response: list[Any]) -> Any:
        kind, *rest = response
        if kind == "oserror":
            raise OSError(*rest)
        if kind == "valueerror":
            raise ValueError(*rest)
        return rest[0]

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        return self._call("read_byte_data", i2c_addr, register)

    def write_byte_data(self, i2c_addr: int, register: int, value: int,
                        force: bool | None = None) -> None:
        self._call("write_byte_data", i2c_addr, register, value)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int,
                            force: bool | None = None) -> list[int]:
        return self._call("read_i2c_block_data", i2c_addr, register, length)

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int],
                             force: bool | None = None) -> None:
        self._call("write_i2c_block_data", i2c_addr, register, list(data))

    def read_byte(self, i2c_addr: int, force: bool | None = None) -> int:
        return self._call("read_byte", i2c_addr)

    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None:
        self._call("write_byte", i2c_addr, value)

    def close(self) -> None:
        """Close this connection (the served bus stays open)."""
        self._socket.close()


def connect(bus: int) -> I2CLink:
    """The bus factory: the link at $TENDRIL_I2C_SOCKET (`bus`, the number, is unused:
    one socket, one bus)."""
    path = os.environ.get(SOCKET_ENV)
    if not path:
        raise I2CLinkError(f"{SOCKET_ENV} is not set: set it to the Unix socket path of the "
                           "process serving the emulated I2C bus (sim.i2c_link.I2CServer)")
    return I2CLink(path)
