"""Recordings of an arm's network in MCAP (mcap.dev), the log format Foxglove and Rerun open:
every message put on the arm's keys, as heard, with its time, replayed byte for byte as it
was sent (docs/protocol.md, Recordings)."""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import msgspec
import zenoh
from foxglove.messages import FrameTransform, SceneUpdate
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import McapReader, NonSeekingReader, make_reader
from mcap.writer import Writer

from tendril import keys, scene
from tendril.behaviour import Fatal
from tendril.config import Config
from tendril.files import DiskError, disk_error
from tendril.messages import BadPayload, Message, decode

JSON = "json"
MSGPACK = "msgpack"
PROTOBUF = "protobuf"
CONFIG = "config.toml"
"""The attachment holding the run's config."""
METADATA = "tendril"
CHUNK_S = 1.0
"""A recording's chunk is closed and written at least this often: a recorder killed
(SIGKILL, a power loss) loses at most the last second, its file read to its last whole
chunk."""
MAGIC = b"\x89MCAP0\r\n"
"""The first bytes of an MCAP file (mcap.dev, the specification's Magic)."""
T = TypeVar("T")
log = logging.getLogger(__name__)


class RecordingError(Fatal):
    """A recording that cannot be read or used; the message names the file. In an agent
    (the simulator replaying it), a restart cannot help."""


@dataclass(frozen=True)
class Recorded:
    """One message of a recording: its key relative to the arm, when it was heard, and its
    payload as it was sent."""

    key: str
    log_time_ns: int
    payload: bytes


def as_json(payload: bytes) -> bytes | None:
    """The JSON of a msgpack payload, or None when it would not give back the same bytes."""
    try:
        data = msgspec.json.encode(msgspec.msgpack.decode(payload))
    except (msgspec.DecodeError, msgspec.EncodeError, TypeError):
        return None
    return data if as_msgpack(data) == payload else None


def as_msgpack(data: bytes) -> bytes:
    """The msgpack payload of a recorded JSON message: the map, its keys in order."""
    return msgspec.msgpack.encode(msgspec.json.decode(data))


