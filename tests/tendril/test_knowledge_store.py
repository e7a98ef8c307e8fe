"""The files of frames (tendril/frames.py) as the knowledge base and the journals use them
(docs/protocol.md, Files): damage costs only the frames it touches, a flipped bit included,
and an unsealed file of an older tendril is refused and left as it is."""

import logging
import struct

import msgpack
import pytest

from tendril.files import DiskError
from tendril.frames import seal
from tendril.journal import Journal, JournalError, header
from tendril.knowledge_store import KnowledgeStore, knowledge_path, load
from tendril.messages import KnowledgeRecord, Pull, encode

LOG = logging.getLogger("test-knowledge-store")


def record(tick: int) -> KnowledgeRecord:
    return KnowledgeRecord(
        t=0.1 * tick, tick=tick, phase="explore", direction_rad=0.1 * tick, amplitude_mm=1.0,
        bend_source="circumnutation", resist_mode="off", restore_mm=0.0,
        pull_names=("bend",), pull_mm=((float(tick),) * 9,), motor_pull_mm=(0.0,) * 9,
        range_mm=(100.0 - tick, None, None), sensed_mm=100.0 - tick)


def flip_low_bit_of(data: bytes, value: float) -> bytes:
    """`data` with the lowest bit of the float64 `value` flipped where it first stands."""
    at = data.index(struct.pack(">d", value)) + 7
    return data[:at] + bytes([data[at] ^ 1]) + data[at + 1:]


def test_a_torn_last_frame_is_cut_a_bad_one_skipped_and_the_next_appended_loads(tmp_path,
                                                                                 caplog):
    path = knowledge_path(tmp_path, "arm0")
    assert load(path, LOG) == []
    frames = [seal(encode(record(n))) for n in range(3)]
    bad = seal(encode(Pull(pull_mm=(0.0,) * 9)))  # sealed, whole, but not a record
    path.write_bytes(frames[0] + bad + frames[1] + frames[2] + frames[2][:17])
    with caplog.at_level(logging.WARNING):
        assert [r.tick for r in load(path, LOG)] == [0, 1, 2]
    assert "torn" in caplog.text and "skipped" in caplog.text
    store = KnowledgeStore(tmp_path, "arm0", LOG, resume=True)
    store.append(record(3))
    store.close()
    assert [r.tick for r in load(path, LOG)] == [0, 1, 2, 3]


def test_a_bit_flipped_inside_a_float_is_reported_and_that_record_skipped(tmp_path, caplog):
    """Unsealed, the flip would load as a sensed distance 1e-14 mm off, silently."""
    path = knowledge_path(tmp_path, "arm0")
    frames = [seal(encode(record(n))) for n in range(5)]
    hit = flip_low_bit_of(frames[2], record(2).sensed_mm)
    path.write_bytes(b"".join(frames[:2]) + hit + b"".join(frames[3:]))
    with caplog.at_level(logging.WARNING):
        loaded = load(path, LOG)
    assert loaded == [record(n) for n in (0, 1, 3, 4)]
    start = len(frames[0]) + len(frames[1])
    assert f"skipped bytes {start}-{start + len(hit)}" in caplog.text
    assert "checksum" in caplog.text


def test_an_unsealed_knowledge_base_of_an_older_tendril_is_refused_and_left_as_it_is(
        tmp_path):
    path = knowledge_path(tmp_path, "arm0")
    old = b"".join(encode(record(n)) for n in range(3))
    path.write_bytes(old)
    with pytest.raises(DiskError, match=r"no record with a checksum .* move it aside"):
        KnowledgeStore(tmp_path, "arm0", LOG, resume=True)
    assert path.read_bytes() == old


def test_a_journal_with_a_flipped_bit_is_refused_on_resume_naming_the_damage(tmp_path):
    path = tmp_path / "journal" / "sim.arm0.msgpack"
    head = header("sim", "arm0", ["motor/goal"], "[sim]\n")
    journal, _ = Journal.start(path, head)
    for tick in range(3):
        journal.tick(tick, 0.125 * tick, [])
    journal.close()
    whole = path.read_bytes()
    assert [e.tick for e in Journal.resume(path, head)[1]] == [0, 1, 2]
    path.write_bytes(flip_low_bit_of(whole, 0.125))
    with pytest.raises(JournalError, match=r"is damaged at bytes \[\(\d+, \d+\)\]"):
        Journal.resume(path, head)
    path.write_bytes(msgpack.packb({**head, "journal": 2}))  # unsealed: an older tendril's
    with pytest.raises(JournalError, match="holds no frame of journal version 3"):
        Journal.resume(path, head)
