"""End to end: real Ray, real zenoh, real MLflow store in a temp dir."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import csaot_actors_alive
from mlflow import MlflowClient

from csaot_dist.config import load_config

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"
ROLES = ("detection", "movement", "obstacle", "navigation")

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("method", ["single"])
def test_single_agent_trains_through_the_same_runtime(ray_session, mlflow_store, tmp_path, method):
    from csaot_dist.runtime.driver import train

    cfg = load_config(
        SMOKE,
        [
            f"agents.method={method}",
            "agents.use_mop=false",
            "agents.task_rewards=false",
            "runtime.budget.env_steps=500",
            "runtime.num_workers=1",
            f"runtime.checkpoint_dir={tmp_path / 'ckpt'}",
        ],
    )
    result = train(cfg, show_progress=False)
    assert result.status == "FINISHED" and result.env_steps >= 500
    assert set(result.learner_versions) == {"navigation"} and result.learner_versions["navigation"] >= 1
    assert Path(result.checkpoints["navigation"]).is_file()
    assert result.worker_summaries and result.worker_summaries[0]["weights_received"] >= 2
    assert not csaot_actors_alive(ray_session, result.run_id)


def test_serial_mode_runs_without_ray(mlflow_store, tmp_path):
    from csaot_dist.runtime.driver import train

    cfg = load_config(
        SMOKE, ["runtime.mode=serial", "runtime.budget.env_steps=320", f"runtime.checkpoint_dir={tmp_path / 'ckpt'}"]
    )
    result = train(cfg, show_progress=False)
    assert result.env_steps >= 320
    assert all(v >= 1 for v in result.learner_versions.values()) and len(result.learner_versions) == 4
    run = MlflowClient(mlflow_store).get_run(result.run_id)
    assert "train/SingleTurn/episode_length" in run.data.metrics
