"""Failure injection on the real system (Ray, zenoh, MLflow; nothing mocked)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import csaot_actors_alive, metric_steps
from mlflow import MlflowClient

from csaot_dist.config import load_config
from csaot_dist.runtime.supervisor import find_actor

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"
ROLES = ("detection", "movement", "obstacle", "navigation")

pytestmark = pytest.mark.slow


HANG = 1200  # s: a bound against a hang only; every wait below ends on its condition or on the run ending


def _find_run(client: MlflowClient, experiment: str, running: Callable[[], bool]):
    """The experiment's run, once the driver has made it; a driver that ended without one fails at once."""
    deadline = time.monotonic() + HANG
    while time.monotonic() < deadline:
        exp = client.get_experiment_by_name(experiment)
        runs = client.search_runs([exp.experiment_id]) if exp else []
        if runs:
            return runs[0]
        assert running(), f"the driver ended without a run in experiment {experiment!r}"
        time.sleep(0.5)
    raise AssertionError(f"no run in experiment {experiment!r} after {HANG}s (hung?)")


def _wait_metric(client: MlflowClient, run_id: str, key: str, at_least: float, running: Callable[[], bool]) -> float:
    """Wait for ``key`` to reach ``at_least`` while the run goes on: a loaded machine may take minutes (two
    busy loops beside the suite once needed > 180 s to start a run); a run that ended short fails at once."""
    deadline = time.monotonic() + HANG
    while time.monotonic() < deadline:
        v = client.get_run(run_id).data.metrics.get(key)
        if v is not None and v >= at_least:
            return v
        assert running(), f"the run ended with {key} = {v}, short of {at_least}"
        time.sleep(0.5)
    raise AssertionError(f"{key} did not reach {at_least} within {HANG}s (hung?)")


def _history(client: MlflowClient, run_id: str, key: str) -> list[float]:
    return [m.value for m in sorted(client.get_metric_history(run_id, key), key=lambda m: (m.timestamp, m.step))]


@pytest.mark.timeout(1500)  # the whole test's hang guard; a loaded machine needed > 300 s
def test_killed_workers_and_learner_recover(ray_session, mlflow_store, tmp_path):
    """Kill 2 of 2 workers (one of them twice) and a learner mid-run: the run finishes its budget,
    learner versions only go up, the learner resumes from its checkpoint, nothing is counted twice."""
    ray = ray_session
    from csaot_dist.runtime.driver import train

    # One env per worker: the kills are timed against a budget sampled at that pace. The budget leaves room
    # after the last kill for its restart to be noticed before the end (with 1,600 one suite run ended first).
    cfg = load_config(
        SMOKE,
        [
            "runtime.envs_per_worker=1",
            "runtime.budget.env_steps=2400",
            "runtime.checkpoint_every=2",
            "tracking.experiment=faults",
            f"runtime.checkpoint_dir={tmp_path / 'ckpt'}",
        ],
    )
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("result", train(cfg, show_progress=False)), daemon=True)
    t.start()
    client = MlflowClient(mlflow_store)
    run_id = _find_run(client, "faults", t.is_alive).info.run_id

    _wait_metric(client, run_id, "perf/env_steps", 200, t.is_alive)
    for slot in (0, 1):
        ray.kill(find_actor(run_id, "worker", slot), no_restart=False)
    v_before = _wait_metric(client, run_id, "learner/navigation/version", 3, t.is_alive)
    ray.kill(find_actor(run_id, "learner", "navigation"), no_restart=False)
    steps_at_kill = client.get_run(run_id).data.metrics["perf/env_steps"]
    _wait_metric(client, run_id, "perf/env_steps", steps_at_kill + 128, t.is_alive)
    ray.kill(find_actor(run_id, "worker", 0), no_restart=False)  # the same slot again
    t.join(timeout=HANG)  # the budget's end, however slow the machine
    assert not t.is_alive(), "training did not finish after the failures"
    result = out["result"]
    assert result.status == "FINISHED" and result.env_steps >= 2400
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


