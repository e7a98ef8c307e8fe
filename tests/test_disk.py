"""Issue 12, files: a damaged file, a full or a read-only disk never loses data that is
still whole and never ends in a traceback. Through real processes, on real tmpfs mounts
(root only)."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tendril import keys
from tendril.files import DiskError, write_atomic
from tendril.frames import read_frames, seal, unseal
from tendril.knowledge_store import load
from tendril.messages import KnowledgeHistory, KnowledgeRecord, Log, decode, encode
from tests.conftest import ROOT, alive, free_endpoint, wait_for

RECORDS = 2000
GARBAGE = b"\xc1\x00damaged\xff\xc1" * 5
"""Bytes no record starts with (0xc1 is never used by msgpack)."""
FULL_DISK = "1m"
"""The tmpfs of the full-disk run: a short episode writes about 4.5 MB (its journals most,
then the knowledge file), so this fills after a few hundred of its ~1100 ticks."""


def record(tick: int) -> KnowledgeRecord:
    return KnowledgeRecord(
        t=0.1 * tick, tick=tick, phase="explore", direction_rad=0.01 * tick, amplitude_mm=2.0,
        bend_source="circumnutation", resist_mode="off", restore_mm=0.0,
        pull_names=("bend",), pull_mm=((float(tick),) * 9,), motor_pull_mm=(1.0,) * 9,
        range_mm=(100.0 + tick, None, None), sensed_mm=100.0 + tick)


def frames() -> list[bytes]:
    return [seal(encode(record(n))) for n in range(RECORDS)]


def offset(of: list[bytes], n: int) -> int:
    """The byte offset of frame n."""
    return sum(len(f) for f in of[:n])


def launch(*args: str, env: dict[str, str] | None = None,
           timeout_s: float = 60) -> tuple[int, str]:
    """`python launch.py --sim ...` to its end: its exit code and whole output."""
    run = subprocess.run([sys.executable, "launch.py", "--sim", "--listen", free_endpoint(),
                          *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, timeout=timeout_s, env={**os.environ, **(env or {})})
    return run.returncode, run.stdout


def started(output: str) -> dict[int, str]:
    """pid -> agent, of every "started X, pid N" line."""
    return {int(pid): name for name, pid in
            re.findall(r"tendril: started (\S+)(?: \(restart \d+\))?, pid (\d+)", output)}


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[..., Path]]:
    """mount(size, read_only=False): a fresh tmpfs of `size`; every one unmounted at the end.
    Skips when mounting is not permitted."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mounted: list[Path] = []

    def mount(size: str, read_only: bool = False) -> Path:
        where = tmp_path / f"tmpfs{len(mounted)}"
        where.mkdir()
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"mount not permitted here: {done.stderr.strip()}")
        mounted.append(where)
        if read_only:
            subprocess.run(["mount", "-o", "remount,ro", str(where)], check=True)
        return where

    yield mount
    for where in reversed(mounted):
        subprocess.run(["umount", "--lazy", str(where)], check=True)


# ---- a damaged knowledge file

def test_a_damaged_stretch_costs_only_the_frames_it_touches():
    whole = frames()
    # garbage inserted between records 700 and 701, record 1400 overwritten inside
    broken = list(whole)
    broken[700] += GARBAGE
    broken[1400] = broken[1400][:5] + b"\xc1" * 20 + broken[1400][25:]
    data = b"".join(broken)
    got = read_frames(data, lambda b: decode(KnowledgeRecord, unseal(b)))
    assert [r.tick for r in got.values] == [n for n in range(RECORDS) if n != 1400]
    after_700 = offset(whole, 701)
    assert got.damaged == [(after_700, after_700 + len(GARBAGE)),
                           (offset(whole, 1400) + len(GARBAGE),
                            offset(whole, 1401) + len(GARBAGE))]
    assert got.end == len(data)


