"""`csaot tune`: config errors by name, the search space, the validation seed space, the serial-run hook
and one real (tiny) ASHA search with its MLflow runs and best.yaml."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from csaot_dist.config import ConfigError, apply_overrides, config_from_dict, load_config
from csaot_dist.tune import VAL_SEED_BASE, load_tune_config, tune_config_from_dict, validation_seed

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "configs" / "tune" / "SingleTurn.yaml"

# A trial small enough for this 2-core machine: 36x36 frames, tiny networks, 32 env steps per sample.
TINY_BASE = {
    "env": {"map": "SingleTurn", "frame_size": [36, 36]},
    "agents": {
        "method": "single",
        "use_mop": False,
        "task_rewards": False,
        "encoder": {"feature_dim": 16},
        "mlp_hidden": 32,
        "lstm_hidden": 32,
        "mop": {"hidden": 32},
    },
    "ppo": {"batch_fragments": 2, "minibatches": 1, "epochs": 1},
    "runtime": {"envs_per_worker": 2, "fragment_length": 16, "log_interval_s": 1.0, "budget": {"env_steps": 100_000}},
    "tracking": {"experiment": "tiny-base"},
}


def _tune_data(**changes) -> dict:
    data = {
        "base": str(SHIPPED.parent / "../csaot_single_turn.yaml"),
        "space": {
            "ppo.learning_rate": {"kind": "loguniform", "low": 1e-4, "high": 3e-3},
            "ppo.epochs": {"kind": "choice", "values": [2, 4]},
        },
        "scheduler": {"kind": "asha", "max_env_steps": 1000, "grace_period_steps": 200},
        "report_every_steps": 100,
    }
    data.update(changes)
    return data


def _error(data: dict) -> str:
    with pytest.raises(ConfigError) as e:
        tc = tune_config_from_dict(data, "test")
        tc.check_space(tc.base_config())
    return str(e.value)


# ------------------------------------------------------------------------------------------ config
def test_shipped_tune_config_loads_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the base is relative to the YAML's folder, not the working directory
    tc = load_tune_config(SHIPPED)
    assert tc.base_path == (REPO / "configs" / "csaot_single_turn.yaml").resolve()
    base = tc.base_config()
    tc.check_space(base)
    assert set(tc.space) == {"ppo.learning_rate", "ppo.entropy_coef", "ppo.epochs"}
    assert tc.metric == "val_el" and tc.scheduler.kind == "asha"
    assert tc.budget_env_steps == tc.num_samples * tc.scheduler.max_env_steps
    # SingleAgent through the same file: the same space, trials and budget; --set base is relative to the cwd.
    monkeypatch.chdir(REPO)
    single = load_tune_config(SHIPPED, ["base=configs/single_single_turn.yaml", "num_samples=3"])
    assert single.base_config().agents.method == "single" and single.num_samples == 3
    assert single.space == tc.space and single.scheduler == tc.scheduler


@pytest.mark.parametrize(
    "data, names",
    [
        (_tune_data(num_sample=3), ["num_sample: Extra inputs are not permitted"]),
        (
            _tune_data(space={"ppo.learning_rate": {"kind": "loguniform", "low": 0, "high": 1}}),
            ["space.ppo.learning_rate.loguniform.low", "greater than 0"],
        ),
        (
            _tune_data(space={"ppo.learning_rate": {"kind": "loguniform", "low": 1e-2, "high": 1e-3}}),
            ["space.ppo.learning_rate.loguniform", "low (0.01) must be < high (0.001)"],
        ),
        (
            _tune_data(space={"ppo.learning_rate": {"kind": "gaussian", "mean": 1}}),
            ["space.ppo.learning_rate", "gaussian"],
        ),
        (
            _tune_data(space={"ppo.epochs": {"kind": "choice", "values": [2], "weights": [1]}}),
            ["space.ppo.epochs.choice.weights: Extra inputs are not permitted"],
        ),
        (
            _tune_data(space={"runtime.budget.env_steps": {"kind": "choice", "values": [10]}}),
            ["space", "runtime.budget.env_steps: runtime.budget is set by the tune job"],
        ),
        (_tune_data(space={}), ["space"]),
        (
            _tune_data(scheduler={"kind": "asha", "max_env_steps": 100, "grace_period_steps": 200}),
            ["scheduler", "grace_period_steps (200) must be <= max_env_steps (100)"],
        ),
        (_tune_data(scheduler={"kind": "pbt", "max_env_steps": 100, "grace_period_steps": 50}), ["scheduler.kind"]),
        (
            _tune_data(report_every_steps=300),
            ["report_every_steps (300) must be <= scheduler.grace_period_steps (200)"],
        ),
        (_tune_data(validation={"episodes": 0}), ["validation.episodes"]),
        (_tune_data(metric="val_loss"), ["metric"]),
        # Checked against the base config: a key it does not have, or a value it refuses, by name.
        (
            _tune_data(space={"ppo.lerning_rate": {"kind": "uniform", "low": 0.1, "high": 0.2}}),
            ["space.ppo.lerning_rate", "ppo.lerning_rate: Extra inputs are not permitted"],
        ),
        (
            _tune_data(space={"ppo.epochs": {"kind": "choice", "values": [0, 2]}}),
            ["space.ppo.epochs: value 0", "ppo.epochs: Input should be greater than or equal to 1"],
        ),
        (
            _tune_data(space={"ppo.learning_rate.x": {"kind": "uniform", "low": 0.1, "high": 0.2}}),
            ["space.ppo.learning_rate.x", "learning_rate is a value, not a section"],
        ),
        (_tune_data(base="no/such/base.yaml"), ["config file not found", "no/such/base.yaml"]),
    ],
)
def test_tune_config_errors_name_the_bad_key(data, names):
    message = _error(data)
    for name in names:
        assert name in message, message


def test_tune_yaml_overrides_and_unknown_keys_fail_by_name(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump(_tune_data()))
    with pytest.raises(ConfigError, match=r"scheduler\.reduction_factr: Extra inputs are not permitted"):
        load_tune_config(path, ["scheduler.reduction_factr=2"])
    with pytest.raises(ConfigError, match="tune config file not found"):
        load_tune_config(tmp_path / "missing.yaml")
    assert load_tune_config(path, ["num_samples=5"]).num_samples == 5


def test_cli_refuses_a_bad_tune_config_by_name_before_starting_anything(tmp_path):
    from typer.testing import CliRunner

    from csaot_dist.cli import app

    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump(_tune_data(space={"ppo.lerning_rate": {"kind": "uniform", "low": 0.1, "high": 1}})))
    res = CliRunner().invoke(app, ["tune", "--config", str(path), "--no-progress"])
    assert res.exit_code == 2, res.output
    assert "space.ppo.lerning_rate" in res.output and "Extra inputs are not permitted" in res.output
    assert "Traceback" not in res.output


# ------------------------------------------------------------------------------------------- space
def test_search_space_maps_onto_ray_tune_distributions():
    from ray.tune.search.sample import Categorical, Float, Integer

    from csaot_dist.tune.search import ray_space

    tc = tune_config_from_dict(
        _tune_data(
            space={
                "ppo.learning_rate": {"kind": "loguniform", "low": 1e-4, "high": 1e-2},
                "ppo.clip": {"kind": "uniform", "low": 0.1, "high": 0.3},
                "ppo.epochs": {"kind": "choice", "values": [2, 4, 8]},
                "ppo.minibatches": {"kind": "randint", "low": 1, "high": 3},
                "env.frame_size": {"kind": "choice", "values": [[36, 36], [64, 64]]},
            }
        )
    )
    space = ray_space(tc)
    assert isinstance(space["ppo.learning_rate"], Float) and isinstance(space["ppo.clip"], Float)
    assert isinstance(space["ppo.epochs"], Categorical) and isinstance(space["ppo.minibatches"], Integer)
    rng = np.random.default_rng(0)
    lr = np.array(space["ppo.learning_rate"].sample(size=2000, random_state=rng))
    assert lr.min() >= 1e-4 and lr.max() <= 1e-2
    assert 0.4 < np.mean(np.log10(lr) < -3) < 0.6  # log-uniform: half the mass below the geometric middle
    clip = np.array(space["ppo.clip"].sample(size=500, random_state=rng))
    assert clip.min() >= 0.1 and clip.max() <= 0.3
    assert set(space["ppo.epochs"].sample(size=200, random_state=rng)) == {2, 4, 8}
    assert set(space["ppo.minibatches"].sample(size=200, random_state=rng)) == {1, 2, 3}  # high is inclusive
    assert [36, 36] in space["env.frame_size"].categories
    tc.check_space(tc.base_config())  # every corner of every distribution is a valid config


def test_sampled_values_become_set_overrides_that_load_back():
    from csaot_dist.tune.config import plain
    from csaot_dist.tune.search import overrides_list

    values = {
        "ppo.learning_rate": plain(np.float64(1.23456789e-5)),
        "ppo.epochs": plain(np.int64(4)),
        "env.frame_size": plain((36, 36)),
        "agents.use_lstm": False,
    }
    assert values["ppo.learning_rate"] == pytest.approx(1.23457e-5) and type(values["ppo.epochs"]) is int
    sets = overrides_list(values)
    assert sets[0] == "ppo.learning_rate=1.23457e-05" or sets[0].startswith("ppo.learning_rate=1.23457")
    cfg = config_from_dict(apply_overrides({}, sets))
    assert cfg.ppo.learning_rate == values["ppo.learning_rate"] and cfg.ppo.epochs == 4
    assert tuple(cfg.env.frame_size) == (36, 36) and cfg.agents.use_lstm is False


# ------------------------------------------------------------------------------------------- seeds
def test_validation_seeds_never_meet_training_resets_or_test_episodes():
    """The same training resets tests/test_evaluate.py checks against the test episodes (runtime/sampler.py:
    slot seed + 7919 * resets, + 1 after an env rebuild; slot seeds runtime.seed + 1000 * (worker + 1) +
    104729 * slot; serial mode's sampler seed runtime.seed + 1000), against the first 1000 validation
    seeds of validation seeds 0..9, and those against the first 1000 test seeds of eval seeds 0..9."""
    from csaot_dist.evaluate.evaluate import EVAL_SEED_BASE, episode_seed

    resets = 7919 * np.arange(10_000, dtype=np.int64)
    train = np.concatenate(
        [
            seed + 1000 * (w + 1) + 104729 * slot + resets + rebuild
            for seed in range(10)
            for w in range(-1, 8)
            for slot in range(4)
            for rebuild in (0, 1)
        ]
    )
    val = np.array([validation_seed(s, i) for s in range(10) for i in range(1000)], dtype=np.uint64)
    test = np.array([episode_seed(s, i) for s in range(10) for i in range(1000)], dtype=np.uint64)
    assert len(set(val.tolist())) == val.size  # distinct per (seed, index)
    assert train.max() < VAL_SEED_BASE <= val.min() and val.max() < EVAL_SEED_BASE <= test.min()  # by construction
    assert not np.isin(train.astype(np.uint64), val).any()  # ... and in fact
    assert not np.isin(test, val).any()
    assert all(s >> 61 == 1 for s in val.tolist())  # bit 61 set, bits 62 and 63 clear
    assert validation_seed(0, 0) == validation_seed(0, 0) != validation_seed(1, 0) != validation_seed(0, 1)


def test_validation_episodes_are_randomised_like_test_episodes_and_start_at_the_map_start():
    from csaot_dist.config import EpisodeRandomization
    from csaot_dist.env.maps import load_map
    from csaot_dist.tune.validation import Validator

    data = {**TINY_BASE, "env": {**TINY_BASE["env"], "route_start": {"probability": 1.0}}}
    v = Validator(config_from_dict(data), [load_map("SingleTurn")], 2, 0, EpisodeRandomization.evaluation())
    try:
        assert v.cfg.env.randomize == EpisodeRandomization.evaluation()
        assert v.cfg.env.route_start.probability == 0.0  # the training curriculum never reaches validation
        assert v.seeds == [validation_seed(0, 0), validation_seed(0, 1)]
        weights = {r: v.policy.role_weights(r) for r in v.policy.roles}
        first, again = v.run(weights), v.run(weights)
        assert [e.seed for e in first.episodes] == v.seeds
        assert repr(first.episodes) == repr(again.episodes)  # deterministic: the same weights, the same numbers
        assert 1 <= first.val_el <= 15 and set(first.metrics()) >= {
            "val_el",
            "val_cr",
            "val_success",
            "val_el/SingleTurn",
        }
    finally:
        v.close()


# -------------------------------------------------------------------------------- serial-run hook
def test_serial_train_hook_sees_the_weights_and_can_stop_the_run(mlflow_store, tmp_path):
    from mlflow import MlflowClient

    from csaot_dist.runtime.driver import StopTraining, train

    data = {
        **TINY_BASE,
        "agents": {
            "method": "csaot",
            "encoder": {"feature_dim": 16},
            "mlp_hidden": 32,
            "lstm_hidden": 32,
            "mop": {"hidden": 32},
        },
        "runtime": {
            **TINY_BASE["runtime"],
            "mode": "serial",
            "budget": {"env_steps": 160},
            "checkpoint_dir": str(tmp_path / "ckpt"),
        },
    }
    cfg = config_from_dict(data)
    points = []

    def hook(p):
        points.append((p.env_steps, p.final, sorted(p.weights)))
        p.tracker.log_metric("hook/calls", len(points), p.env_steps)

    result = train(cfg, show_progress=False, hook=hook, hook_every_steps=64, tags={"extra": "yes"})
    roles = ["detection", "movement", "navigation", "obstacle"]
    assert [(s, f) for s, f, _ in points] == [(64, False), (128, False), (160, True)]  # 32 steps per sample
    assert all(r == roles for _, _, r in points)
    client = MlflowClient(mlflow_store)
    run = client.get_run(result.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["extra"] == "yes" and run.data.tags["csaot.kind"] == "train"
    assert [m.step for m in client.get_metric_history(result.run_id, "hook/calls")] == [64, 128, 160]

    def stop(p):
        raise StopTraining

    stopped = train(cfg, show_progress=False, hook=stop, hook_every_steps=64, tags={"csaot.kind": "probe"})
    assert stopped.status == "FINISHED" and stopped.env_steps == 64 and set(stopped.checkpoints) == set(roles)
    run = client.get_run(stopped.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["csaot.kind"] == "probe"  # tags replace defaults

    with pytest.raises(ConfigError, match="runtime.mode"):
        train(config_from_dict({**data, "runtime": {**data["runtime"], "mode": "ray"}}), hook=hook, hook_every_steps=64)


# ------------------------------------------------------------------------------------------ end to end
@pytest.mark.slow
def test_tune_end_to_end_nested_validation_runs_and_best_yaml(ray_session, mlflow_store, tmp_path):
    """Two tiny trials under ASHA through the CLI, on the shared Ray instance: the parent and both trial
    runs exist, nested and tagged as validation runs, with the validation history; best.yaml loads."""
    from mlflow import MlflowClient
    from typer.testing import CliRunner

    from csaot_dist.cli import app

    (tmp_path / "base.yaml").write_text(yaml.safe_dump(TINY_BASE))
    (tmp_path / "tune.yaml").write_text(
        yaml.safe_dump(
            {
                "base": "base.yaml",
                "space": {
                    "ppo.learning_rate": {"kind": "loguniform", "low": 1e-4, "high": 3e-3},
                    "ppo.epochs": {"kind": "choice", "values": [1, 2]},
                },
                "scheduler": {"kind": "asha", "max_env_steps": 256, "grace_period_steps": 128, "reduction_factor": 2},
                "num_samples": 2,
                "report_every_steps": 128,
                "validation": {"episodes": 2},
                "storage_path": str(tmp_path / "tune_results"),
                "tracking": {"experiment": "tune-test"},
            }
        )
    )
    out = tmp_path / "best.yaml"
    res = CliRunner().invoke(
        app,
        ["tune", "--config", str(tmp_path / "tune.yaml"), "--out", str(out), "--uri", mlflow_store, "--no-progress"],
    )
    assert res.exit_code == 0, res.output + repr(res.exception)
    assert "--set ppo.learning_rate=" in res.output and "--set ppo.epochs=" in res.output

    client = MlflowClient(mlflow_store)
    exp = client.get_experiment_by_name("tune-test")
    runs = client.search_runs([exp.experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("csaot.kind") == "tune"]
    trials = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(runs) == 3 and len(trials) == 2
    assert parent.info.status == "FINISHED" and parent.data.tags["tune.split"] == "validation"
    assert parent.data.params["tune.budget_env_steps"] == "512" and parent.data.tags["tune.val_maps"] == "SingleTurn"
    for t in trials:
        tags = t.data.tags
        assert t.info.status == "FINISHED", tags
        assert tags["tune.split"] == "validation" and tags["csaot.kind"] == "tune-trial"
        assert tags["tune.job"] == parent.info.run_id and tags["tune.outcome"] in ("completed", "stopped")
        assert tags["method"] == "single" and t.data.params["runtime.mode"] == "serial"
        assert t.data.params["runtime.budget.env_steps"] == "256"
        history = client.get_metric_history(t.info.run_id, "tune/val_el")
        steps = [m.step for m in history]
        assert steps and steps == sorted(steps) and steps[0] >= 128
        assert all(1 <= m.value <= 15 for m in history)
        assert (max(steps) >= 256) == (tags["tune.outcome"] == "completed")
        assert float(t.data.params["ppo.learning_rate"]) == pytest.approx(
            float(tags["tune.overrides"].split("ppo.learning_rate=")[1].split()[0])
        )
    # ASHA: the first trial at a rung always goes on, so at least one trial ran the whole budget.
    assert any(t.data.tags["tune.outcome"] == "completed" for t in trials)

    best_run = client.get_run(parent.data.tags["tune.best_run_id"])
    assert best_run.data.tags["tune.outcome"] == "completed"
    cfg = load_config(out)  # a full training config: the base with the best values
    base = load_config(tmp_path / "base.yaml", parent.data.tags["tune.best_overrides"].split())
    assert cfg == base and cfg.runtime.mode == "ray" and cfg.runtime.budget.env_steps == 100_000
    assert cfg.ppo.learning_rate == pytest.approx(float(best_run.data.params["ppo.learning_rate"]))
    assert cfg.ppo.epochs == int(best_run.data.params["ppo.epochs"])
    arts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert {"best.yaml", "best_overrides.txt", "tune.yaml", "base_config.yaml", "tune"} <= arts
    logged = Path(client.download_artifacts(parent.info.run_id, "best.yaml", str(tmp_path))).read_text()
    assert logged == out.read_text() and "VALIDATION" in logged
    assert not math.isnan(parent.data.metrics["tune/best_val_el"])
