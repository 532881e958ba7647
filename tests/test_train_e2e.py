"""End to end: real Ray, real zenoh, real MLflow store in a temp dir."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow import MlflowClient

from csaot_dist.config import load_config

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"
ROLES = ("detection", "movement", "obstacle", "navigation")

pytestmark = pytest.mark.slow


def _metric_steps(client: MlflowClient, run_id: str, key: str) -> list[int]:
    return [m.step for m in client.get_metric_history(run_id, key)]


def _csaot_actors_alive(ray, run_id: str) -> list[str]:
    """Named actors of this run still registered in any namespace (killed ones are removed)."""
    named = ray.util.list_named_actors(all_namespaces=True)
    return [a["name"] for a in named if a["name"].startswith(f"csaot-{run_id[:8]}")]


def test_cli_smoke_trains_end_to_end(ray_session, mlflow_store, tmp_path):
    """`csaot train --config configs/smoke.yaml` on the shared Ray instance: exit 0, versions advance,
    workers receive new weights, MLflow holds EL and CR at step = env steps, nothing left behind."""
    ray = ray_session
    address = ray.get_runtime_context().gcs_address
    proc = subprocess.run(
        [sys.executable, "-m", "csaot_dist.cli", "train", "--config", str(SMOKE), "--address", address,
         "--no-progress", "--set", "runtime.budget.env_steps=800", "--set", f"tracking.uri={mlflow_store}",
         "--set", f"runtime.checkpoint_dir={tmp_path / 'ckpt'}"],
        capture_output=True, text=True, timeout=400, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    client = MlflowClient(mlflow_store)
    exp = client.get_experiment_by_name("smoke")
    (run,) = client.search_runs([exp.experiment_id])
    run_id = run.info.run_id
    assert run.info.status == "FINISHED"
    assert run.data.tags["method"] == "csaot" and run.data.tags["train_map"] == "SingleTurn"
    assert run.data.tags["paper_faithful"] == "true"
    assert run.data.params["ppo.batch_fragments"] == "4"
    el_steps = _metric_steps(client, run_id, "train/SingleTurn/episode_length")
    cr_steps = _metric_steps(client, run_id, "train/SingleTurn/cumulative_reward")
    assert el_steps and len(el_steps) == len(cr_steps)
    assert el_steps == sorted(el_steps) and max(el_steps) <= run.data.metrics["perf/env_steps"]
    assert run.data.metrics["perf/env_steps"] >= 800
    for role in ROLES:
        assert run.data.metrics[f"learner/{role}/version"] >= 1, role
    # Every worker fetched each role's weights once at start; more means it applied published updates.
    assert run.data.metrics["perf/worker_weights_received"] > 2 * len(ROLES)
    arts = {a.path for a in client.list_artifacts(run_id)}
    assert {"config.yaml", "checkpoints", "figures"} <= arts
    assert {a.path for a in client.list_artifacts(run_id, "checkpoints")} == {f"checkpoints/{r}.pt" for r in ROLES}
    assert not _csaot_actors_alive(ray, run_id)
    # The hub listened on loopback only, and its port is closed again.
    ports = re.findall(r"zenoh hub listening on .*?tcp/127\.0\.0\.1:(\d+)", proc.stderr)
    assert ports, proc.stderr[-3000:]
    assert "0.0.0.0" not in proc.stderr.split("zenoh hub listening on", 1)[1].splitlines()[0]
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", int(ports[0]))) != 0


@pytest.mark.parametrize("method", ["single"])
def test_single_agent_trains_through_the_same_runtime(ray_session, mlflow_store, tmp_path, method):
    from csaot_dist.runtime.driver import train

    cfg = load_config(SMOKE, [f"agents.method={method}", "agents.use_mop=false", "agents.task_rewards=false",
                              "runtime.budget.env_steps=500", "runtime.num_workers=1",
                              f"runtime.checkpoint_dir={tmp_path / 'ckpt'}"])
    result = train(cfg, show_progress=False)
    assert result.status == "FINISHED" and result.env_steps >= 500
    assert set(result.learner_versions) == {"navigation"} and result.learner_versions["navigation"] >= 1
    assert Path(result.checkpoints["navigation"]).is_file()
    assert result.worker_summaries and result.worker_summaries[0]["weights_received"] >= 2
    assert not _csaot_actors_alive(ray_session, result.run_id)


def test_serial_mode_runs_without_ray(mlflow_store, tmp_path):
    from csaot_dist.runtime.driver import train

    cfg = load_config(SMOKE, ["runtime.mode=serial", "runtime.budget.env_steps=320",
                              f"runtime.checkpoint_dir={tmp_path / 'ckpt'}"])
    result = train(cfg, show_progress=False)
    assert result.env_steps >= 320
    assert all(v >= 1 for v in result.learner_versions.values()) and len(result.learner_versions) == 4
    run = MlflowClient(mlflow_store).get_run(result.run_id)
    assert "train/SingleTurn/episode_length" in run.data.metrics
