"""Failure injection on the real system (Ray, zenoh, MLflow; nothing mocked)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mlflow import MlflowClient

from csaot_dist.config import load_config

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"
ROLES = ("detection", "movement", "obstacle", "navigation")

pytestmark = pytest.mark.slow


def _find_run(client: MlflowClient, experiment: str, timeout: float = 120):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        exp = client.get_experiment_by_name(experiment)
        runs = client.search_runs([exp.experiment_id]) if exp else []
        if runs:
            return runs[0]
        time.sleep(0.5)
    raise AssertionError(f"no run in experiment {experiment!r} after {timeout}s")


def _wait_metric(client: MlflowClient, run_id: str, key: str, at_least: float, timeout: float = 180) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = client.get_run(run_id).data.metrics.get(key)
        if v is not None and v >= at_least:
            return v
        time.sleep(0.5)
    raise AssertionError(f"{key} did not reach {at_least} within {timeout}s")


def _history(client: MlflowClient, run_id: str, key: str) -> list[float]:
    return [m.value for m in sorted(client.get_metric_history(run_id, key), key=lambda m: (m.timestamp, m.step))]


def test_killed_workers_and_learner_recover(ray_session, mlflow_store, tmp_path):
    """Kill 2 of 2 workers (one of them twice) and a learner mid-run: the run finishes its budget,
    learner versions only go up, the learner resumes from its checkpoint, nothing is counted twice."""
    ray = ray_session
    from csaot_dist.runtime.driver import train

    # One env per worker: the kills are timed against a budget sampled at that pace.
    cfg = load_config(SMOKE, ["runtime.envs_per_worker=1", "runtime.budget.env_steps=1600", "runtime.checkpoint_every=2",
                              "tracking.experiment=faults", f"runtime.checkpoint_dir={tmp_path / 'ckpt'}"])
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("result", train(cfg, show_progress=False)), daemon=True)
    t.start()
    client = MlflowClient(mlflow_store)
    run_id = _find_run(client, "faults").info.run_id

    def actor(suffix: str):
        (name,) = [a for a in ray.util.list_named_actors() if a.startswith(f"csaot-{run_id[:8]}") and a.endswith(suffix)]
        return ray.get_actor(name)

    _wait_metric(client, run_id, "perf/env_steps", 200)
    for suffix in ("-worker-0", "-worker-1"):
        ray.kill(actor(suffix), no_restart=False)
    v_before = _wait_metric(client, run_id, "learner/navigation/version", 3)
    ray.kill(actor("-learner-navigation"), no_restart=False)
    steps_at_kill = client.get_run(run_id).data.metrics["perf/env_steps"]
    _wait_metric(client, run_id, "perf/env_steps", steps_at_kill + 128)
    ray.kill(actor("-worker-0"), no_restart=False)  # the same slot again
    t.join(timeout=400)
    assert not t.is_alive(), "training did not finish after the failures"
    result = out["result"]
    assert result.status == "FINISHED" and result.env_steps >= 1600
    assert result.restarts >= 4  # 3 worker deaths + 1 learner death, each noticed and restarted
    kinds = [k for k, _ in result.recoveries]
    assert kinds.count("worker") >= 3 and kinds.count("learner") >= 1, result.recoveries
    assert all(0 < dt < 120 for _, dt in result.recoveries)
    run = client.get_run(run_id)
    for role in ROLES:
        versions = _history(client, run_id, f"learner/{role}/version")
        assert versions == sorted(versions), f"{role} versions went backwards: {versions}"
        assert run.data.metrics[f"learner/{role}/dropped_duplicate"] == 0
    assert result.learner_versions["navigation"] > v_before
    # Each role's learner saw at most one fragment per delivered fragment-length of steps, plus those
    # in flight (per worker, one per env) when a worker died.
    frag_len = cfg.runtime.fragment_length
    for s in result.learner_summaries:
        received = s["accepted"] + sum(s["dropped"].values())
        assert received <= result.env_steps // frag_len + 2 * 2, s


def test_sigkill_driver_then_resume(ray_session, mlflow_store, tmp_path):
    """SIGKILL the whole driver, then `csaot train --resume RUN_ID`: the same MLflow run continues,
    step counters continue upward, learners continue from their checkpoints."""
    address = ray_session.get_runtime_context().gcs_address
    base = [sys.executable, "-m", "csaot_dist.cli", "train", "--address", address, "--no-progress"]
    env = {**os.environ, "MLFLOW_TRACKING_URI": mlflow_store}
    first = subprocess.Popen(
        base + ["--config", str(SMOKE), "--set", "runtime.budget.env_steps=1000", "--set", "runtime.checkpoint_every=1",
                "--set", "tracking.experiment=resume", "--set", f"runtime.checkpoint_dir={tmp_path / 'ckpt'}"],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        client = MlflowClient(mlflow_store)
        run_id = _find_run(client, "resume").info.run_id
        _wait_metric(client, run_id, "learner/navigation/version", 2)
        steps_before = client.get_run(run_id).data.metrics["perf/env_steps"]
        assert steps_before < 1000
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    finally:
        if first.poll() is None:
            first.kill()
    ckpt = tmp_path / "ckpt" / run_id / "navigation.pt"
    assert ckpt.is_file()
    import torch

    v_ckpt = torch.load(ckpt, weights_only=True)["version"]
    second = subprocess.run(base + ["--resume", run_id], cwd=tmp_path, env=env, capture_output=True, text=True,
                            timeout=400)
    assert second.returncode == 0, second.stderr[-4000:]
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    steps = _history(client, run_id, "perf/env_steps")
    assert steps == sorted(steps) and steps[-1] >= 1000 and steps[-1] > steps_before
    versions = _history(client, run_id, "learner/navigation/version")
    assert versions == sorted(versions) and versions[-1] > v_ckpt


def test_env_that_throws_is_reset_and_counted(tmp_path):
    """An env step that raises costs the partial fragment, never the worker."""
    from csaot_dist.runtime.sampler import Sampler

    cfg = load_config(SMOKE, ["runtime.fragment_length=8", "runtime.envs_per_worker=1"])
    sampler = Sampler(cfg, "w0-test", seed=3)
    slot = sampler.slots[0]
    real_step = slot.adapter.step
    calls = {"n": 0}

    def flaky_step(actions):
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("injected physics failure")
        return real_step(actions)

    slot.adapter.step = flaky_step
    batch = sampler.sample()
    assert sampler.env_errors == 1
    assert batch.steps == 8 and all(f.length == 8 for f in batch.fragments)
    # The fragment after the failure starts a fresh episode with a reset LSTM state.
    assert all(bool(f.start[0]) for f in batch.fragments)
    assert {f.seq for f in batch.fragments} == {0}
    sampler.close()


_NODE_LOSS_JOB = """
import json, sys, threading, time
import ray
from ray.cluster_utils import Cluster
from csaot_dist.config import load_config
from csaot_dist.runtime.driver import train

cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2})
doomed = cluster.add_node(num_cpus=2)
cluster.wait_for_nodes()
try:
    ray.init(address=cluster.address, log_to_driver=False)
    cfg = load_config(sys.argv[1], ["runtime.num_workers=2", "runtime.budget.env_steps=1800",
                                    "runtime.budget.wall_time_s=200", "runtime.checkpoint_dir=ckpt",
                                    "runtime.checkpoint_every=2"])
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("r", train(cfg, address=cluster.address, show_progress=False)))
    t.start()
    # Wait until some worker runs on the doomed node and the run has made progress, then remove the node.
    removed_at = None
    while t.is_alive() and removed_at is None:
        time.sleep(1)
        workers = [a for a in ray.util.list_named_actors(all_namespaces=True) if "-worker-" in a["name"]]
        nodes = []
        for a in workers:
            try:
                nodes.append(ray.get(ray.get_actor(a["name"], namespace=a["namespace"]).node.remote(), timeout=10))
            except (ValueError, ray.exceptions.RayError):
                pass
        if doomed.node_id in nodes:
            cluster.remove_node(doomed)
            removed_at = time.monotonic()
    t.join()
    r = out["r"]
    print("RESULT " + json.dumps({"removed": removed_at is not None, "steps": r.env_steps, "status": r.status,
                                  "restarts": r.restarts, "recoveries": r.recoveries,
                                  "versions": r.learner_versions,
                                  "nodes": sorted({s.get("node", "") for s in r.worker_summaries}),
                                  "head": cluster.head_node.node_id, "doomed": doomed.node_id}))
finally:
    ray.shutdown()
    cluster.shutdown()
"""


def test_lost_node_workers_come_back_on_remaining_nodes(tmp_path):
    """A 2-node Ray cluster on one machine; the node holding a rollout worker is removed mid-run.
    The run finishes its budget with that worker restarted on the remaining node. (Own process: a
    ray.cluster_utils.Cluster cannot share the session's Ray instance.)"""
    import json

    script = tmp_path / "node_loss.py"
    script.write_text(_NODE_LOSS_JOB)
    proc = subprocess.run([sys.executable, str(script), str(SMOKE)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'm.db'}"})
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-6000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["removed"], "no worker was ever placed on the second node"
    assert out["status"] == "FINISHED" and out["steps"] >= 1800
    assert out["restarts"] >= 1 and any(k == "worker" for k, _ in out["recoveries"]), out
    assert out["nodes"] == [out["head"]], "the finished workers should all run on the remaining head node"
    assert all(v >= 1 for v in out["versions"].values())


def test_weights_that_do_not_fit_are_refused_before_use():
    import torch

    from csaot_dist.runtime.sampler import Sampler

    sampler = Sampler(load_config(SMOKE), "w0-test", seed=0)
    good = sampler.policy.role_weights("navigation")
    sampler.check_weights("navigation", good)
    name = next(iter(good))
    with pytest.raises(ValueError, match="wrong shape"):
        sampler.check_weights("navigation", {**good, name: torch.zeros(3)})
    with pytest.raises(ValueError, match="missing"):
        sampler.check_weights("navigation", {k: v for k, v in good.items() if k != name})
    with pytest.raises(KeyError, match="unknown role"):
        sampler.check_weights("pilot", good)
    sampler.close()
