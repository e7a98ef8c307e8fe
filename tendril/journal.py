"""The journal: what an agent handled, written before it handles it, so that a restarted agent
replays it into the state it was in (docs/protocol.md, Recovery)."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from tendril.files import disk_error
from tendril.frames import read_frames, seal, unseal
from tendril.lockstep import Member

VERSION = 3
"""3: each frame sealed with its checksum (2 had none)."""
TICK, AT_ONCE, MEMBERS = 0, 1, 2


@dataclass(frozen=True)
class Handled:
    """One message as journaled: its input (place among the agent's inputs), its relative
    key and its payload, as received."""

    slot: int
    key: str
    payload: bytes


@dataclass(frozen=True)
class Entry:
    """One frame: a lockstep tick (`tick`, `t`, its messages in handling order), a message
    handled at once (`in_tick`: in the tick just handled, else outside any), or the
    stage's members from then on (agent -> the keys and ticks it is waited for in)."""

    kind: int
    messages: tuple[Handled, ...] = ()
    tick: int = -1
    t: float = 0.0
    in_tick: bool = False
    members: dict[str, Member] = field(default_factory=dict)


class JournalError(RuntimeError):
    """A journal that cannot be resumed; the message says why and what to do."""


def header(agent: str, arm: str, inputs: list[str], config_text: str) -> dict[str, Any]:
    """The first frame, naming the agent, its inputs and the config: a journal is resumed
    only by the same agent, with the same inputs and config."""
    return {"journal": VERSION, "agent": agent, "arm": arm, "inputs": inputs,
            "config_sha256": hashlib.sha256(config_text.encode()).hexdigest()}


def _parse(frame: bytes) -> dict[str, Any] | Entry:
    """A sealed frame as a header (a map) or an Entry; ValueError when it is neither, or
    its checksum disagrees, so that a damaged stretch is told from frames."""
    try:
        value = msgpack.unpackb(unseal(frame))
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise ValueError(str(e)) from None
    if isinstance(value, dict) and value.get("journal") == VERSION:
        return value
    return _entry(value)


def _entry(frame: Any) -> Entry:
    """The Entry of a frame (a list); ValueError when it is not one."""
    try:
        kind, tick, t, in_tick, messages = frame
        if kind == MEMBERS:
            return Entry(kind, members={str(a): Member(frozenset(map(str, k)), int(since),
                                                       int(until))
                                        for a, (k, since, until) in messages.items()})
        if kind not in (TICK, AT_ONCE):
            raise ValueError(f"kind {kind}")
        handled = tuple(Handled(int(s), str(k), bytes(p)) for s, k, p in messages)
        return Entry(kind, handled, int(tick), float(t), bool(in_tick))
    except (TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"not a journal entry: {e}") from None


class Journal:
    """An agent's journal file, `<run dir>/journal/<agent>.<arm>.msgpack`, open for
    appending.

    Each lockstep tick a stage handles, each message it handles at once (an immediate input
    such as `estop`, a message of no tick), and each change of the agents it waits for, is
    appended as one sealed msgpack frame (tendril.frames: with its checksum) before its
    handlers run. A frame is one write(), not fsynced: it survives the process being
    killed, not the machine losing power (the run folder holds an episode, not a
    database)."""

    def __init__(self, path: Path, file) -> None:
        self.path = path
        self._file = file

    @classmethod
    def start(cls, path: Path, head: dict[str, Any]) -> tuple[Journal, int]:
        """A new journal at `path` with `head`; also the size of the one it replaces (0 if
        none), for the agent to say so."""
        replaced = path.stat().st_size if path.exists() else 0
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            file = path.open("wb", buffering=0)
            file.write(seal(msgpack.packb(head)))
        except OSError as e:
            raise disk_error(e, path, "start the journal") from None
        return cls(path, file), replaced

    @classmethod
    def resume(cls, path: Path, head: dict[str, Any]) -> tuple[Journal, list[Entry]]:
        """The journal at `path`, its entries, and it open to go on: refused when it is not
        `head`'s (another agent, other inputs, another config). A torn last frame (the
        process was killed mid-write, so that entry was never handled) is cut off.

        A process started with `--resume` hands the entries to the same handlers in the
        same order, its publishing muted: a stage is a function of what it has handled, so
        it ends in the state its predecessor was in (the simulator's world, the
        exploration's step, the reaching's plan, a latched estop), waits for the members it
        had (they may be resuming too), then sends again what it sent for its newest tick."""
        if not path.exists():  # killed before it had one: nothing to replay
            return cls.start(path, head)[0], []
        frames = read_frames(path.read_bytes(), _parse)
        if not frames.values:
            raise JournalError(f"--resume: the journal {path} holds no frame of journal "
                               f"version {VERSION} (an older tendril's, or not a journal); "
                               "start a new run (another --run-dir) or start without --resume")
        if (found := frames.values[0]) != head:
            raise JournalError(f"--resume: the journal {path} is not this agent's with this "
                               f"config ({_differs(found, head)}); start a new run (another "
                               f"--run-dir) or start without --resume")
        if frames.damaged:
            raise JournalError(f"--resume: the journal {path} is damaged at bytes "
                               f"{frames.damaged}: its state cannot be replayed; start a "
                               "new run")
        entries = frames.values[1:]
        if not all(isinstance(e, Entry) for e in entries):
            raise JournalError(f"--resume: the journal {path} holds a second header; start "
                               "a new run")
        try:
            file = path.open("r+b", buffering=0)
            file.truncate(frames.end)
            file.seek(frames.end)
        except OSError as e:
            raise disk_error(e, path, "resume the journal") from None
        return cls(path, file), entries

    def tick(self, tick: int, t: float, messages: Sequence[Handled]) -> None:
        """Tick `tick` is about to be handled, with these messages in this order (anything
        with their `slot`, `key` and `payload`)."""
        self._write([TICK, tick, t, False, [[m.slot, m.key, m.payload] for m in messages]])

    def at_once(self, message: Handled, tick: int, t: float, in_tick: bool) -> None:
        """A message is about to be handled at once (in the tick `tick` at `t` if
        `in_tick`)."""
        self._write([AT_ONCE, tick, t, in_tick, [[message.slot, message.key, message.payload]]])

    def members(self, members: Mapping[str, Member]) -> None:
        """The stage's members from now on."""
        self._write([MEMBERS, -1, 0.0, False,
                     {a: [sorted(m.keys), m.since, m.until] for a, m in members.items()}])

    def _write(self, frame: list) -> None:
        try:
            self._file.write(seal(msgpack.packb(frame)))
        except OSError as e:
            raise disk_error(e, self.path, "write the journal") from None

    def close(self) -> None:
        self._file.close()


def _differs(found: Any, head: dict[str, Any]) -> str:
    if not isinstance(found, dict):
        return "no header"
    return ", ".join(f"{k} {found.get(k)!r} here, {v!r} now" for k, v in head.items()
                     if found.get(k) != v and k != "config_sha256") or "another config"
