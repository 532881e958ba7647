"""What the throughput benchmarks share: the raw-env ceiling, one training run of the full system, and
the steady rate read from its MLflow metrics (``train``, ``scaling`` and ``recovery`` measure alike)."""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
from importlib import resources
from pathlib import Path
from typing import Any

LEARNER_CPUS = 0.05


def smoke_config() -> Path:
    """The smoke config (a minute on 2 cores), shipped inside the package so an installed ``csaot bench``
    has it too; ``configs/smoke.yaml`` in a checkout is a link to this file."""
    return Path(str(resources.files("csaot_dist") / "config_files" / "smoke.yaml"))


def _raw_env_worker(args: tuple[str, tuple[int, int], float, int, mp.Queue]) -> None:
    map_name, frame, seconds, seed, out = args
    import numpy as np

    from csaot_dist.bench.references.common import make_tracking_env

    env = make_tracking_env(map_name, frame)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(rng.uniform(-0.5, 0.5, size=2).astype(np.float32))
        steps += 1
        if term or trunc:
            env.reset()
    out.put(steps / (time.perf_counter() - t0))
    env.close()


def raw_env(n: int, map_name: str, frame: tuple[int, int], seconds: float) -> float:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_raw_env_worker, args=((map_name, frame, seconds, i, q),)) for i in range(n)]
    for p in procs:
        p.start()
    rates = [q.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join()
    return sum(rates)


def n_learners(method: str) -> int:
    from csaot_dist.agents.role_agent import roles_for

    return len(roles_for(method))


def resource_requests(workers: int, learners: int, node_cpus: float, nodes: int = 1) -> tuple[float, float]:
    """(worker_cpus, learner_cpus) so that all learners plus ceil(workers / nodes) workers fit one node."""
    per_node = math.ceil(workers / max(1, nodes))
    free = node_cpus - learners * LEARNER_CPUS
    worker = math.floor(100 * min(0.5, free / per_node)) / 100 - (0.01 if free / per_node < 0.5 else 0.0)
    if worker < 0.01:
        raise ValueError(f"{workers} workers and {learners} learners do not fit {nodes} node(s) of {node_cpus} CPUs")
    return round(worker, 2), LEARNER_CPUS


def steady_rate(store: str, run_id: str, warmup: float) -> tuple[float, float]:
    """(env steps/s, window seconds): slope of ``perf/env_steps`` from ``warmup`` s after the first
    sample to the last one (how every system row is measured)."""
    from mlflow import MlflowClient

    hist = sorted(MlflowClient(store).get_metric_history(run_id, "perf/env_steps"), key=lambda m: m.timestamp)
    hist = [m for m in hist if m.value > 0]
    if not hist:
        raise RuntimeError(f"run {run_id}: no env steps were logged")
    steady = [m for m in hist if m.timestamp - hist[0].timestamp >= warmup * 1000]
    if len(steady) < 2:
        raise RuntimeError(f"run {run_id}: too few samples after the {warmup:.0f} s warm-up; raise --seconds")
    window = (steady[-1].timestamp - steady[0].timestamp) / 1000
    return (steady[-1].value - steady[0].value) / window, window


def run_figures(metrics: dict[str, float]) -> dict[str, float]:
    """From a finished run's final metrics: where the workers' time went, the learners' busy cores,
    the worst role's median policy lag, and the share of fragments the learners dropped."""
    out: dict[str, float] = {}
    for k in ("inference_frac", "env_frac", "teacher_frac", "transport_frac"):
        if f"perf/worker_{k}" in metrics:
            out[k] = metrics[f"perf/worker_{k}"]
    upd = {k.rsplit("/", 1)[0]: v for k, v in metrics.items() if k.startswith("learner/") and k.endswith("/update_s")}
    ups = {
        k.rsplit("/", 1)[0]: v for k, v in metrics.items() if k.startswith("learner/") and k.endswith("/updates_per_s")
    }
    if upd and ups:
        out["learner_busy"] = sum(upd[r] * ups[r] for r in upd if r in ups)
    # Only samples the learners use count: the share of fragments dropped, any reason.
    accepted = sum(v for k, v in metrics.items() if k.startswith("learner/") and k.endswith("/accepted"))
    dropped = sum(v for k, v in metrics.items() if k.startswith("learner/") and "/dropped_" in k)
    if accepted + dropped:
        out["dropped_frac"] = dropped / (accepted + dropped)
    lags = [v for k, v in metrics.items() if k.endswith("/policy_lag_median")]
    if lags:
        out["policy_lag_median"] = max(lags)
    return out


def run_system(
    method: str,
    n: int,
    map_name: str,
    frame: tuple[int, int],
    seconds: float,
    warmup: float,
    startup: float,
    store: str,
    ckpt: str,
    *,
    address: str | None = None,
    node_cpus: float | None = None,
    nodes: int = 1,
    config: str | None = None,
    extra: list[str] | None = None,
    preset: bool = True,
) -> dict[str, Any]:
    """One training run of the full system with ``n`` workers; its steady steps/s and where the time went."""
    from mlflow import MlflowClient

    from csaot_dist.config import load_config
    from csaot_dist.runtime.driver import train

    worker_cpus, learner_cpus = resource_requests(n, n_learners(method), node_cpus or float(os.cpu_count() or 1), nodes)
    from csaot_dist.evaluate.generalize import method_overrides

    # preset=False: the config (e.g. a recommended one) brings its own method; no preset over it.
    overrides = [
        *(method_overrides(method) if preset else []),
        f"env.map={map_name}",
        f"env.frame_size=[{frame[0]}, {frame[1]}]",
        f"runtime.num_workers={n}",
        "runtime.budget.env_steps=100000000",
        f"runtime.budget.wall_time_s={startup + warmup + seconds}",
        f"runtime.worker_cpus={worker_cpus}",
        f"runtime.learner_cpus={learner_cpus}",
        f"tracking.uri={store}",
        f"tracking.experiment=bench-scaling-{method}",
        f"runtime.checkpoint_dir={ckpt}",
        "tracking.log_checkpoints=false",
    ]
    cfg = load_config(config or smoke_config(), [*overrides, *(extra or [])])
    result = train(cfg, address=address, show_progress=False)
    rate, window = steady_rate(store, result.run_id, warmup)
    metrics = MlflowClient(store).get_run(result.run_id).data.metrics
    out: dict[str, Any] = {
        "system_steps_per_s": rate,
        "window_s": window,
        "run_id": result.run_id,
        "nodes_used": len({s.get("node") for s in result.worker_summaries if s.get("node")}),
    }
    out.update(run_figures(metrics))
    return out
