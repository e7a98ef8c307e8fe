"""The knowledge base's file (docs/protocol.md, Knowledge): `<run dir>/knowledge.<arm>.msgpack`,
one sealed frame (tendril.frames) per KnowledgeRecord, its wire encoding, appended as the
records come and flushed every time; fsynced on `sync`. A file of another episode is moved
aside (`knowledge.<arm>.<n>.msgpack`), so that one file is one episode. Loading keeps
every whole, valid record, those after damage too, and cuts off only a torn tail."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from tendril.files import DiskError, disk_error, fsync_file, unused
from tendril.frames import read_frames, seal, unseal
from tendril.messages import KnowledgeRecord, decode, encode


def knowledge_path(run_dir: Path, arm: str) -> Path:
    """Where the knowledge base of `arm` is stored in a run folder."""
    return run_dir / f"knowledge.{arm}.msgpack"


def _parse(frame: bytes) -> KnowledgeRecord:
    return decode(KnowledgeRecord, unseal(frame))


def load(path: Path, log: logging.Logger) -> list[KnowledgeRecord]:
    """The records stored at `path` (none if it does not exist): every whole, valid one,
    those after a damaged stretch too, each damaged range warned of; a torn tail is cut
    off the file with a warning, so that new frames follow whole ones. DiskError when it
    cannot be cut, or when the file holds no record at all (of an older tendril, whose
    frames had no checksum, or not a knowledge base): it is left as it is."""
    if not path.exists():
        return []
    data = path.read_bytes()
    frames = read_frames(data, _parse)
    if data and not frames.values:
        raise DiskError(f"cannot load the knowledge base {path}: its {len(data)} bytes hold "
                        "no record with a checksum (a knowledge base of an older tendril, or "
                        "not one); it is left as it is: move it aside, or start without "
                        "--resume")
    for start, end in frames.damaged:
        log.warning("%s: skipped bytes %d-%d (%d bytes): damaged, no whole record, or its "
                    "checksum disagrees; the records after them are kept", path, start, end,
                    end - start)
    if frames.end < len(data):
        log.warning("%s: cut off the torn tail at bytes %d-%d (%d bytes): no whole record",
                    path, frames.end, len(data), len(data) - frames.end)
        try:
            os.truncate(path, frames.end)
        except OSError as e:
            raise disk_error(e, path, "cut the torn tail off") from None
    return frames.values


class KnowledgeStore:
    """The knowledge base of `arm` in `run_dir`, open for appending: what a predecessor
    stored when `resume`d, else empty (a file of another episode moved aside)."""

    def __init__(self, run_dir: Path, arm: str, log: logging.Logger, resume: bool) -> None:
        self.path = knowledge_path(run_dir, arm)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not resume and self.path.exists():
            self.path.rename(aside := unused(self.path))
            log.info("a knowledge base of another episode was there: moved to %s", aside)
        self.records = load(self.path, log)
        self._file = self.path.open("ab")

    def append(self, record: KnowledgeRecord) -> None:
        self.records.append(record)
        try:
            self._file.write(seal(encode(record)))
            self._file.flush()
        except OSError as e:
            raise disk_error(e, self.path, "store the knowledge base") from None

    def sync(self) -> None:
        """The stored records on the disk itself (not only in the page cache)."""
        try:
            fsync_file(self._file)
        except OSError as e:
            raise disk_error(e, self.path, "store the knowledge base") from None

    def close(self) -> None:
        self._file.close()
