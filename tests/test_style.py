"""The whole tree passes `ruff check` with the project's settings (pyproject.toml), and the
project's requirements name the majors they were tested with."""

import itertools
import subprocess
import sys
import tomllib

from packaging.requirements import Requirement
from packaging.version import Version

from tests.conftest import ROOT


def test_ruff_check_is_clean():
    out = subprocess.run([sys.executable, "-m", "ruff", "check", "--output-format", "concise",
                          "."], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_every_dependency_is_bounded_to_the_majors_tested():
    """A `>=` alone lets in a new major nobody here has run (mujoco 4 and dynamixel-sdk 4
    came in so), and an unbounded ruff can fail the test above with no change here: every
    requirement of pyproject.toml, the test extra's too, has an upper bound."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = [*project["dependencies"], *itertools.chain.from_iterable(
        project["optional-dependencies"].values())]
    unbounded = [r for r in requirements if "<" not in r and "==" not in r]
    assert not unbounded, f"bound these to the majors tested: {unbounded}"
    loose = [r for r in project["optional-dependencies"]["test"] if not one_minor(Requirement(r))]
    assert not loose, f"pin these test tools to a minor (>=X.Y,<X.Y+1): {loose}"


def one_minor(requirement: Requirement) -> bool:
    """Whether `requirement` allows one minor release only: >=X.Y[.Z],<X.(Y+1)."""
    bounds = {s.operator: Version(s.version) for s in requirement.specifier}
    low, high = bounds.get(">="), bounds.get("<")
    return low is not None and high is not None and (high.major, high.minor) == (
        low.major, low.minor + 1)


def test_the_constraints_ci_installs_with_pin_every_requirement_within_its_bounds():
    """constraints.txt (.ci/run's PIP_CONSTRAINT) names one version of each requirement,
    inside the range pyproject.toml allows."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    pinned = dict(line.split("==") for line in (ROOT / "constraints.txt").read_text()
                  .splitlines() if line and not line.startswith("#"))
    pinned = {name.lower().replace("_", "-"): version for name, version in pinned.items()}
    for text in [*project["dependencies"], *project["optional-dependencies"]["test"]]:
        requirement = Requirement(text)
        version = pinned.get(requirement.name.lower())
        assert version is not None, f"constraints.txt pins no {requirement.name}"
        assert requirement.specifier.contains(version), (text, version)
