"""`tendril top` and `tendril logs` as a user runs them beside a running arm: a real
launcher and router, every agent a process, one of them killed and restarted."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import ROOT, Launch, free_endpoint, wait_for

pytestmark = pytest.mark.timeout(300)


def tendril(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tendril", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout_s)


def rows(table: str) -> dict[str, list[str]]:
    """`tendril top`'s rows by agent, from its last table."""
    last = table.strip().split("\n\n")[-1].splitlines()
    assert last[0].split()[:4] == ["AGENT", "HOST", "PID", "CPU%"], table
    return {row.split()[0]: row.split() for row in last[1:]}


def test_top_shows_each_agent_and_its_restart_and_logs_follows_and_merges(tmp_path):
    endpoint, out = free_endpoint(), tmp_path / "run"
    launcher = Launch("--sim", "--listen", endpoint, "--out", str(out), "--without",
                      "rerun_bridge", "--quiet", "--set", "controller.rotations=6")
    try:
        launcher.wait_line("agents live", timeout_s=60)
        follow = subprocess.Popen([sys.executable, "-m", "tendril", "logs", "-f", "--connect",
                                   endpoint, "--agent", "knowledge", "--grep", "loaded",
                                   "--count", "1"], cwd=ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        time.sleep(1.0)  # its subscriber declared
        knowledge = int(re.search(r"started knowledge, pid (\d+)", launcher.output())[1])
        os.kill(knowledge, signal.SIGKILL)
        launcher.wait_line("started knowledge (restart 1)", timeout_s=30)
        said, _ = follow.communicate(timeout=60)
        assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d{3} knowledge INFO \d+ records loaded from "
                            r"\S+\n", said), said

        def restarted() -> dict[str, list[str]] | None:
            top = tendril("top", "--connect", endpoint, "--count", "2", "--interval", "0.5")
            assert top.returncode == 0, top.stderr
            found = rows(top.stdout)
            return found if found.get("knowledge", [""])[-1] == "1" else None

        table = wait_for(restarted, 30, "top to show the knowledge agent restarted once")
        assert {"sim", "reach", "arbiter", "knowledge"} <= set(table)
        for name, row in table.items():
            _, _, pid, cpu, rss, behind, _, restarts = row
            assert int(pid) > 0 and float(cpu) >= 0 and float(rss) > 10, row
            assert int(behind) >= 0 and restarts == ("1" if name == "knowledge" else "0"), row
    finally:
        launcher.stop()
    merged = tendril("logs", str(out))
    assert merged.returncode == 0, merged.stderr
    lines = merged.stdout.splitlines()
    times = [line.split()[0] for line in lines]
    assert len(lines) > 10 and times == sorted(times)
    assert {line.split()[1] for line in lines} >= {"sim", "reach", "knowledge", "arbiter"}
    only = tendril("logs", str(out), "--agent", "knowledge", "--grep", "records loaded")
    assert [line.split()[1] for line in only.stdout.splitlines()] == ["knowledge"]
    assert tendril("logs", str(out), "--since", "23:59:59").stdout == ""
    wrong = tendril("logs", str(out), "--since", "yesterday")
    assert wrong.returncode == 2 and "--since 'yesterday': a time of day" in wrong.stderr
