"""Failure injection with numbers: kill workers and a learner mid-run, measure recovery and throughput.

    csaot bench recovery --seconds 150

Runs the smoke config (CSAOT, 2 workers, 4 learners) for ``--seconds`` of wall time. After a
warm-up it kills worker 0, later worker 1, then the navigation learner, then worker 0 again
(``ray.kill`` with restart, i.e. a crashed process). Prints a Markdown table: per failure, the
driver-measured recovery time (failure noticed → first report of the replacement), env steps/s in
the 20 s before and after, and at the end what was dropped (fragments by reason) and whether any
step was counted twice.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time

from csaot_dist.bench.common import smoke_config


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench recovery", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=150.0)
    ap.add_argument("--warmup", type=float, default=40.0)
    args = ap.parse_args(argv)

    import ray
    from mlflow import MlflowClient

    from csaot_dist.config import load_config
    from csaot_dist.runtime.driver import train
    from csaot_dist.runtime.supervisor import find_actor

    tmp = tempfile.mkdtemp(prefix="csaot-recovery-")
    store = f"sqlite:///{tmp}/mlflow.db"
    cfg = load_config(
        smoke_config(),
        [
            "runtime.budget.env_steps=100000000",
            f"runtime.budget.wall_time_s={args.seconds}",
            "runtime.checkpoint_every=2",
            f"tracking.uri={store}",
            "tracking.experiment=recovery",
            f"runtime.checkpoint_dir={tmp}/ckpt",
            "tracking.log_checkpoints=false",
        ],
    )
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("r", train(cfg, show_progress=False)), daemon=True)
    t0 = time.monotonic()
    t.start()
    client = MlflowClient(store)
    while not (exp := client.get_experiment_by_name("recovery")) or not client.search_runs([exp.experiment_id]):
        time.sleep(0.5)
    run_id = client.search_runs([exp.experiment_id])[0].info.run_id

    gap = (args.seconds - args.warmup - 20) / 4
    plan: list[tuple[str, tuple[str, str | int]]] = [  # (label, (actor kind, worker index or role))
        ("worker 0", ("worker", 0)),
        ("worker 1", ("worker", 1)),
        ("learner navigation", ("learner", "navigation")),
        ("worker 0 again", ("worker", 0)),
    ]
    kills: list[tuple[str, float]] = []
    for i, (label, (kind, ident)) in enumerate(plan):
        while time.monotonic() - t0 < args.warmup + i * gap:
            time.sleep(0.2)
        ray.kill(find_actor(run_id, kind, ident), no_restart=False)
        kills.append((label, time.time()))
    t.join()
    result = out["r"]
    hist = sorted(client.get_metric_history(run_id, "perf/env_steps"), key=lambda m: m.timestamp)

    def rate(t_from: float, t_to: float) -> float:
        pts = [m for m in hist if t_from * 1000 <= m.timestamp <= t_to * 1000]
        if len(pts) < 2:
            return float("nan")
        return (pts[-1].value - pts[0].value) / ((pts[-1].timestamp - pts[0].timestamp) / 1000)

    rec = {
        "worker": [dt for k, dt in result.recoveries if k == "worker"],
        "learner": [dt for k, dt in result.recoveries if k == "learner"],
    }
    print(f"\n{args.seconds:.0f} s run, {result.env_steps} env steps, {result.restarts} restarts\n")
    print("| failure injected | recovery (s) | env steps/s, 20 s before | 20 s after |")
    print("| --- | --- | --- | --- |")
    counters = {"worker": 0, "learner": 0}
    for label, at in kills:
        kind = "learner" if label.startswith("learner") else "worker"
        dt = rec[kind][counters[kind]] if counters[kind] < len(rec[kind]) else float("nan")
        counters[kind] += 1
        print(f"| {label} | {dt:.1f} | {rate(at - 20, at):.1f} | {rate(at, at + 20):.1f} |")
    metrics = client.get_run(run_id).data.metrics
    dropped = {
        k[len("learner/") :]: v for k, v in metrics.items() if k.startswith("learner/") and "/dropped_" in k and v
    }
    print(f"\nlearner drops at the end: {dropped}")
    print(f"learner versions: {result.learner_versions}")
    for role in result.learner_versions:
        vs = [
            m.value
            for m in sorted(client.get_metric_history(run_id, f"learner/{role}/version"), key=lambda m: m.timestamp)
        ]
        print(f"{role}: versions monotonic = {vs == sorted(vs)}")
    ray.shutdown()


if __name__ == "__main__":
    main()
