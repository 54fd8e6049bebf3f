"""Config loading: every error path gives one line naming the file, the key, the expectation."""

import pytest
from pydantic import ValidationError

from colibri_core.config import ConfigError, config_dir, load_config, parse_sets, save_config
from colibri_core.schemas import RobotConfig, TrocarEyeConfig, load_robot_config, load_trocar_config


def _one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_bundled_defaults_load():
    robot = load_robot_config()
    assert robot.limits.x_mm[0] < robot.limits.x_mm[1]
    te = load_trocar_config()
    assert te.eye.trocar_posterior_to_limbus_mm == 3.5  # the paper's placement
    assert te.trocar.lumen_diameter_mm < te.trocar.hub_diameter_mm
    assert te.eye.globe_diameter_mm == pytest.approx(24.0, abs=1.0)
    for name in ("camera.yaml", "hand_eye.yaml", "robot.yaml", "trocar_23g.yaml"):
        assert (config_dir() / name).is_file()


@pytest.mark.parametrize(
    "text, needle",
    [
        ("max_velocityy: {translation: 1, tilt: 1}\n", "key 'max_velocityy': unknown key"),
        ("max_velocity: {translation: 1}\n", "key 'max_velocity.tilt': required key is missing"),
        ("max_velocity: {translation: fast, tilt: 1}\n", "key 'max_velocity.translation': expected a valid number"),
        ("max_velocity: {translation: -4, tilt: 1}\n", "'max_velocity.translation': expected greater than 0, got -4"),
        ("limits: {x_mm: [5, -5]}\n", "x_mm: lower limit must be < upper limit"),
        ("settling_time_s: [1, 2]\n", "key 'settling_time_s'"),
        ("- just\n- a list\n", "expected a mapping"),
        ("limits: {x_mm: [1, 2\n", "not valid YAML (line"),
    ],
)
def test_robot_config_errors(tmp_path, text, needle):
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(path, RobotConfig)
    line = _one_line(exc)
    assert line.startswith(str(path) + ":")
    assert needle in line


def test_trocar_consistency_check(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text("trocar: {cannula_inner_diameter_mm: 0.9, cannula_outer_diameter_mm: 0.7}\n")
    with pytest.raises(ConfigError) as exc:
        load_config(path, TrocarEyeConfig)
    assert "cannula_inner_diameter_mm must be < cannula_outer_diameter_mm" in _one_line(exc)


def test_missing_file_and_binary_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml", RobotConfig)
    bad = tmp_path / "bin.yaml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError):
        load_config(bad, RobotConfig)


def test_overrides_and_round_trip(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text("max_velocity: {translation: 2.0, tilt: 0.1}\n")
    cfg = load_config(path, RobotConfig, overrides={"max_velocity": {"tilt": 0.2}})
    assert cfg.max_velocity.translation == 2.0 and cfg.max_velocity.tilt == 0.2
    out = tmp_path / "resolved.yaml"
    save_config(cfg, out)
    assert load_config(out, RobotConfig) == cfg
    with pytest.raises(ConfigError, match="key 'max_velocity.tilt'"):
        load_config(path, RobotConfig, overrides={"max_velocity": {"tilt": "x"}})


# --- booleans are not numbers; every bundled default loads through its schema


@pytest.mark.parametrize(
    "text, needle",
    [
        ("max_velocity: {translation: true, tilt: 1}\n", "key 'max_velocity.translation': expected a number"),
        ("settling_time_s: false\n", "key 'settling_time_s': expected a number"),
        ("limits: {x_mm: [true, 5]}\n", "key 'limits.x_mm': expected numbers"),
        ("home_position: [0, 0, 0, 0, yes]\n", "key 'home_position': expected numbers"),
    ],
)
def test_a_boolean_is_not_a_number(tmp_path, text, needle):
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(path, RobotConfig)
    assert needle in _one_line(exc) and "not true/false" in _one_line(exc)


def test_a_boolean_is_not_a_count_and_booleans_stay_booleans(tmp_path):
    from colibri_core.config import config_from_dict
    from colibri_gen.config import GenConfig

    with pytest.raises(ConfigError, match="key 'count': expected an integer"):
        config_from_dict({"count": True}, GenConfig, "gen.yaml")
    with pytest.raises(ConfigError, match="key 'workers.count': expected an integer"):
        config_from_dict({"workers": {"count": False}}, GenConfig, "gen.yaml")
    cfg = config_from_dict({"count": 3, "distortion": {"apply": False}}, GenConfig, "gen.yaml")
    assert cfg.count == 3 and cfg.distortion.apply is False
    with pytest.raises(ValidationError, match="expected an integer"):  # assignment is validated too
        cfg.count = True
    assert cfg.count == 3


def _bundled_schemas():
    """Every bundled default YAML with the loader of its schema."""
    from colibri_core.camera import CameraModel
    from colibri_core.transforms import load_transform_yaml
    from colibri_dock.config import DockConfig
    from colibri_gen.config import GenConfig

    def schema(model):
        return lambda p: load_config(p, model)

    out = {"camera.yaml": CameraModel.from_yaml, "hand_eye.yaml": load_transform_yaml,
           "robot.yaml": schema(RobotConfig), "trocar_23g.yaml": schema(TrocarEyeConfig),
           "gen/": schema(GenConfig), "dock/": schema(DockConfig)}
    try:
        from colibri_train.pose.task import PoseConfig
        from colibri_train.tep.task import TepConfig

        out.update({"train/pose": schema(PoseConfig), "train/tep": schema(TepConfig),
                    "train/shipped/tep": schema(TepConfig), "train/shipped/pose": schema(PoseConfig)})
    except ImportError:  # a slim install without torch has no training schemas
        pass
    return out


def test_every_bundled_config_loads_through_its_schema():
    loaders = _bundled_schemas()
    files = sorted(config_dir().rglob("*.yaml"))
    assert len(files) >= 8
    for path in files:
        rel = path.relative_to(config_dir()).as_posix()
        key = max((k for k in loaders if rel.startswith(k)), key=len, default=None)
        assert key is not None, f"{rel}: no schema known for this bundled config"
        loaders[key](path)  # raises on any problem


def test_parse_sets_nests_keys_and_refuses_a_bare_word():
    assert parse_sets(["augment.p_blur=0.5", "train.batch=4", "data.train=[a, b]"]) == {
        "augment": {"p_blur": 0.5}, "train": {"batch": 4}, "data": {"train": ["a", "b"]}}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_sets(["augment.p_blur"])
