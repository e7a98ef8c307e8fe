"""The paper's figures drawn again (sim/paper_figures.py): what they show, checked on the
arm model where the answer is known, and each command writing its figure."""

from __future__ import annotations

import numpy as np

from sim import paper_figures
from tendril import config

CFG = config.load()


def test_the_observation_space_is_unobservable_below_reachable_at_the_tip_observable_far():
    """A 100 mm target's centre: just above the straight tip, touched; far above, only
    seen; low beside the base, out of every cone."""
    classes = paper_figures.observation_classes(CFG, 50.0, np.array([0.0, 200.0]),
                                                np.array([30.0, 305.0, 600.0]))
    assert classes[1, 0] == paper_figures.CLASSES.index("reachable")
    assert classes[2, 0] == paper_figures.CLASSES.index("observable, not reachable")
    assert classes[0, 1] == paper_figures.CLASSES.index("unobservable")


def test_the_closest_configurations_touch_the_reachable_placements_and_miss_the_rest():
    """paper_100 #1 is reachable (tagged so), #12 far above the arm (559 mm away)."""
    found = {(s, i): gap for s, i, _, _, gap in paper_figures.closest_configurations(CFG)}
    assert found[("paper_100", 1)] <= CFG.controller.contact_mm
    assert found[("paper_100", 12)] > 500.0


def test_the_figures_command_writes_its_figure(tmp_path):
    """Fig. 5's (the others take the physical arm's sweeps, or minutes of the workspace)."""
    path = tmp_path / "fig5.png"
    assert paper_figures.main(["5", "--out", str(path)]) == 0
    assert path.read_bytes()[:4] == b"\x89PNG"
