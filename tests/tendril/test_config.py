import math
from pathlib import Path

import pytest

from tendril import config
from tendril.config import ConfigError


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "arm.toml"
    path.write_text(text)
    return path


def test_defaults_are_the_paper_arm():
    cfg = config.load()
    assert cfg.robot.sections == 3
    assert cfg.robot.section_length_mm == 84.0
    assert cfg.robot.sections * cfg.robot.section_length_mm == 252.0
    assert cfg.robot.outer_diameter_mm[0] == 50.0 and cfg.robot.outer_diameter_mm[-1] == 40.0
    assert cfg.robot.route_angle_deg == (0.0, 120.0, 240.0)
    assert cfg.motors.ids == tuple(range(1, 10))
    assert cfg.sensors.cone_deg == 25.0 and cfg.sensors.max_range_mm == 2000.0
    assert cfg.sensors.no_target_mm == 8190.0
    assert cfg.controller.steps_per_rotation == 100
    assert cfg.robot.max_bend_deg == 60.0
    # kappa_max: the section's inner side pressed to the solid length
    solid_gap = 1.0 - cfg.robot.solid_length_ratio
    assert all(math.isclose(k * d, solid_gap) for k, d in
               zip(cfg.robot.kappa_max_per_mm, cfg.robot.tendon_offset_mm, strict=True))


def test_a_file_overrides_only_what_it_names(tmp_path):
    cfg = config.load(write(tmp_path, "[controller]\nsteps_per_rotation = 50\n"
                                      "[robot]\ntendon_offset_mm = [21, 18.5, 16]\n"))
    assert cfg.controller.steps_per_rotation == 50
    assert cfg.robot.tendon_offset_mm == (21.0, 18.5, 16.0)
    assert isinstance(cfg.robot.tendon_offset_mm[0], float)
    assert cfg.robot.unit_length_mm == 42.0


def test_config_is_frozen():
    cfg = config.load()
    with pytest.raises(AttributeError):
        cfg.robot.sections = 4


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[robot]\nsprings = 3\n", ["robot.springs", "arm.toml", "unknown"]),
        ("[robots]\nsections = 3\n", ["robots", "arm.toml"]),
        ("[controller]\nsteps_per_rotation = 'many'\n", ["controller.steps_per_rotation", "int"]),
        ("[controller]\nsteps_per_rotation = 1.5\n", ["controller.steps_per_rotation", "int"]),
        ("[sim]\nseed = true\n", ["sim.seed", "int"]),
        ("[robot]\nunit_length_mm = nan\n", ["robot.unit_length_mm", "finite"]),
        ("[robot]\ntendon_offset_mm = [20, 18]\n", ["robot.tendon_offset_mm", "3 values"]),
        ("[robot]\ntendon_offset_mm = 20\n", ["robot.tendon_offset_mm", "list"]),
        ("[controller]\nstrategy = 'strong'\n", ["controller.strategy", "proportional"]),
        ("[motors]\ndirection = [1, 1, 1, 1, 1, 1, 1, 1, 2]\n", ["motors.direction"]),
        ("[robot]\nunit_length_mm = -4\n", ["robot.unit_length_mm", "positive"]),
        ("[sim]\nphysics = 'bullet'\n", ["sim.physics", "mujoco", "arm.toml"]),
        ("[mujoco]\nbend_friction_nm = -0.1\n", ["mujoco.bend_friction_nm", "negative"]),
        ("[mujoco]\nlinks_per_unit = 0\n", ["mujoco.links_per_unit", "positive"]),
        ("robot = 3\n", ["robot", "table"]),
        ("[robot\n", ["not valid TOML", "arm.toml"]),
    ],
)
def test_bad_files_name_the_key_and_the_file(tmp_path, text, words):
    with pytest.raises(ConfigError) as err:
        config.load(write(tmp_path, text))
    for word in words:
        assert word in str(err.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"nowhere\.toml"):
        config.load(tmp_path / "nowhere.toml")


def test_the_counts_the_protocol_carries_are_enforced(tmp_path):
    with pytest.raises(ConfigError, match="protocol carries 3 sections"):
        config.load(write(tmp_path, "[robot]\nsections = 4\n"))


def test_dump_reads_back_equal(tmp_path):
    cfg = config.override(config.load(), {"sim.seed": 7, "controller.strategy": "constant",
                                          "sim.scenario": 'a "quoted" \\ name'})
    path = tmp_path / "effective.toml"
    path.write_text(config.dump(cfg))
    assert config.load(path) == cfg


def test_overrides_are_checked_like_a_file():
    cfg = config.override(config.load(), {"sim.seed": 3, "robot.tendon_offset_mm": [1, 2, 3]})
    assert cfg.sim.seed == 3 and cfg.robot.tendon_offset_mm == (1.0, 2.0, 3.0)
    assert cfg.sim.tick_s == config.Sim().tick_s
    with pytest.raises(ConfigError, match=r"sim\.sede"):
        config.override(cfg, {"sim.sede": 3})
    with pytest.raises(ConfigError, match=r"'sim\.seed' must be int"):
        config.override(cfg, {"sim.seed": "three"})


def test_the_paper_profile_sets_the_paper_controller_and_a_wrong_profile_is_named(
        tmp_path, monkeypatch):
    paper = config.override(config.load(), config.profile("paper"))
    c = paper.controller
    assert (c.reach_goal, c.read_back, c.growth) == ("best_record", False, False)
    assert paper.robot.kappa_max_per_mm == (1.0, 1.0, 1.0)
    assert config.profile_names() == ["paper"]
    with pytest.raises(ConfigError, match="no profile 'papr' \\(there are: paper\\)"):
        config.profile("papr")
    (tmp_path / "typo.toml").write_text('"controller.grwth" = false\n')
    monkeypatch.setattr(config, "PROFILES", tmp_path)
    with pytest.raises(ConfigError, match=f"{tmp_path / 'typo.toml'}.*controller.grwth"):
        config.profile("typo")
