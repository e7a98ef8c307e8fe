"""Defence in depth, secure mode or not: what a stranger on the network sends during a lockstep
episode (a far-future tick, a stray liveliness token, a 10 MB payload, a 200k-target
disturbance) leaves the episode byte for byte the clean one, and the agent it reached says
so. Real router, every agent a process (docs/protocol.md, Transport and Lockstep). The rate
of the ticks with the attack on against off is a figure of the wall clock:
`python -m benchmarks.defence` measures it."""

from __future__ import annotations

import pytest

from benchmarks.defence import ATTACKS, on_and_off
from tests.conftest import cpu_hog
from tests.test_lockstep import SHORT, episode

pytestmark = pytest.mark.timeout(900)

CLEAN: list[tuple[dict, str]] = []
"""(summary, goal digest) of the clean run."""


@pytest.mark.parametrize("attack", ATTACKS)
def test_a_strangers_message_during_an_episode_leaves_it_the_same(
        network, tmp_path, attack):
    """The episode beside the attack and a CPU hog is the clean, quiet one byte for byte, and
    the attack is said in the log of the agent it reached, in lines of readable length."""
    if not CLEAN:
        CLEAN.append(episode(network, tmp_path, "clean", *SHORT)[:2])
    make, agent, said = ATTACKS[attack]
    with cpu_hog(), on_and_off(make, network[0], []):
        summary, goals, _ = episode(network, tmp_path, attack, *SHORT, "--stall", "3",
                                    clean=False)
    assert (summary, goals) == CLEAN[0]
    logs = {p.stem: p.read_text() for p in (tmp_path / attack / "logs").glob("*.log")}
    if agent:
        assert said in logs[agent], logs[agent][-3000:]
    for name, text in logs.items():
        assert max(map(len, text.splitlines())) < 400, name