@pytest.mark.timeout(1500)  # the whole test's hang guard; a loaded machine needed > 300 s
def test_cli_train_sigkill_driver_then_resume(ray_session, mlflow_store, tmp_path):
    """`csaot train --config configs/smoke.yaml` on the shared Ray instance, SIGKILLed mid-run, then
    `csaot train --resume RUN_ID`: the same MLflow run continues and finishes (exit 0), step counters and
    learner versions continue upward from the checkpoints, workers receive new weights, MLflow holds EL and
    CR at step = env steps, the artifacts are there, nothing is left behind. (The CLI's smoke test too: one
    CLI run that is killed and resumed costs one driver start less than two separate tests.)"""
    ray = ray_session
    address = ray.get_runtime_context().gcs_address
    base = [sys.executable, "-m", "csaot_dist.cli", "train", "--address", address, "--no-progress"]
    env = {**os.environ, "MLFLOW_TRACKING_URI": mlflow_store}
    # The store's tables made here, before the driver starts: two processes creating a fresh SQLite store at
    # once race in MLflow's migrations ("no such column: spans.dimension_attributes", MLflow 3.18).
    client = MlflowClient(mlflow_store)
    first = subprocess.Popen(
        base
        + [
            "--config",
            str(SMOKE),
            "--set",
            "runtime.budget.env_steps=1000",
            "--set",
            "runtime.checkpoint_every=1",
            "--set",
            f"runtime.checkpoint_dir={tmp_path / 'ckpt'}",
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        run_id = _find_run(client, "smoke", lambda: first.poll() is None).info.run_id
        _wait_metric(client, run_id, "learner/navigation/version", 2, lambda: first.poll() is None)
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
    second = subprocess.run(
        base + ["--resume", run_id], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=HANG
    )
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-6000:]
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["method"] == "csaot" and run.data.tags["train_map"] == "SingleTurn"
    assert run.data.tags["paper_faithful"] == "true"
    assert run.data.params["ppo.batch_fragments"] == "4"
    steps = _history(client, run_id, "perf/env_steps")
    assert steps == sorted(steps) and steps[-1] >= 1000 and steps[-1] > steps_before
    versions = _history(client, run_id, "learner/navigation/version")
    assert versions == sorted(versions) and versions[-1] > v_ckpt
    for role in ROLES:
        assert run.data.metrics[f"learner/{role}/version"] >= 1, role
    el_steps = metric_steps(client, run_id, "train/SingleTurn/episode_length")
    cr_steps = metric_steps(client, run_id, "train/SingleTurn/cumulative_reward")
    assert el_steps and len(el_steps) == len(cr_steps)
    assert el_steps == sorted(el_steps) and max(el_steps) <= run.data.metrics["perf/env_steps"]
    # Every worker fetched each role's weights once at start; more means it applied published updates.
    assert run.data.metrics["perf/worker_weights_received"] > 2 * len(ROLES)
    arts = {a.path for a in client.list_artifacts(run_id)}
    assert {"config.yaml", "checkpoints", "figures"} <= arts
    assert {a.path for a in client.list_artifacts(run_id, "checkpoints")} == {f"checkpoints/{r}.pt" for r in ROLES}
    assert not csaot_actors_alive(ray, run_id)
    # The hub listened on loopback only, and its port is closed again.
    ports = re.findall(r"zenoh hub listening on .*?tcp/127\.0\.0\.1:(\d+)", second.stderr)
    assert ports, second.stderr[-3000:]
    assert "0.0.0.0" not in second.stderr.split("zenoh hub listening on", 1)[1].splitlines()[0]
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", int(ports[0]))) != 0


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


def test_weights_that_do_not_fit_are_refused_before_use():
    import torch

    from csaot_dist.runtime.sampler import Sampler

    sampler = Sampler(load_config(SMOKE), "w0-test", seed=0)
    good = sampler.policy.role_weights("navigation")
    sampler.weights.check("navigation", good)
    name = next(iter(good))
    with pytest.raises(ValueError, match="wrong shape"):
        sampler.weights.check("navigation", {**good, name: torch.zeros(3)})
    with pytest.raises(ValueError, match="missing"):
        sampler.weights.check("navigation", {k: v for k, v in good.items() if k != name})
    with pytest.raises(KeyError, match="unknown role"):
        sampler.weights.check("pilot", good)
    sampler.close()


def test_a_starting_worker_is_given_the_start_timeout_and_a_started_one_the_liveliness_timeout(monkeypatch):
    """A new worker process imports torch and builds its envs before its first report (over a minute on a
    loaded machine): until that report only runtime.start_timeout_s replaces it; after it, a silence of
    runtime.liveliness_timeout_s does. Times are set back by hand; nothing waits."""
    import ray

    from csaot_dist.runtime.supervisor import Health, Member, Supervisor

    killed: list[str] = []
    monkeypatch.setattr(ray, "kill", lambda actor, no_restart: killed.append(actor))
    health = Health()
    sup = Supervisor(health)
    for slot in (0, 1, 2):
        sup.members[f"worker/{slot}"] = Member(f"worker/{slot}", f"actor{slot}", str, dict, "resumes")
    now = time.monotonic()
    health.started_at.update({0: now - 100, 1: now - 100, 2: now - 700})
    health.last_seen.update({1: now - 70, 0: now - 200})  # worker 0's report is its last incarnation's
    sup.replace_silent(60.0, 600.0, env_steps=0, plenty=10**9)
    # 0: started 100 s ago, no report of its own yet: within 600; 1: silent 70 s after reporting; 2: never started
    assert killed == ["actor1", "actor2"]
    assert health.started_at[1] >= now and health.started_at[2] >= now and health.started_at[0] == now - 100
    sup.replace_silent(60.0, 90.0, env_steps=0, plenty=10**9)
    assert killed[2:] == ["actor0"]
