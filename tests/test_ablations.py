"""csaot_dist/evaluate/ablations.py (`csaot ablations`): every variant is a study arm that changes exactly its part,
and the table of what each part is worth compares each variant with the full method."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from csaot_dist.config import load_config
from csaot_dist.evaluate import ablations
from csaot_dist.evaluate.study import StudyResult
from csaot_dist.evaluate.tables import EpisodeResult


def _cfg(arm, seed: int = 0):
    return load_config(arm.config, [*arm.sets, f"runtime.seed={seed}"])


def test_each_variant_changes_only_its_part():
    expected = {
        "full": {},
        "no-mop": {"use_mop": False},
        "noisy-gate": {"gate": "noisy"},
        "no-task": {"task_rewards": False},
        "no-lstm": {"use_lstm": False},
    }
    assert set(ablations.VARIANTS) == set(expected)
    arms = ablations.arms(
        "csaot", list(expected), "studies/csaot-ae_SingleTurn.yaml", "SimpleLoop", 1234, ["runtime.envs_per_worker=2"]
    )
    assert [a.label for a in arms] == [f"csaot [csaot-ae_SingleTurn] {v}" for v in expected]
    for arm, (variant, changes) in zip(arms, expected.items()):
        cfg = _cfg(arm, 4)
        a = cfg.agents
        got = {"use_mop": a.use_mop, "gate": a.mop.gate, "task_rewards": a.task_rewards, "use_lstm": a.use_lstm}
        assert got == {"use_mop": True, "gate": "softmax", "task_rewards": True, "use_lstm": True, **changes}, variant
        assert cfg.runtime.budget.env_steps == 1234 and cfg.runtime.envs_per_worker == 2 and cfg.runtime.seed == 4
        assert cfg.env.map == "SimpleLoop" and cfg.tracking.experiment == "ablations-SimpleLoop"
        assert cfg.agents.encoder.kind == "autoencoder"  # from the base config
    with pytest.raises(SystemExit, match="unknown csaot variant 'no-brain'"):
        ablations.arms("csaot", ["no-brain"], "smoke.yaml", None, 10, [])


def test_the_base_budget_and_map_stand_unless_given_and_a_wrong_base_is_named():
    (arm,) = ablations.arms("csaot-gt", ["full"], "recommended/SimpleLoop.yaml", None, None, [])
    cfg, base = _cfg(arm), load_config("configs/recommended/SimpleLoop.yaml")
    assert cfg.runtime.budget == base.runtime.budget and cfg.env.map == base.env.map
    assert cfg.tracking.experiment == "ablations-csaot-gt-SimpleLoop"
    with pytest.raises(SystemExit, match="trains 'csaot-gt', not --method 'csaot'"):
        ablations.arms("csaot", ["full"], "recommended/SimpleLoop.yaml", None, None, [])
    with pytest.raises(SystemExit, match="nowhere.yaml: no such file"):
        ablations.arms("csaot", ["full"], "nowhere.yaml", None, None, [])


def test_each_gt_variant_removes_only_its_switch():
    def switches(cfg):
        a = cfg.agents
        return {
            "curriculum": cfg.env.route_start.probability > 0,
            "teacher": a.teacher.enabled,
            "privileged": a.critic.privileged,
            "pretrained": a.encoder.kind == "pretrained",
            "supervised": a.first_layer == "supervised",
        }

    removed = {
        "full": None,
        "no-curriculum": "curriculum",
        "no-teacher": "teacher",
        "no-privileged-critic": "privileged",
        "no-pretrained-encoder": "pretrained",
        "no-supervised": "supervised",
    }
    assert set(ablations.GT_VARIANTS) == set(removed)
    arms = ablations.arms("csaot-gt", list(removed), "recommended/SimpleLoop.yaml", None, 1234, [])
    for arm, (variant, switch) in zip(arms, removed.items()):
        cfg = _cfg(arm)
        assert cfg.agents.method == "csaot-gt" and cfg.runtime.budget.env_steps == 1234
        assert switches(cfg) == {k: k != switch for k in switches(cfg)}, variant


def _cell(els: list[int], steps: int) -> dict:
    eps = [
        EpisodeResult(map="M", seed=i, length=n, cumulative_reward=0.0, max_length=20, collision=False, iou=None)
        for i, n in enumerate(els)
    ]
    return {"eval": eps, "run": SimpleNamespace(data=SimpleNamespace(metrics={"perf/env_steps": steps}))}


def test_worth_table_gives_each_variant_less_the_full_method():
    # full: seed means 18, 20, 19 (AUC 10, 11, 12); no-x: 10, 12, 11 (AUC 6, 6, 6): every seed of full above.
    result = StudyResult(
        markdown="",
        cells={
            "F": [_cell([18, 18], 100), _cell([20, 20], 100), _cell([19, 19], 100)],
            "X": [_cell([10, 10], 90), _cell([12, 12], 100), _cell([11, 11], 95)],
        },
        auc={"F": np.array([10.0, 11.0, 12.0]), "X": np.array([6.0, 6.0, 6.0])},
    )
    md = ablations.worth_table(result, {"full": "F", "no-x": "X"}, "M")
    assert "| full | 3 | 19.0 | – | 11.00 | – | – | 100 |" in md
    row = next(line for line in md.splitlines() if line.startswith("| no-x |"))
    cols = [c.strip() for c in row.strip("|").split("|")]
    assert cols[2] == "11.0" and cols[3].startswith("-8.0 [") and cols[4] == "6.00" and cols[5].startswith("-5.00 [")
    assert cols[6] == "1.00 [1.00, 1.00]" and cols[7] == "90–100"
    lo, hi = (float(v) for v in cols[3].split("[")[1].rstrip("]").split(","))
    assert -10.0 <= lo < -8.0 < hi <= -6.0  # the difference of the seed means, bootstrapped over each's seeds


def test_smallest_ablation_is_a_study_with_baselines_and_the_worth_table(mlflow_store, ray_session, tmp_path):
    """End to end at 200 env steps a cell (serial mode): full and no-lstm trained and tested, the blind control and
    the baselines beside them, the worth table; run again, every cell is found again and nothing is retrained."""
    from mlflow import MlflowClient

    argv = [
        "--base", str(Path(__file__).resolve().parent.parent / "configs" / "smoke.yaml"), "--variants", "no-lstm", "--env-steps", "200", "--seeds", "0", "--episodes", "1",
        "--set", "runtime.mode=serial", "--set", f"runtime.checkpoint_dir={tmp_path / 'ckpt'}",
        "--uri", mlflow_store, "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    ablations.main(argv)
    md = (tmp_path / "out" / "results.md").read_text()
    for label in ("csaot [smoke] full", "csaot [smoke] no-lstm", "csaot [smoke] no-lstm (blind)", "zero-action"):
        assert f"| {label} | SingleTurn | " in md, label
    assert "| follow-target | SingleTurn | " in md and "What each part is worth" in md
    assert "| no-lstm | 1 | " in md and (tmp_path / "out" / "curves.png").stat().st_size > 0
    client = MlflowClient(mlflow_store)
    exp = client.get_experiment_by_name("ablations-SingleTurn")
    trained = lambda: {r.info.run_id for r in client.search_runs([exp.experiment_id], "tags.`study.cell` != ''")}  # noqa: E731
    before = trained()
    assert len(before) == 2
    ablations.main(argv)
    assert trained() == before
