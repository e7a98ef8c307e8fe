"""Several episodes from one launcher (`--episodes N`, `--episodes 0` until stopped), and
stopping it the way a user does: Ctrl-C, with its output piped into `tee` (issue 16).
Real router, every agent a process."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from sim.world import placed_targets, placement_of
from tendril import config
from tendril.figure import episode_figure
from tendril.knowledge_store import knowledge_path, load
from tests.conftest import ROOT, alive, cpu_hog, free_endpoint, rss_mb, wait_for

pytestmark = pytest.mark.timeout(600)

SHORT = ("--scenario", "paper_160", "--seed", "5", "--set", "controller.rotations=1",
         "--without", "rerun_bridge", "--quiet")
"""Short episodes (one rotation) among the five placements of the 160 mm target."""
COMPOSED = ("--compose", "all")
"""For the tests of what a launcher does from episode to episode: the agents in one
process, the same episodes byte for byte (tests/test_lockstep.py) for a third of the CPU.
The loop until Ctrl-C and the Ctrl-C tests run every agent in its own process."""
CONDITIONS = ("episode", "wall_s")
"""Fields of a summary that differ between equal episodes run apart."""


def launch_episodes(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "launch.py", "--sim", "--listen", free_endpoint(),
                           "--timeout", "300", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=400, **kwargs)


def summary(folder) -> dict:
    return json.loads((folder / "summary.json").read_text())


def test_the_launcher_s_memory_is_flat_across_twenty_episodes_with_their_figures(tmp_path):
    """Each episode's figure is drawn by a process of its own (tendril.figure): drawn in
    the launcher, matplotlib took its RSS from 100 to 121 MB over 20 episodes (60 without
    figures). After 20 composed episodes the launcher's RSS is within 5 MB of its RSS
    after 2, and every episode has its figure."""
    out = tmp_path / "soak"
    launcher = subprocess.Popen([sys.executable, "launch.py", "--sim", "--listen",
                                 free_endpoint(), *SHORT, *COMPOSED, "--episodes", "20",
                                 "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    rss = {}
    for line in launcher.stdout:
        if done := re.match(r"tendril: episode (\d+) done", line):
            rss[int(done[1]) + 1] = rss_mb(launcher.pid)
    assert launcher.wait(60) == 0 and len(rss) == 20, rss
    print(f"launcher RSS after 2 episodes {rss[2]:.1f} MB, after 20 {rss[20]:.1f} MB")
    assert rss[20] - rss[2] < 5.0, rss
    for n in range(20):
        assert (out / f"episode-{n:03d}" / "episode.png").read_bytes()[:4] == b"\x89PNG"


def test_each_of_n_episodes_is_the_episode_of_its_placement_run_alone_beside_a_cpu_hog(
        tmp_path):
    """`--episodes 2` from placement 1 runs placements 1 and 2, each in its folder with its
    summary, and stops. Its second episode is byte for byte the single episode of
    placement 2 named by name, run beside a CPU hog: the same knowledge base, the same
    summary."""
    loop = launch_episodes(*SHORT, *COMPOSED, "--placement", "1", "--episodes", "2",
                           "--out", str(tmp_path / "loop"))
    assert loop.returncode == 0, loop.stdout + loop.stderr
    first, second = summary(tmp_path / "loop" / "episode-000"), \
        summary(tmp_path / "loop" / "episode-001")
    assert (first["placement_index"], second["placement_index"]) == (1, 2)
    assert (first["seed"], second["seed"]) == (5, 5)
    assert second["placement"] == "az240-r150-z420"
    assert {k: second[k] for k in ("scenario", "backend", "mode", "episode", "lockstep")} == {
        "scenario": "paper_160", "backend": "kinematic", "mode": "sim", "episode": 1,
        "lockstep": True}
    lines = (tmp_path / "loop" / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == [first, second]
    assert "tendril: 2 episodes, reached" in loop.stdout
    for n in (0, 1):  # a figure beside each summary, for a user who opens no viewer
        assert (tmp_path / "loop" / f"episode-00{n}" / "episode.png").read_bytes()[:8] == \
            b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "loop" / "episode-002").exists()
    folder = tmp_path / "loop" / "episode-001"  # what its marks are, and why sensed is above
    cfg = config.load(folder / "config.toml")
    figure = episode_figure(cfg, load(knowledge_path(folder, "arm0"), logging.getLogger()),
                            placed_targets(cfg, placement_of(cfg)), second)
    above, _, distance = figure.axes
    assert {"exploring", "reaching", "the tip at the end", "target"} <= {
        t.get_text() for t in above.get_legend().get_texts()}
    assert any(t.get_text().startswith("final, true ") and t.get_text().endswith(
        " mm (arm to target)") for t in distance.get_legend().get_texts())
    assert any("stays above the true gap" in t.get_text() for t in distance.texts)

    with cpu_hog():
        alone = launch_episodes(*SHORT, *COMPOSED, "--placement", "az240-r150-z420",
                                "--out", str(tmp_path / "one"))
    assert alone.returncode == 0, alone.stdout + alone.stderr
    single = summary(tmp_path / "one")
    assert {k: v for k, v in single.items() if k not in CONDITIONS} == \
        {k: v for k, v in second.items() if k not in CONDITIONS}
    kb = "knowledge.arm0.msgpack"
    assert (tmp_path / "one" / kb).read_bytes() == (tmp_path / "loop" / "episode-001" / kb
                                                    ).read_bytes()


def test_episodes_0_runs_episodes_until_ctrl_c_with_the_seed_counted_up(tmp_path, launch):
    """With sim.vary = "seed" each episode keeps the placement and takes the next seed; the
    launcher goes on until Ctrl-C, and every episode done has its summary."""
    run = launch("--sim", "--listen", free_endpoint(), *SHORT, "--placement", "2",
                 "--set", 'sim.vary="seed"', "--episodes", "0", "--out", str(tmp_path))
    run.wait_line("tendril: episode 1: scenario paper_160, placement az240-r150-z420, seed 6",
                  timeout_s=300)
    run.proc.send_signal(signal.SIGINT)
    assert run.wait(30) == 0, run.output()
    first = summary(tmp_path / "episode-000")
    assert (first["seed"], first["placement"]) == (5, "az240-r150-z420")
    assert "tendril: episode 0 done: " in run.output()
    assert re.search(r"tendril: \d+ episodes?, reached \d+, failed 0", run.output())


def started_pids(output: str) -> list[int]:
    return [int(pid) for pid in re.findall(r"started \w+.*, pid (\d+)", output)]


@pytest.mark.alone
@pytest.mark.parametrize("order", ["together", "tee first"])
def test_ctrl_c_stops_a_launcher_piped_into_tee_within_3_s(tmp_path, order):
    """`python launch.py --sim --episodes 0 | tee log`, then Ctrl-C: the terminal's SIGINT
    reaches the launcher and tee together (or tee has gone first): the launcher and every
    agent are gone within 3 s, with no traceback."""
    log, errors = tmp_path / "log", tmp_path / "stderr"
    shell = subprocess.Popen(
        ["bash", "-c", f"{sys.executable} launch.py --sim --listen {free_endpoint()} "
         f"--episodes 0 --out {tmp_path / 'run'} 2>{errors} | tee {log} >/dev/null"],
        cwd=ROOT, start_new_session=True)
    try:
        wait_for(lambda: "agents live" in log.read_text() if log.exists() else False, 120,
                 "every agent live")
        time.sleep(1.0)  # the episode under way, every agent talking
        pids = started_pids(log.read_text())
        launcher = int(subprocess.check_output(
            ["pgrep", "-g", str(shell.pid), "-f", "launch.py"], text=True).split()[0])
        if order == "tee first":
            subprocess.run(["pkill", "-g", str(shell.pid), "-x", "tee"], check=True)
            time.sleep(0.5)
        began = time.monotonic()
        os.killpg(shell.pid, signal.SIGINT)
        wait_for(lambda: not alive(launcher) and not any(alive(p) for p in pids), 10,
                 "the launcher and its agents gone")
        took = time.monotonic() - began
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(shell.pid, signal.SIGKILL)
        shell.wait()
    assert took <= 3.0, f"{took:.1f} s"
    assert "Traceback" not in errors.read_text() + log.read_text()
    assert len(pids) == 8


def test_a_run_of_episodes_whose_launcher_was_killed_resumes_at_the_unfinished_one(
        tmp_path, launch):
    """The launcher killed (SIGKILL) in episode 1 of 2: `--resume` resumes episode 1 from
    its agents' journals; every episode has its summary, once."""
    longer = ("--set", "controller.rotations=2")  # 600 ticks of exploration to be killed in
    first = launch("--sim", "--listen", free_endpoint(), *SHORT, *COMPOSED, *longer,
                   "--episodes", "2", "--out", str(tmp_path))
    first.wait_line("tendril: episode 1: ", timeout_s=300)
    first.wait_line("agents live", after=len(first.lines) - 1, timeout_s=120)
    time.sleep(0.5)  # the episode under way, its journals written
    first.proc.kill()
    first.proc.wait()
    pids = started_pids(first.output())
    wait_for(lambda: not any(alive(p) for p in pids), 30, "the orphaned agents gone")
    assert (tmp_path / "episode-000" / "summary.json").exists()
    assert not (tmp_path / "episode-001" / "summary.json").exists()

    resumed = launch_episodes(*SHORT, *COMPOSED, *longer, "--episodes", "2", "--resume",
                              "--out", str(tmp_path))
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "tendril: episode 1: " in resumed.stdout and "episode 0:" not in resumed.stdout
    logs = (tmp_path / "episode-001" / "logs" / "composed.log").read_text()
    assert re.search(r"resumed from .*journal.* entries replayed", logs), logs
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(line)["episode"] for line in lines] == [0, 1]
    assert "tendril: 1 episode, reached" in resumed.stdout  # this launcher's
