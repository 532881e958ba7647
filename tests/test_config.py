from pathlib import Path

import pytest

from csaot_dist.config import Config, ConfigError, apply_overrides, config_from_dict, load_config


def test_defaults_validate_and_flatten():
    cfg = Config()
    flat = cfg.flat()
    assert flat["ppo.learning_rate"] == cfg.ppo.learning_rate
    assert flat["env.frame_size"] == [84, 84]
    assert flat["transport.listen"] == ["tcp/127.0.0.1:0"]


def test_unknown_key_is_named(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("ppo:\n  lerning_rate: 0.1\n")
    with pytest.raises(ConfigError, match=r"ppo\.lerning_rate"):
        load_config(p)


def test_wrong_type_is_named(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("runtime:\n  fragment_length: many\n")
    with pytest.raises(ConfigError, match=r"runtime\.fragment_length"):
        load_config(p)


def test_overrides_parse_yaml_scalars():
    cfg = load_config(None, ["ppo.learning_rate=0.001", "agents.use_mop=false", "env.frame_size=[32, 48]"])
    assert cfg.ppo.learning_rate == 0.001 and cfg.agents.use_mop is False and cfg.env.frame_size == (32, 48)


def test_override_errors():
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides({}, ["ppo.learning_rate"])
    with pytest.raises(ConfigError, match=r"ppo\.nope"):
        load_config(None, ["ppo.nope=1"])


def test_cross_field_rules():
    with pytest.raises(ConfigError, match="mop.k"):
        load_config(None, ["agents.mop.k=5"])
    with pytest.raises(ConfigError, match="weights_path"):
        load_config(None, ["agents.encoder.kind=resnet50"])
    with pytest.raises(ConfigError, match="budget"):
        load_config(None, ["runtime.budget={}"])


def test_missing_file_and_non_mapping(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)


@pytest.mark.parametrize("name", ["smoke", "csaot_single_turn", "single_complex", "paper/csaot", "paper/single"])
def test_shipped_configs_load(name):
    path = Path(__file__).resolve().parent.parent / "configs" / f"{name}.yaml"
    if not path.is_file():
        pytest.fail(f"shipped config {path} missing")
    load_config(path)


_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize("path", sorted([*(_CONFIGS / "recommended").glob("*.yaml"), *(_CONFIGS / "studies").glob("*.yaml")]),
                         ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_every_recommended_and_study_config_loads(path):
    cfg = load_config(path)
    if cfg.agents.encoder.weights_path is not None:  # a shipped encoder, resolved against the YAML's folder
        assert Path(cfg.agents.encoder.weights_path).is_file(), cfg.agents.encoder.weights_path


def test_teacher_smoothing_is_for_the_corner_teacher():
    with pytest.raises(ConfigError, match="agents.teacher.smooth > 0 needs agents.teacher.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "smooth": 1.0}}})
    cfg = config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "kind": "corner", "smooth": 1.0}}})
    assert cfg.agents.teacher.smooth == 1.0
    with pytest.raises(ConfigError, match="agents.teacher.accel_smooth > 0 needs agents.teacher.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "accel_smooth": 3.0}}})
