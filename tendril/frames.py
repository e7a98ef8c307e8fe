"""Files of concatenated msgpack frames, messages appended one after another (the
knowledge base, the agents' journals), so that damage costs only the frames it touches.
Each frame is sealed with its CRC-32 (`seal`), so that a flipped bit is found, not read
as another value. After bytes that do not unpack, or a frame that is not a valid value
or whose checksum disagrees, the reader resynchronises on the next offset where a frame
both unpacks and is valid, and goes on."""

from __future__ import annotations

import io
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import msgpack

T = TypeVar("T")

MAX_FRAME_BYTES = 1 << 20
"""A longer frame is taken for damage (a tendril file's frames are a few kB at most): the
bound on what one offset tried in a damaged stretch may read."""
READ_SIZE = 4096
"""Bytes the unpacker reads at a time: several frames, and little to copy at each offset
tried in a damaged stretch."""


def seal(body: bytes) -> bytes:
    """`body` as a frame that knows when it is damaged: the msgpack array [CRC-32 of
    `body`, `body`]."""
    return msgpack.packb([zlib.crc32(body), body])


def unseal(frame: bytes) -> bytes:
    """The body of a sealed frame; ValueError when it is not one, or its checksum disagrees
    with it."""
    try:
        crc, body = msgpack.unpackb(frame)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise ValueError(f"not a sealed frame: {e}") from None
    if not isinstance(body, bytes) or crc != zlib.crc32(body):
        raise ValueError("not a sealed frame, or its checksum disagrees with it")
    return body


@dataclass
class Frames(Generic[T]):
    """What `read_frames` found in a file's bytes."""

    values: list[T]
    """Every whole, valid frame, in order."""
    damaged: list[tuple[int, int]]
    """(start, end) byte ranges skipped as damage, each followed by a valid frame."""
    end: int
    """The offset just after the last valid frame; bytes from here on that hold no valid
    frame are a torn tail (a write cut short)."""


def read_frames(data: bytes, parse: Callable[[bytes], T]) -> Frames[T]:
    """The frames of `data`, each one's bytes given to `parse`, which raises ValueError for
    one that is not a valid value. Where no valid frame starts, the next offset where one
    does is searched for one byte at a time; the bytes between are a damaged range."""
    frames: Frames[T] = Frames(values=[], damaged=[], end=0)
    stream = io.BytesIO(data)
    at, damage = 0, None
    while at < len(data):
        found = _frame_at(stream, data, at, parse)
        if found is None:
            if damage is None:
                damage = at
            at += 1
            continue
        if damage is not None:
            frames.damaged.append((damage, at))
            damage = None
        value, at = found
        frames.values.append(value)
        frames.end = at
    return frames


def _frame_at(stream: io.BytesIO, data: bytes, at: int,
              parse: Callable[[bytes], T]) -> tuple[T, int] | None:
    """The value of the valid frame starting at offset `at` and the offset after it, or None.
    The unpacker's limit is the bytes left, at most MAX_FRAME_BYTES: a damaged length
    makes it read no further."""
    limit = min(len(data) - at, MAX_FRAME_BYTES)
    stream.seek(at)
    unpacker = msgpack.Unpacker(stream, read_size=min(READ_SIZE, limit), max_buffer_size=limit)
    try:
        unpacker.skip()
        end = at + unpacker.tell()
        return parse(data[at:end]), end
    except (ValueError, msgpack.UnpackException):  # FormatError, StackError, OutOfData, ...
        return None
