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


def test_a_renamed_key_still_loads_with_a_deprecation_message(tmp_path):
    """runtime.stats_interval_s is now runtime.log_interval_s: users' configs (and older runs' stored
    configs, which --resume reloads) keep working, told the new name; giving both is an error naming both."""
    p = tmp_path / "old.yaml"
    p.write_text("runtime:\n  stats_interval_s: 7.5\n")
    with pytest.warns(DeprecationWarning, match=r"'stats_interval_s' is deprecated: it is now 'log_interval_s'"):
        cfg = load_config(p)
    assert cfg.runtime.log_interval_s == 7.5 and "runtime.stats_interval_s" not in cfg.flat()
    with pytest.warns(DeprecationWarning):
        assert load_config(None, ["runtime.stats_interval_s=3"]).runtime.log_interval_s == 3.0
    with pytest.raises(ConfigError, match=r"runtime.*'stats_interval_s' is the old name of 'log_interval_s'"):
        load_config(None, ["runtime.stats_interval_s=3", "runtime.log_interval_s=2"])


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


def test_extends_merges_the_base_under_the_file(tmp_path):
    """extends: sections merge key by key, other values (lists too) replace the base's, each file's relative
    weights_path is its own, --set applies last; a loop or a bad value is a named error."""
    (tmp_path / "weights").mkdir()
    (tmp_path / "base").mkdir()
    (tmp_path / "base" / "base.yaml").write_text(
        "env: {map: Complex, frame_size: [64, 64], randomize: {target_speed: 0.2, start_along: 2.0}}\n"
        "agents: {method: csaot-gt, encoder: {kind: pretrained, weights_path: ../weights/b.safetensors, freeze: true}}\n"
        "ppo: {learning_rate: 0.001, epochs: 3}\n"
    )
    child = tmp_path / "child.yaml"
    child.write_text(
        "extends: base/base.yaml\nenv: {frame_size: [32, 32], randomize: {target_speed: 0.3}}\nppo: {epochs: 5}\n"
    )
    cfg = load_config(child, ["ppo.learning_rate=0.002"])
    assert cfg.env.map == "Complex" and cfg.env.frame_size == (32, 32)
    assert cfg.env.randomize.target_speed == 0.3 and cfg.env.randomize.start_along == 2.0
    assert cfg.ppo.epochs == 5 and cfg.ppo.learning_rate == 0.002
    assert cfg.agents.encoder.weights_path == str((tmp_path / "weights" / "b.safetensors").resolve())
    grand = tmp_path / "base" / "grand.yaml"  # two levels, the middle one's own path relative to its folder
    grand.write_text("extends: ../child.yaml\nagents: {encoder: {weights_path: ../weights/g.safetensors}}\n")
    assert load_config(grand).agents.encoder.weights_path == str((tmp_path / "weights" / "g.safetensors").resolve())
    assert load_config(grand).env.frame_size == (32, 32)
    loop = tmp_path / "loop.yaml"
    loop.write_text("extends: loop2.yaml\n")
    (tmp_path / "loop2.yaml").write_text("extends: loop.yaml\n")
    with pytest.raises(ConfigError, match="closes a loop"):
        load_config(loop)
    (tmp_path / "bad.yaml").write_text("extends: [a.yaml]\n")
    with pytest.raises(ConfigError, match="extends must be the path"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "gone.yaml").write_text("extends: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "gone.yaml")


@pytest.mark.parametrize("name", ["smoke", "csaot_single_turn", "single_complex", "paper/csaot", "paper/single"])
def test_shipped_configs_load(name):
    path = Path(__file__).resolve().parent.parent / "configs" / f"{name}.yaml"
    if not path.is_file():
        pytest.fail(f"shipped config {path} missing")
    load_config(path)


_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize(
    "path",
    sorted([*(_CONFIGS / "recommended").glob("*.yaml"), *(_CONFIGS / "studies").glob("*.yaml")]),
    ids=lambda p: f"{p.parent.name}/{p.stem}",
)
def test_every_recommended_and_study_config_loads(path):
    cfg = load_config(path)
    if cfg.agents.encoder.weights_path is not None:  # a shipped encoder, resolved against the YAML's folder
        assert Path(cfg.agents.encoder.weights_path).is_file(), cfg.agents.encoder.weights_path


def test_teacher_smoothing_is_for_the_corner_teacher():
    with pytest.raises(ConfigError, match="agents.teacher.smooth > 0 needs agents.teacher.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "smooth": 1.0}}})
    cfg = config_from_dict(
        {"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "kind": "corner", "smooth": 1.0}}}
    )
    assert cfg.agents.teacher.smooth == 1.0
    with pytest.raises(ConfigError, match="agents.teacher.accel_smooth > 0 needs agents.teacher.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "accel_smooth": 3.0}}})


def test_the_method_table_is_what_the_config_and_the_learners_use():
    """One table tells the methods apart (methods.METHODS): the config accepts exactly its methods, each
    preset gives a valid config of that method, and its paper-faithfulness, layout and roles are the ones
    the config and the learners read."""
    from typing import get_args

    from csaot_dist.agents.role_agent import roles_for
    from csaot_dist.config import AgentsConfig
    from csaot_dist.methods import METHODS, ROLES

    assert set(get_args(AgentsConfig.model_fields["method"].annotation)) == set(METHODS)
    for name, m in METHODS.items():
        cfg = config_from_dict(dict(m.preset))
        assert cfg.agents.method == name and cfg.agents.paper_faithful == m.paper_faithful
        assert cfg.agents.base_method == m.layout and roles_for(name) == m.roles
        assert m.baseline is None or METHODS[m.baseline].layout == "single"
    assert roles_for("csaot") == ROLES and roles_for("single-gt") == ("navigation",)
