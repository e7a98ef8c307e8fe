"""The whole tree passes `ruff check` with the project's settings (pyproject.toml)."""

import subprocess
import sys

from tests.conftest import ROOT


def test_ruff_check_is_clean():
    out = subprocess.run([sys.executable, "-m", "ruff", "check", "--output-format", "concise",
                          "."], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
