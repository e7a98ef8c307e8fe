"""The experiment runner (issue 14): protocols, statistics, and trials run through a real
router by worker processes, each trial a whole `launch.py --sim` episode."""

import json
import re
import socket
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np
import pytest
from scipy import stats as scipy_stats

from agents import rerun_bridge as rb
from sim import paper_figures
from sim.experiments import protocol as protocols
from sim.experiments.figures import draw_trace
from sim.experiments.stats import paired, pairs_of, sensitivity, summary
from sim.experiments.trace import TraceError, cell_specs, section_bends, trace_cell
from sim.scenarios import load_scenario
from tendril.config import load as load_config
from tests.agents.test_rerun_bridge import read
from tests.conftest import ROOT, alive, cpu_hog, free_endpoint, wait_for

pytestmark = pytest.mark.timeout(600)

SMALL = """name = "small"
trials = 1
seed = 3
strategies = ["off", "proportional"]
settings = { "controller.rotations" = 1 }

[[scenarios]]
name = "default"
placements = [0]
"""
"""Two trials: the default target, one rotation of exploration, no and proportional
resistance on the same seed."""


def write(tmp_path, text: str, name: str = "protocol.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_protocol_expands_into_trials_paired_by_seed(tmp_path):
    path = write(tmp_path, SMALL.replace("trials = 1", "trials = 3") + """
[sweep]
"controller.contact_mm" = [3.0, 5.0]
""")
    specs = protocols.load(path).trial_specs()
    assert len(specs) == 2 * 2 * 3  # sweep points x strategies x trials
    assert [s.index for s in specs] == list(range(12))
    assert [s.seed for s in specs] == [3] * 4 + [4] * 4 + [5] * 4  # trial by trial
    assert [s.strategy for s in specs[:4]] == ["off", "proportional"] * 2  # the same seed
    assert specs[0].settings == ("controller.rotations=1", "controller.contact_mm=3.0")
    assert specs[2].settings[-1] == "controller.contact_mm=5.0"
    assert protocols.trial_config(specs[2]).controller.contact_mm == 5.0


def test_variants_change_one_setting_at_a_time_and_reachable_picks_table_i_s_targets(
        tmp_path):
    path = write(tmp_path, SMALL.replace("placements = [0]", 'placements = [0]\n'
                                         '[[scenarios]]\nname = "paper_100"\n'
                                         'placements = "reachable"') + """
[[variants]]
label = "defaults"
[[variants]]
"controller.growth" = false
[[variants]]
"controller.restore_mm" = 4.0
""")
    chosen = protocols.load(path)
    paper_100 = load_scenario("paper_100").placements
    assert dict(chosen.scenarios)["paper_100"] == tuple(
        n for n, p in enumerate(paper_100) if p.reachable and p.observable) != ()
    specs = chosen.trial_specs()
    cells = len(chosen.strategies) * (1 + len(dict(chosen.scenarios)["paper_100"]))
    assert len(specs) == 3 * cells
    assert [s.settings for s in specs[::cells]] == [
        ("controller.rotations=1",), ("controller.rotations=1", "controller.growth=false"),
        ("controller.rotations=1", "controller.restore_mm=4.0")]
    assert protocols.trial_config(specs[cells]).controller.growth is False
    assert protocols.trial_config(specs[2 * cells]).controller.growth is True
    assert chosen.point_labels() == {specs[0].settings: "defaults"}  # the labelled variant


def test_a_profile_sets_every_trial_under_the_protocols_own_settings(tmp_path):
    chosen = protocols.load(write(tmp_path, SMALL.replace(
        "trials = 1", 'trials = 1\nprofile = "paper"\n', 1)))
    spec = chosen.trial_specs()[0]
    assert spec.settings[-1] == "controller.rotations=1"
    assert "controller.read_back=false" in spec.settings
    assert protocols.trial_config(spec).controller.growth is False


@pytest.mark.parametrize(("old", "new", "said"), [
    ("trials = 1", "trials = 1\nspeed = 2", "speed: unknown key"),
    ('strategies = ["off", "proportional"]', 'strategies = ["off", "fast"]',
     "strategies: ['off', 'fast']: a list of off, constant"),
    ("controller.rotations", "controller.rotatons", "rotatons"),
    ("placements = [0]", "placements = [99]", "scenarios[0].placements: [99]"),
    ('name = "default"', 'name = "nowhere"', "scenarios[0].name: no scenario"),
    ("placements = [0]", 'placements = [0]\n[sweep]\n"sim.seed" = 4',
     "sweep: a table of config keys, each with a list of values"),
    ("placements = [0]", 'placements = [0]\n[[variants]]\n"controller.growth" = 1',
     "controller.growth"),
    ("placements = [0]", 'placements = [0]\n[[variants]]\nlabel = "a"\n[[variants]]\n'
     'label = "b"', "variants[1]: the same settings as an earlier variant"),
    ("trials = 1", 'trials = 1\nprofile = "papr"', "profile: no profile 'papr'"),
])
def test_a_wrong_protocol_is_refused_naming_the_file_and_the_key(tmp_path, old, new, said):
    path = write(tmp_path, SMALL.replace(old, new, 1))
    with pytest.raises(protocols.ProtocolError) as e:
        protocols.load(path)
    assert str(path) in str(e.value) and said in str(e.value), str(e.value)


def test_strategies_pair_over_the_same_placement_and_seed():
    def row(strategy, seed, best, placement=0):
        return {"strategy": strategy, "seed": seed, "best_distance_mm": best,
                "placement": placement, "scenario": "s", "settings": [], "failure": ""}

    rows = [row("off", 0, 4.0), row("off", 1, 6.0), row("off", 2, 5.0),
            row("proportional", 2, 3.0), row("proportional", 0, 3.5),
            row("proportional", 1, 4.0), row("proportional", 9, 1.0)]  # seed 9: no pair
    first, second = pairs_of(rows, "best_distance_mm", "off", "proportional")
    assert (first, second) == ([4.0, 6.0, 5.0], [3.5, 4.0, 3.0])
    result = paired(first, second)
    assert result.difference.mean == pytest.approx(-1.5)  # proportional comes closer
    assert result.p == pytest.approx(scipy_stats.ttest_rel(second, first).pvalue)
    low, high = summary([-0.5, -2.0, -2.0]).ci
    assert low < -1.5 < high


def test_the_sensitivity_says_at_which_settings_each_conclusion_of_the_paper_holds():
    """Constant comes 2 mm farther than proportional at the defaults, 2 mm closer with a
    restoring length of 4 mm (seed by seed, with a spread): the report counts both."""
    rows = []
    for point, constant_mm in (((), 7.0), (("controller.restore_mm=4.0",), 3.0)):
        for seed in range(4):
            for strategy, best in (("off", 5.0), ("constant", constant_mm + 0.1 * seed),
                                   ("proportional", 5.0 - 0.1 * seed)):
                rows.append({"index": len(rows), "settings": list(point), "strategy": strategy,
                             "scenario": "s", "placement": 0, "seed": seed, "failure": "",
                             "best_distance_mm": best, "tip_speed_mm_per_s": 1.0})
    lines = sensitivity(rows, lambda scenario, placement: "reachable")
    table = [line for line in lines if line.startswith("| defaults") or
             line.startswith("| controller.restore_mm=4.0")]
    assert table[0].split(" | ")[2].startswith("-2.30 [") and \
        table[1].split(" | ")[2].startswith("+1.70 [")
    assert ("- Proportional resistance comes closer than constant: the paper's sign at 1 of "
            "2 settings, significantly at 1 (defaults); significantly the other way at "
            "controller.restore_mm=4.0.") in lines
    assert ("- Proportional resistance holds the tip steadier than none: the paper's sign at "
            "0 of 2 settings, significantly at 0.") in lines  # no difference: no sign
    assert sensitivity([r for r in rows if not r["settings"]], lambda s, p: "reachable") == []


def run(protocol, out, workers: int, *more: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim.experiments", "run", str(protocol),
                           "--workers", str(workers), "--out", str(out), *more], cwd=ROOT,
                          capture_output=True, text=True, timeout=500)


