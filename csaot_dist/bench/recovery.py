"""Failure injection with numbers: kill workers and a learner mid-run, measure recovery and throughput.

    csaot bench recovery --seconds 150
    csaot bench recovery --driver      (the driver SIGKILLed, then `csaot train --resume`, timed)
    csaot bench recovery --seconds 1800 --soak-every 60      (the soak)

Runs the smoke config (CSAOT, 2 workers, 4 learners) for ``--seconds`` of wall time. After a
warm-up it kills worker 0, later worker 1, then the navigation learner, then worker 0 again
(``ray.kill`` with restart, i.e. a crashed process). Prints a Markdown table: per failure, the
driver-measured recovery time (failure noticed → first report of the replacement), env steps/s in
the 20 s before and after, and at the end what the learners dropped (fragments by reason: a fragment
delivered twice is dropped as a duplicate, and the driver counts each worker report once per incarnation
and sequence number) and whether every learner's versions only went up.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time

from csaot_dist.bench.common import smoke_config


def driver_kill_resume(warmup_versions: int = 2) -> dict[str, float]:
    """``csaot train`` (the smoke config, its own local Ray) SIGKILLed once the navigation learner has made
    ``warmup_versions`` updates, then ``csaot train --resume RUN_ID``: seconds from the resume's start to
    the run counting env steps again, and to its end; env steps before the kill and at the end."""
    import os
    import signal
    import subprocess
    import sys

    from mlflow import MlflowClient

    tmp = tempfile.mkdtemp(prefix="csaot-recovery-driver-")
    store = f"sqlite:///{tmp}/mlflow.db"
    base = [sys.executable, "-m", "csaot_dist.cli", "train", "--no-progress"]
    env = {**os.environ, "MLFLOW_TRACKING_URI": store}
    sets = ["runtime.budget.env_steps=3000", "runtime.checkpoint_every=1", f"runtime.checkpoint_dir={tmp}/ckpt"]
    first = subprocess.Popen(
        base + ["--config", smoke_config(), *(a for s in sets for a in ("--set", s))],
        cwd=tmp,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its Ray goes with its group
    )
    client = MlflowClient(store)

    def metric(run_id: str, key: str) -> float:
        return client.get_run(run_id).data.metrics.get(key, -1.0)

    try:
        while not (exp := client.get_experiment_by_name("smoke")) or not client.search_runs([exp.experiment_id]):
            time.sleep(0.5)
        run_id = client.search_runs([exp.experiment_id])[0].info.run_id
        while metric(run_id, "learner/navigation/version") < warmup_versions:
            if first.poll() is not None:
                raise RuntimeError(f"the first driver exited ({first.returncode}) before it could be killed")
            time.sleep(0.5)
        before = metric(run_id, "perf/env_steps")
        os.killpg(first.pid, signal.SIGKILL)  # the driver and the Ray it started: the machine lost power
        first.wait(30)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
    t0 = time.monotonic()
    second = subprocess.Popen(
        base + ["--resume", run_id], cwd=tmp, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    sampling = float("nan")
    while second.poll() is None:
        if sampling != sampling and metric(run_id, "perf/env_steps") > before:  # nan: not yet
            sampling = time.monotonic() - t0
        time.sleep(0.5)
    if second.returncode:
        raise RuntimeError(f"the resumed driver exited with {second.returncode}")
    return {
        "steps_before_kill": before,
        "resume_to_sampling_s": sampling,
        "resume_to_end_s": time.monotonic() - t0,
        "steps_at_end": metric(run_id, "perf/env_steps"),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench recovery", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=150.0)
    ap.add_argument("--warmup", type=float, default=40.0)
    ap.add_argument(
        "--soak-every",
        type=float,
        default=0.0,
        help="the soak: kill a random worker or learner every this many seconds (e.g. --seconds 1800 "
        "--soak-every 60), then check the run's memory with `csaot bench memory --run RUN_ID`",
    )
    ap.add_argument(
        "--soak-kinds",
        nargs="+",
        choices=("worker", "learner"),
        default=["worker", "learner"],
        help="what the soak kills (e.g. worker alone: which kind of replacement costs the memory)",
    )
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="override a key of the smoke config (repeatable), e.g. runtime.share_observations=false",
    )  # fmt: skip
    ap.add_argument(
        "--driver",
        action="store_true",
        help="instead: SIGKILL the driver (and its Ray) mid-run and time `csaot train --resume`",
    )
    args = ap.parse_args(argv)
    if args.driver:
        r = driver_kill_resume()
        print("| driver SIGKILLed, then `csaot train --resume` | value |\n| --- | ---: |")
        print(f"| env steps when killed | {r['steps_before_kill']:.0f} |")
        print(f"| resume start to env steps counted again (s) | {r['resume_to_sampling_s']:.1f} |")
        print(f"| resume start to the run's end (s) | {r['resume_to_end_s']:.1f} |")
        print(f"| env steps at the end | {r['steps_at_end']:.0f} |")
        return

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
            *args.overrides,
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

    plan: list[tuple[str, tuple[str, str | int]]]  # (label, (actor kind, worker index or role))
    if args.soak_every:
        # The soak: a worker or a learner, drawn at random (seeded), killed every --soak-every seconds.
        import random

        draw, roles = random.Random(0), ("detection", "movement", "obstacle", "navigation")
        n = max(1, int((args.seconds - args.warmup - 20) // args.soak_every))
        gap = args.soak_every
        plan = []
        for i in range(n):
            kind = draw.choice(tuple(args.soak_kinds))
            ident: str | int = draw.choice((0, 1)) if kind == "worker" else draw.choice(roles)
            plan.append((f"{kind} {ident} (#{i + 1})", (kind, ident)))
    else:
        gap = (args.seconds - args.warmup - 20) / 4
        plan = [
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
    print(f"run {run_id} in {store} (memory: csaot bench memory --uri {store} --run {run_id})")
    ray.shutdown()


if __name__ == "__main__":
    main()
