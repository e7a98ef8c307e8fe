"""Writing the run folder's files so that a crash, a full disk or a read-only one never
leaves half a file, and a failure is one sentence saying which file and what to do."""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
import secrets
from pathlib import Path
from typing import BinaryIO

REASONS = {
    errno.ENOSPC: ("the disk is full", "free some space or choose another --out"),
    errno.EDQUOT: ("the disk quota is used up", "free some space or choose another --out"),
    errno.EROFS: ("the file system is read-only", "remount it read-write or choose another "
                  "--out"),
    errno.EACCES: ("permission denied", "make it writable or choose another --out"),
    errno.EPERM: ("permission denied", "make it writable or choose another --out"),
}
"""errno -> (what is wrong, what to do)."""


class DiskError(RuntimeError):
    """A file that cannot be written; the message names it, why, and what to do."""


def disk_error(e: OSError, path: Path, doing: str) -> DiskError:
    """`e`, met while trying to `doing` (e.g. "write") `path`, as one clear sentence, e.g.
    "cannot write runs/x/summary.json: the disk is full (ENOSPC); free some space or choose
    another --out"."""
    code = errno.errorcode.get(e.errno or 0, "no errno")
    why, remedy = REASONS.get(e.errno, ((e.strerror or str(e)).lower(),
                                        "check the disk or choose another --out"))
    return DiskError(f"cannot {doing} {path}: {why} ({code}); {remedy}")


def unused(path: Path) -> Path:
    """`path` if nothing is there, else the first `<stem>.<n><suffix>` beside it that is
    free (n from 1): where a file that must not be written over goes, or is moved aside."""
    if not path.exists():
        return path
    return next(p for n in itertools.count(1)
                if not (p := path.with_suffix(f".{n}{path.suffix}")).exists())


def fsync_file(f: BinaryIO) -> None:
    """What was written to `f` on the disk itself, not only in the page cache."""
    f.flush()
    os.fsync(f.fileno())


def write_atomic(path: Path, data: str | bytes) -> None:
    """`path` holds `data` whole, or what it held before, never a part of it: written to a
    temporary file of the same folder, synced, renamed over `path`, the folder synced so
    that the rename lasts. DiskError when it cannot be written (the temporary file gone)."""
    raw = data.encode() if isinstance(data, str) else data
    temporary = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with temporary.open("xb") as f:  # a new file, of the umask's mode
            f.write(raw)
            fsync_file(f)
        os.replace(temporary, path)
        folder = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    except OSError as e:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise disk_error(e, path, "write") from None


NOTES = "<!-- notes: kept when the report is regenerated -->"
"""In a generated report, the line below which the notes written by hand begin."""


def write_keeping_notes(path: Path, text: str) -> str:
    """Write `text` to `path`, followed by the notes below the NOTES line of the file there."""
    old = path.read_text() if path.exists() else ""
    notes = old[old.index(NOTES):] if NOTES in old else ""
    write_atomic(path, text + ("\n" + notes if notes else ""))
    return text
