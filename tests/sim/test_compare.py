"""`python -m sim.compare`: the same number for every trial, one episode at a time or two."""

import json
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.timeout(900)


def compare(tmp_path, jobs: int) -> dict:
    out = tmp_path / f"jobs{jobs}"
    run = subprocess.run([sys.executable, "-m", "sim.compare", "--scenarios", "paper_100",
                          "--placements", "0,5", "--strategies", "constant",
                          "--set", "controller.rotations=1", "--jobs", str(jobs),
                          "--out", str(out), "--report", str(out / "report.md")],
                         cwd=ROOT, capture_output=True, text=True, timeout=800)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "| paper_100 |" in (out / "report.md").read_text()
    trials = json.loads((out / "trials.json").read_text())
    for trial in trials:
        trial.pop("wall_s")
    return {(t["placement"], t["strategy"]): t for t in trials}


def test_every_trial_is_the_same_run_alone_or_beside_another(tmp_path):
    alone, beside = compare(tmp_path, 1), compare(tmp_path, 2)
    assert sorted(alone) == [(0, "constant"), (5, "constant")]
    assert beside == alone