class Recorder:
    """Record the arm's keys (`exprs`, relative; default all) heard on `session` into an
    MCAP file at `path`, until `close`. Samples are handed to a writing thread, so that
    Zenoh's thread never waits on the disk.

    - one channel per key, its topic the key relative to the arm (`sensor/proximity`);
    - a message of the protocol as JSON (message encoding `json`), with its message's JSON
      schema (schema encoding `jsonschema`), so that a viewer shows its fields;
    - a payload that is not a valid message of its key, or whose JSON would not give back
      the same msgpack bytes (`as_json`), as it came (message encoding `msgpack`, no
      schema): every recorded message is replayed byte for byte as it was sent;
    - `log_time`: when the recorder heard it (wall clock, ns); `publish_time`: the same;
    - `scene`, the arm in 3D (tendril.scene, Foxglove's protobuf SceneUpdate), and `tf`, its
      frame in the world (FrameTransform), at each `sim/truth` (on hardware each
      `motor/state`), so that Foxglove and Lichtblick show the arm in their 3D panel; they
      are not keys, and are not replayed;
    - the metadata record `tendril` (the arm), and, from a launcher (`launch.py --record`),
      the run's config.toml as an attachment (`config_text`), for replaying with the same
      settings.
    """

    def __init__(self, session: zenoh.Session, arm: str, path: Path, cfg: Config,
                 exprs: Iterable[str] = ("**",), config_text: str | None = None) -> None:
        self.path = path
        self._scene = scene.Scene(cfg)
        self._scene_channels: tuple[int, int] | None = None
        self.counts: Counter[str] = Counter()
        """Messages written, per key."""
        self.raw: Counter[str] = Counter()
        """Of them, those kept as msgpack (not a valid message of their key)."""
        self.failure: DiskError | None = None
        """The first write that failed: the recording ends there."""
        try:
            self._file = path.open("wb")
        except OSError as e:
            raise disk_error(e, path, "create") from None
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="tendril")
        self._writer.add_metadata(METADATA, {"arm": arm})
        if config_text is not None:
            now = time.time_ns()
            self._writer.add_attachment(now, now, CONFIG, "application/toml",
                                        config_text.encode())
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._queue: queue.SimpleQueue[tuple[int, str, bytes] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write_all, name="recorder", daemon=True)
        self._thread.start()
        self._prefix = keys.prefix(arm) + "/"
        self._subscribers = [session.declare_subscriber(self._prefix + expr, self._heard)
                             for expr in exprs]

    def _heard(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr).removeprefix(self._prefix)
        self._queue.put((time.time_ns(), key, sample.payload.to_bytes()))

    def _write_all(self) -> None:
        """Each sample heard, written, and the chunk closed and written every CHUNK_S;
        after a failed write (a full disk) only taken off the queue, the failure kept for
        `close`."""
        flushed = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=CHUNK_S)
            except queue.Empty:
                item = ()
            if item is None:
                return
            if self.failure is not None:
                continue
            try:
                if item:
                    self._write(*item)
                if time.monotonic() - flushed >= CHUNK_S:
                    self._writer.flush()
                    flushed = time.monotonic()
            except OSError as e:
                self.failure = disk_error(e, self.path, "write")

    def _write(self, log_time_ns: int, key: str, payload: bytes) -> None:
        msg = self._valid(key, payload)
        data = as_json(payload) if msg is not None else None
        encoding = JSON if data is not None else MSGPACK
        self._writer.add_message(self._channel(key, encoding), log_time_ns,
                                 data if data is not None else payload, log_time_ns)
        self.raw[key] += data is None
        self.counts[key] += 1
        if msg is not None and self._scene.take(key, msg) and \
                (update := self._scene.update()) is not None:
            drawn, placed = self._scene_ids()
            self._writer.add_message(drawn, log_time_ns, update.encode(), log_time_ns)
            self._writer.add_message(placed, log_time_ns, scene.BASE.encode(), log_time_ns)

    def _valid(self, key: str, payload: bytes) -> Message | None:
        """The valid message of `key` that `payload` holds, else None."""
        declared = keys.for_key(key)
        if declared is None:
            return None
        try:
            return decode(declared.message, payload)
        except BadPayload:
            return None

    def _scene_ids(self) -> tuple[int, int]:
        """The channels of the scene and of its frame's transform, registered the first time."""
        if self._scene_channels is None:
            self._scene_channels = tuple(
                self._writer.register_channel(topic, PROTOBUF, self._writer.register_schema(
                    schema.name, PROTOBUF, schema.data))
                for topic, schema in ((scene.TOPIC, SceneUpdate.get_schema()),
                                      (scene.TRANSFORMS, FrameTransform.get_schema())))
        return self._scene_channels

    def _channel(self, key: str, encoding: str) -> int:
        if (key, encoding) not in self._channels:
            schema = 0
            declared = keys.for_key(key)
            if encoding == JSON and declared is not None:
                name = declared.message.__name__
                if name not in self._schemas:
                    self._schemas[name] = self._writer.register_schema(
                        name, "jsonschema", msgspec.json.encode(
                            msgspec.json.schema(declared.message)))
                schema = self._schemas[name]
            self._channels[key, encoding] = self._writer.register_channel(key, encoding, schema)
        return self._channels[key, encoding]

    def close(self) -> None:
        """Stop hearing, write what was heard, and close the file; DiskError when it could
        not all be written."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._queue.put(None)
        self._thread.join()
        try:
            if self.failure is None:
                self._writer.finish()
            self._file.close()
        except OSError as e:
            self.failure = self.failure or disk_error(e, self.path, "write")
        if self.failure is not None:
            raise self.failure


def read(path: Path, exprs: Iterable[str] | None = None) -> Iterator[Recorded]:
    """The messages of the recording at `path` in the order they were heard; only those of
    keys within `exprs` (relative key expressions) when given. A file cut before its
    recorder closed it (killed, or the power lost) is read to its last whole chunk, and
    the log says so."""
    wanted = [zenoh.KeyExpr(e) for e in exprs] if exprs is not None else None
    with _reader(path) as (reader, whole):
        messages = reader.iter_messages(log_time_order=whole)
        if not whole:
            messages = sorted(_to_the_cut(messages, path, "messages"),
                              key=lambda m: m[2].log_time)
        for _, channel, message in messages:
            key = channel.topic
            if channel.message_encoding not in (JSON, MSGPACK):  # the scene: not a key's
                continue
            if wanted is not None and not any(w.intersects(zenoh.KeyExpr(key)) for w in wanted):
                continue
            payload = as_msgpack(message.data) if channel.message_encoding == JSON \
                else message.data
            yield Recorded(key, message.log_time, payload)


def config_text(path: Path) -> str | None:
    """The config.toml recorded with the run, if the recording holds one."""
    with _reader(path) as (reader, whole):
        attachments = reader.iter_attachments()
        for attachment in attachments if whole else _to_the_cut(attachments, path,
                                                                 "attachments"):
            if attachment.name == CONFIG:
                return attachment.data.decode()
    return None


@contextlib.contextmanager
def _reader(path: Path) -> Iterator[tuple[McapReader, bool]]:
    """An MCAP reader of `path`, and whether the file is whole (it has its summary); a
    reader from the start of a cut one. RecordingError naming the file when it cannot be
    read at all."""
    try:
        with path.open("rb") as stream:
            if stream.read(len(MAGIC)) != MAGIC:
                raise RecordingError(f"recording {path}: not an MCAP file (no MCAP header: "
                                     "empty, or another format)")
            stream.seek(0)
            reader: McapReader = make_reader(stream)
            try:
                whole = reader.get_summary() is not None
            except McapError:
                whole = False
            if not whole:
                stream.seek(0)
                reader = NonSeekingReader(stream)
            yield reader, whole
    except OSError as e:
        raise RecordingError(f"recording {path}: {e.strerror}") from None
    except McapError as e:
        raise RecordingError(f"recording {path}: not an MCAP file ({e or type(e).__name__})"
                             ) from None


def _to_the_cut(records: Iterator[T], path: Path, what: str) -> Iterator[T]:
    """`records` of a cut file up to its last whole chunk, then a warning of where it ends
    and how to mend it."""
    count = 0
    try:
        for record in records:
            count += 1
            yield record
    except (McapError, EndOfFile):
        pass
    log.warning("recording %s was cut before its recorder closed it (killed, or the power "
                "lost): %d %s read, to its last whole chunk; the mcap CLI's `mcap recover %s "
                "-o FIXED.mcap` writes a whole file of them", path, count, what, path)