def test_loading_keeps_every_record_after_damage_and_cuts_only_a_torn_tail(tmp_path, caplog):
    whole = frames()
    path = tmp_path / "knowledge.arm0.msgpack"
    middle = offset(whole, RECORDS // 2)
    damaged = b"".join(whole[:RECORDS // 2]) + GARBAGE + b"".join(whole[RECORDS // 2:])
    path.write_bytes(damaged)
    log = logging.getLogger("test-disk")
    with caplog.at_level(logging.WARNING):
        loaded = load(path, log)
    assert len(loaded) == RECORDS and [r.tick for r in loaded] == list(range(RECORDS))
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and f"bytes {middle}-{middle + len(GARBAGE)}" in warnings[0]
    assert path.read_bytes() == damaged  # damage in the middle is not cut off
    # a torn tail (no whole frame after it) is
    caplog.clear()
    path.write_bytes(damaged + whole[0][:40])
    with caplog.at_level(logging.WARNING):
        assert len(load(path, log)) == RECORDS
    assert "torn tail" in caplog.text and path.read_bytes() == damaged


def test_a_knowledge_agent_started_on_a_damaged_file_answers_every_kept_record(
        spawn, client, tmp_path):
    whole = frames()
    (tmp_path / "knowledge.arm0.msgpack").write_bytes(
        b"".join(whole[:RECORDS // 2]) + GARBAGE + b"".join(whole[RECORDS // 2:]))
    agent = spawn("agents.knowledge", "--run-dir", str(tmp_path), "--resume")

    def history() -> KnowledgeHistory | None:
        replies = list(client.get(keys.KNOWLEDGE_HISTORY.on("arm0"), timeout=2.0))
        ok = replies[0].ok if replies else None
        return decode(KnowledgeHistory, ok.payload.to_bytes()) if ok is not None else None

    answer = wait_for(history, 20, "the knowledge agent to answer knowledge/history")
    assert [r.tick for r in answer.records] == list(range(RECORDS))
    assert answer.records[RECORDS // 2] == record(RECORDS // 2)
    assert agent.poll() is None


# ---- a read-only or full run folder

def test_a_read_only_run_folder_is_one_line_and_exit_1(tmpfs):
    out = tmpfs("64k", read_only=True) / "run"
    code, output = launch("--out", str(out), "--quiet", "--without", "rerun_bridge")
    assert code == 1, output
    lines = output.strip().splitlines()
    assert len(lines) == 1 and str(out) in lines[0] and "read-only" in lines[0], output
    assert "Traceback" not in output


def test_a_disk_that_fills_mid_episode_ends_the_run_cleanly(tmpfs):
    disk = tmpfs(FULL_DISK)
    out = disk / "run"
    code, output = launch("--out", str(out), "--set", "controller.rotations=3", "--without",
                          "rerun_bridge")
    assert code == 1, output
    assert "agents live" in output, output
    kept = read_frames((out / "knowledge.arm0.msgpack").read_bytes(),
                       lambda b: decode(KnowledgeRecord, unseal(b)))
    assert len(kept.values) > 100 and not kept.damaged  # it filled mid-episode, not at start
    failure = [ln for ln in output.splitlines() if str(disk) in ln and "full" in ln]
    assert failure, output
    assert "Traceback" not in output
    pids = started(output)
    assert len(pids) >= 7 and not [name for pid, name in pids.items() if alive(pid)]
    summary = out / "summary.json"
    assert not summary.exists() or json.loads(summary.read_text())["ticks"] > 0
    assert shutil.disk_usage(disk).free < 64 * 1024  # it was full indeed


def test_a_file_written_on_a_full_disk_is_whole_or_as_it_was(tmpfs):
    disk = tmpfs("64k")
    summary = disk / "summary.json"
    write_atomic(summary, '{"reached": true}\n')
    with (disk / "filler").open("wb", buffering=0) as f, pytest.raises(OSError):
        while True:
            f.write(bytes(4096))
    with pytest.raises(DiskError, match="the disk is full"):
        write_atomic(summary, json.dumps({"reached": False, "notes": "x" * 20000}))
    assert summary.read_text() == '{"reached": true}\n'
    assert sorted(p.name for p in disk.iterdir()) == ["filler", "summary.json"]


CHATTER = '''"""Prints numbered lines as fast as it can, as an agent logging at DEBUG would."""
import itertools

for n in itertools.count():
    print(f"line {n} " + "x" * 200, flush=True)
'''


def test_a_log_that_cannot_be_written_ends_the_run_and_the_output_is_still_read(
        tmpfs, tmp_path):
    (tmp_path / "chatter.py").write_text(CHATTER)
    disk = tmpfs("256k")
    out = disk / "run"
    code, output = launch("--only", "", "--add", "chatter", "--out", str(out),
                          env={"PYTHONPATH": str(tmp_path)})
    assert code == 1, output[-2000:]
    log = out / "logs" / "chatter.log"
    ending = [ln for ln in output.splitlines() if ln.startswith("tendril: cannot write")]
    assert ending == [f"tendril: cannot write {log}: the disk is full (ENOSPC); free some "
                      f"space or choose another --out"], output[-2000:]
    logged = re.findall(r"^line (\d+) ", log.read_text(), re.MULTILINE)
    echoed = re.findall(r"\] line (\d+) ", output)
    assert int(echoed[-1]) > int(logged[-1])  # read and echoed on after the log was given up
    assert "Traceback" not in output
    assert not [pid for pid in started(output) if alive(pid)]


FATAL = '''"""Comes live, then stops for good: exit code 2, a restart cannot help."""
from tendril.agent import Agent, every


class Fatal(Agent):
    @every(0.5)
    def give_up(self) -> None:
        self.log.error("fatal: nothing a restart could mend")
        raise SystemExit(2)


if __name__ == "__main__":
    Fatal.main()
'''


def test_an_agent_that_exits_2_is_not_restarted(tmp_path):
    (tmp_path / "fatal.py").write_text(FATAL)
    code, output = launch("--only", "", "--add", "fatal", "--out", str(tmp_path / "run"),
                          env={"PYTHONPATH": str(tmp_path)})
    assert code == 1, output
    assert "agent fatal (fatal) stopped with exit code 2: a restart cannot help" in output
    assert "fatal: nothing a restart could mend" in output
    assert list(started(output).values()) == ["fatal"] and "restarting" not in output


def test_a_recording_that_fills_the_disk_ends_in_one_line_exit_1(tmpfs, router, client):
    """`tendril record` onto a disk that fills (1.6 MB of incompressible log lines put on a
    64 kB tmpfs): one line naming the file and the full disk, exit 1, no traceback; onto a
    read-only one, the same at once."""
    full = tmpfs("64k") / "bench.mcap"
    recorder = subprocess.Popen([sys.executable, "-m", "tendril", "record", "-o", str(full),
                                 "--duration", "3", "--connect", router], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert recorder.stdout.readline().startswith("recording arm arm0")
    for _ in range(200):
        client.put(keys.log("filler").on("arm0"),
                   encode(Log(level="INFO", msg=os.urandom(4000).hex())))
    out, err = recorder.communicate(timeout=60)
    assert recorder.returncode == 1, out + err
    assert err.count("\n") == 1 and f"cannot write {full}: the disk is full" in err, err
    read_only = tmpfs("16k", read_only=True) / "bench.mcap"
    run = subprocess.run([sys.executable, "-m", "tendril", "record", "-o", str(read_only),
                          "--duration", "1", "--connect", router], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and f"cannot create {read_only}" in run.stderr, run.stderr
    assert "read-only" in run.stderr and "Traceback" not in run.stderr