def results(out) -> list[dict]:
    """The rows of a run, without what depends on who ran them and when."""
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    return sorted(({k: v for k, v in r.items() if k not in ("worker", "wall_s", "received_at")}
                   for r in rows), key=lambda r: r["index"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[object, list[dict]]:
    """The small protocol run by one worker of the runner's own: (protocol file, rows)."""
    folder = tmp_path_factory.mktemp("experiment")
    protocol = write(folder, SMALL)
    one = run(protocol, folder / "one", workers=1)
    assert one.returncode == 0, one.stdout + one.stderr
    rows = results(folder / "one")
    assert [(r["strategy"], r["seed"], r["failure"]) for r in rows] == \
        [("off", 3, ""), ("proportional", 3, "")]
    assert all(r["best_distance_mm"] is not None and r["ticks"] > 300 for r in rows)
    csv_lines = (folder / "one" / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 3 and "best_distance_mm" in csv_lines[0]
    report = (folder / "one" / "report.md").read_text()
    assert "off vs proportional" in report and "+2.77 ± 0.57" in report  # beside the paper's
    assert re.search(r"Software of the machine that wrote this report: python [\d.]+ .*numpy "
                     r"[\d.]+, scipy [\d.]+, mujoco [\d.]+", report)
    assert re.search(r"\| reachable \| tip speed, last 1 s \(mm/s\) \| -? \| [-\d.]+ ± ", report)
    for figure in ("strategies.png", "placements.png"):
        assert (folder / "one" / figure).read_bytes()[:4] == b"\x89PNG" and figure in report
    again = run(protocol, folder / "one", workers=1)  # nothing left to run
    assert again.returncode == 0 and "2 trials (2 done before)" in again.stdout, again.stdout
    assert results(folder / "one") == rows
    return protocol, rows


def test_two_workers_from_elsewhere_beside_a_cpu_hog_one_killed_mid_trial_give_the_same(
        reference, tmp_path):
    """The runner with no worker of its own; two join by --connect, as from other machines,
    and run the trials side by side beside a CPU hog; the first is killed during its
    trial, which the other then runs too. The results are those of one worker alone."""
    protocol, rows = reference
    endpoint = free_endpoint()

    def worker(name: str) -> subprocess.Popen:
        log = (tmp_path / f"{name}.log").open("w")
        return subprocess.Popen([sys.executable, "-m", "sim.experiments", "worker", "--connect",
                                 endpoint, "--experiment", "small", "--out",
                                 str(tmp_path / name)], cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT)

    with cpu_hog():
        runner = subprocess.Popen(
            [sys.executable, "-m", "sim.experiments", "run", str(protocol), "--workers", "0",
             "--listen", endpoint, "--out", str(tmp_path / "run")], cwd=ROOT,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        doomed = worker("doomed")
        wait_for(lambda: "trial" in (tmp_path / "doomed.log").read_text(), 60,
                 "the first worker's trial")
        survivor = worker("survivor")
        trial = int(re.search(r"trial (\d+)", (tmp_path / "doomed.log").read_text()).group(1))
        agents_of_doomed = wait_for(lambda: agents_of(doomed.pid), 30, "its episode")
        doomed.kill()  # its trial's episode is starting: at once (a 2 s wait for "mid-episode"
        # outlasted both trials of one rotation in a CI run, and nothing was left to hand on)
        output, _ = runner.communicate(timeout=400)
    assert runner.returncode == 0, output
    assert survivor.wait(60) == 0
    assert re.search(rf"worker \S+ went away with trial {trial}: back in the queue", output), \
        output
    assert results(tmp_path / "run") == rows
    workers = {r["worker"] for r in map(json.loads, (tmp_path / "run" / "results.jsonl")
                                        .read_text().splitlines())}
    assert workers == {f"{socket.gethostname()}-{survivor.pid}"}
    wait_for(lambda: not alive(agents_of_doomed), 30, "the killed worker's agents to stop")


def test_a_protocol_run_in_two_shards_and_merged_gives_the_same_results_csv(reference,
                                                                           tmp_path):
    """The small protocol as two shards (`--shard 0/2`, `--shard 1/2`) at once beside a CPU
    hog, each its own runner, router, worker and folder, as two jobs of a job array; their
    folders merged by `report` give the results.csv of the run in one (quiet), byte for
    byte."""
    protocol, _ = reference
    with cpu_hog():
        shards = [subprocess.Popen([sys.executable, "-m", "sim.experiments", "run", str(protocol),
                                    "--workers", "1", "--out", str(tmp_path / f"shard-{i}"),
                                    "--shard", f"{i}/2"], cwd=ROOT, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True) for i in (0, 1)]
        outputs = [shard.communicate(timeout=500)[0] for shard in shards]
    for shard, output in zip(shards, outputs, strict=True):
        assert shard.returncode == 0, output
        assert "1 trials (shard " in output, output
    assert [r["index"] for r in results(tmp_path / "shard-0")] == [0]
    assert [r["index"] for r in results(tmp_path / "shard-1")] == [1]
    merged = subprocess.run([sys.executable, "-m", "sim.experiments", "report",
                             str(tmp_path / "shard-0"), str(tmp_path / "shard-1"), "--out",
                             str(tmp_path / "merged")], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert merged.returncode == 0, merged.stdout + merged.stderr
    whole = protocol.parent / "one" / "results.csv"
    assert (tmp_path / "merged" / "results.csv").read_bytes() == whole.read_bytes()
    bad = run(protocol, tmp_path / "bad", 1, "--shard", "2/2")
    assert bad.returncode == 2 and "--shard 2/2: expected I/N with 0 <= I < N" in bad.stderr


def test_without_growth_the_reaching_holds_the_best_record_s_bend(tmp_path):
    """The paper's reach rule (`controller.reach_goal = "best_record"`) on the small
    protocol's proportional trial, as is and as a variant with `controller.growth = false`:
    the same exploration and best record; the reaching then holds that bend, so the
    episode is shorter by the growth's whole steps."""
    paper = SMALL.replace('["off", "proportional"]', '["proportional"]').replace(
        '"controller.rotations" = 1', '"controller.rotations" = 1, '
        '"controller.reach_goal" = "best_record"')
    protocol = write(tmp_path, paper + '[[variants]]\nlabel = "grown"\n'
                     '[[variants]]\n"controller.growth" = false\n'
                     '[predictions]\n"the growth" = "the held bend ends farther"\n')
    done = run(protocol, tmp_path / "run", workers=1)
    assert done.returncode == 0, done.stdout + done.stderr
    grown, held = results(tmp_path / "run")
    report = (tmp_path / "run" / "report.md").read_text()
    said = re.search(r"Predictions, as the protocol wrote them, recorded (.+) UTC, before the "
                     r"first result at (.+) UTC:\n\n- the growth: the held bend ends "
                     r"farther\n", report)
    assert said and said[1] <= said[2], report
    assert "| grown | " in report
    assert "## Table I at the placement" not in report  # one strategy: no pair to test
    assert held["settings"] == ["controller.rotations=1", 'controller.reach_goal="best_record"',
                                "controller.growth=false"]
    assert held["best_sensed_mm"] == grown["best_sensed_mm"]  # the same exploration
    growth_ticks = load_config().controller.growth_ticks
    steps, rest = divmod(grown["ticks"] - held["ticks"], growth_ticks)
    assert steps >= 1 and rest == 0, (grown["ticks"], held["ticks"])


def test_a_variant_of_one_strategy_shares_the_others_from_the_first(tmp_path):
    """The gain series' shape: proportional alone at a tenth of kappa_max, none shared from
    the first variant. The sharing holds because kappa_max reaches no other strategy: none
    run at that kappa_max on its own is, field for field, the first variant's none."""
    gain = SMALL + ('[[variants]]\nlabel = "literal"\n[[variants]]\nlabel = "x10"\n'
                    'strategies = ["proportional"]\n'
                    '"robot.kappa_max_per_mm" = [0.00225, 0.0025, 0.0028125]\n')
    chosen = protocols.load(write(tmp_path, gain))
    assert [(s.strategy, s.settings[-1]) for s in chosen.trial_specs()] == [
        ("off", "controller.rotations=1"), ("proportional", "controller.rotations=1"),
        ("proportional", "robot.kappa_max_per_mm=[0.00225, 0.0025, 0.0028125]")]
    done = run(chosen.path, tmp_path / "gain", workers=1)
    assert done.returncode == 0, done.stdout + done.stderr
    off, literal, strong = results(tmp_path / "gain")
    assert strong["final_distance_mm"] != literal["final_distance_mm"]  # the gain acts
    report = (tmp_path / "gain" / "report.md").read_text()
    assert "3 trials, 0 failed (1 rows more shared" in report, report
    assert re.search(r"\| x10 \| - \| - \| [-+][\d.]+ \[.*\(n 1\) \|", report), report
    alone = write(tmp_path, SMALL.replace('["off", "proportional"]', '["off"]').replace(
        '"controller.rotations" = 1', '"controller.rotations" = 1, '
        '"robot.kappa_max_per_mm" = [0.00225, 0.0025, 0.0028125]'), "alone.toml")
    done = run(alone, tmp_path / "alone", workers=1)
    assert done.returncode == 0, done.stdout + done.stderr
    [off_alone] = results(tmp_path / "alone")
    unlike = {"experiment", "settings", "index"}
    assert {k: v for k, v in off_alone.items() if k not in unlike} == \
        {k: v for k, v in off.items() if k not in unlike}


def test_a_variant_of_some_strategies_takes_the_others_from_an_earlier_one_of_all(tmp_path):
    with pytest.raises(protocols.ProtocolError, match=r"variants\[0\]\.strategies"):
        protocols.load(write(tmp_path, SMALL + '[[variants]]\nstrategies = ["off"]\n'))
    with pytest.raises(protocols.ProtocolError, match=r"variants\[2\]\.others_from: 'c'.*"
                                                      r"labelled so: 'a', 'b'"):
        protocols.load(write(tmp_path, SMALL + '[[variants]]\nlabel = "a"\n[[variants]]\n'
                             'label = "b"\n"controller.growth" = false\n[[variants]]\n'
                             'strategies = ["off"]\nothers_from = "c"\n'
                             '"controller.contact_mm" = 4.0\n'))
    chosen = protocols.load(write(tmp_path, SMALL + '[[variants]]\nlabel = "a"\n[[variants]]\n'
                                  'label = "b"\n"controller.growth" = false\n[[variants]]\n'
                                  'strategies = ["off"]\nothers_from = "b"\n'
                                  '"controller.growth" = false\n"controller.contact_mm" = 4.0\n'
                                  '[sweep]\n"controller.restore_mm" = [2.0, 3.0]\n'))
    assert chosen.shares() == {
        ("controller.rotations=1", "controller.growth=false", "controller.contact_mm=4.0",
         f"controller.restore_mm={mm}"):
        (("controller.rotations=1", "controller.growth=false", f"controller.restore_mm={mm}"),
         ("proportional",)) for mm in ("2.0", "3.0")}
    assert [s.strategy for s in chosen.trial_specs()[-2:]] == ["off", "off"]


def agents_of(worker: int) -> int | None:
    """The pid of a worker's composed agents, once it runs them."""
    found = subprocess.run(["pgrep", "-P", str(worker), "-f", "tendril.compose"],
                           capture_output=True, text=True).stdout.split()
    return int(found[0]) if found else None


def test_each_section_s_bend_is_read_off_the_backbone_of_a_known_arc():
    """Three planar sections of 100 mm bent to 2, 5 and 8 per metre (the tangent turning
    smoothly from one to the next), 10 points each, the whole tilted out of the xz-plane."""
    kappa, per = np.array([2e-3, 5e-3, 8e-3]), 10
    steps = np.repeat(kappa, per) * 10.0  # the tangent's turn along each 10 mm chord
    heading = np.concatenate([[0.0], np.cumsum(steps)])[:-1] + steps / 2
    chords = 10.0 * np.stack([np.sin(heading), np.zeros_like(heading), np.cos(heading)], 1)
    tilt = np.array([[1.0, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    backbone = np.vstack([[0.0, 0, 0], np.cumsum(chords, axis=0)]) @ tilt.T
    angle, curvature = section_bends(backbone[None], 3)
    assert curvature[0] == pytest.approx(kappa, rel=1e-9)
    assert angle[0] == pytest.approx(kappa * 100.0, rel=1e-9)
    with pytest.raises(TraceError, match="31 chords does not split into 2"):
        section_bends(np.vstack([backbone, backbone[-1:] + 1.0]), 2)


def test_a_cell_not_in_the_protocol_is_refused_naming_its_cells(reference):
    protocol, _ = reference
    done = subprocess.run([sys.executable, "-m", "sim.experiments", "trace", str(protocol),
                           "--scenario", "default", "--placement", "5"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "no trial of default placement 5 seed 3: its cells are default 0" in done.stderr


def test_a_traced_cell_is_the_protocol_s_trials_with_their_figures_and_recordings(
        reference, tmp_path):
    """The small protocol's cell traced: each strategy's trace is its trial's episode (the
    same best distance, to the bit), the four figures are drawn, and each strategy's Rerun
    recording holds the sections' curvature over the episode."""
    protocol, rows = reference
    traces = trace_cell(cell_specs(protocols.load(protocol), "default", 0, 3), tmp_path)
    assert [t.spec.strategy for t in traces] == [r["strategy"] for r in rows]
    for trace, row in zip(traces, rows, strict=True):
        assert len(trace.tip_mm) == row["ticks"] + 1
        assert float(trace.distance_mm[trace.reach_tick:].min()) == row["best_distance_mm"]
        origins, sensed, true = trace.observations()
        assert len(sensed) == sum(r.sensed_mm is not None for r in trace.records) > 100
        ranges = np.linalg.norm(sensed - origins, axis=1)
        assert np.allclose(ranges, [r.sensed_mm for r in trace.records if r.sensed_mm])
        (target,) = trace.targets
        on_it = np.linalg.norm(true - target.center_mm, axis=1)
        assert np.allclose(on_it, target.radius_mm)  # the true points are on the surface
        recorded = read(tmp_path / row["strategy"] / rb.RECORDING)[rb.CURVATURE]
        assert max(r["tick"] for r in recorded if "tick" in r) > 0.9 * row["ticks"]
    drawn = draw_trace(traces, tmp_path)
    for figure in drawn:
        assert figure.read_bytes()[:4] == b"\x89PNG", figure
    fig6 = paper_figures.trial_figure(6, drawn, tmp_path / "fig6.png")  # the paper's Fig. 6
    exploration, sections = (mpimg.imread(tmp_path / f"{name}.png")
                             for name in paper_figures.TRIAL_PANELS[6])
    width, height = mpimg.imread(fig6).shape[1::-1]
    assert width / height > 0.8 * (exploration.shape[1] / exploration.shape[0]
                                   + sections.shape[1] / sections.shape[0])  # side by side
