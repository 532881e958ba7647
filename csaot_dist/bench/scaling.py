"""Training-throughput scaling curve: env steps/s against the number of rollout workers.

    csaot bench scaling                                   (or: csaot bench scaling ...)
    csaot bench scaling --workers 1 2 3 4 --seconds 40 --warmup 15 --methods csaot single
    csaot bench scaling --workers 1 2 --seconds 20 --warmup 10 --nodes 2   # quick pass

For each worker count N in ``--workers`` (default 1 .. 2 x cores):

(a) raw env: N processes stepping TrackingEnv with random actions (``common.raw_env``), the ceiling;
(b) the full system (N Ray rollout workers, the method's PPO learners, zenoh, MLflow) on a local Ray
    instance, for each of ``--methods``. Its rate is measured as every system row is (``common.run_system``): the slope of
    the MLflow metric ``perf/env_steps`` after ``--warmup`` seconds of sampling (Ray start-up, the
    first weights and the first updates left out), over the rest of the run (``--seconds``);
(c) the same system on a multi-node ``ray.cluster_utils.Cluster`` (``--nodes`` simulated nodes of
    ``--node-cpus`` logical CPUs each, in a child process), with the cluster's address passed to
    ``csaot_dist.runtime.driver.train(cfg, address=...)``, for each N in ``--cluster-workers``
    (default: the largest N). The simulated nodes run on this machine, so the driver's zenoh hub on
    127.0.0.1 reaches every member; the point shows what the cluster path (SPREAD placement over
    nodes, members connecting to the hub) costs over one node, not that more cores help.

Output: a Markdown table (workers, raw steps/s, system steps/s, ratio system/raw, per-worker
efficiency), the CSV and a figure (steps/s vs workers: raw and system curves, the cluster points,
the ideal linear line and the core count) at ``--out`` (default docs/figures/scaling.png and .csv).

Per-worker efficiency of a curve at N is rate(N) / (N x rate(N0) / N0), N0 the smallest N measured:
1.0 is linear scaling, 0.5 means each worker delivers half of what the first one did.

How to read where the curve bends. Each added worker should add one worker's rate while there is a
free core for it; the curve bends at the first N where the marginal gain (printed per step) drops
well below one worker's rate, and that N is the number of cores the workers actually get.
- The raw curve bends at the machine's core count (one env per core, nothing shared).
- The system curve bends earlier when learners share the cores: on the 2-core development VM, CSAOT's
  four learners keep ~1.3 cores busy already with one worker (docs/benchmarks.md), so the system
  bends at 1 worker, and past it extra workers only time-slice the same two cores with the learners (steps/s flat or falling,
  efficiency ~ 1/N) while the raw curve stays flat at ~2 cores' worth. The gap between the curves at
  N = 1 is the per-step cost of inference and transport; the gap growing with N is the learners' share
  of the cores. On a machine with more cores than workers + learners the system curve follows the raw
  one up to the core count, at the N = 1 ratio.
- The cluster point's distance below the local curve at the same N is what the multi-node path costs
  (~10 % on the 2-core VM); on real nodes each node's cores add to the curve, which then bends at the cluster's core count.

Resource requests: Ray only schedules by them, it does not cap CPU use. To place N workers on a
machine with fewer cores (the point of the curve past the bend), the system runs ask for 0.05 CPU per
learner and at most 0.5 CPU per worker, shrunk so that all actors fit every node.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from csaot_dist.bench.common import raw_env, run_system
from csaot_dist.bench.scaling_report import CSV_FIELDS, bend, efficiencies, make_rows, markdown, plot, write_csv  # noqa: F401  (re-exported)


# ------------------------------------------------------------------------------------ cluster child
def cluster_child(spec: dict[str, Any]) -> dict[str, Any]:
    """In its own process: a simulated multi-node Ray cluster, one training run on it, then teardown."""
    import ray
    from ray.cluster_utils import Cluster

    nodes, cpus = int(spec["nodes"]), float(spec["node_cpus"])
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": cpus})
    try:
        for _ in range(nodes - 1):
            cluster.add_node(num_cpus=cpus)
        cluster.wait_for_nodes()
        out = run_system(
            spec["method"],
            int(spec["workers"]),
            spec["map"],
            tuple(spec["frame"]),
            spec["seconds"],
            spec["warmup"],
            spec["startup"],
            spec["store"],
            spec["ckpt"],
            address=cluster.address,
            node_cpus=cpus,
            nodes=nodes,
            config=spec.get("config"),
            extra=spec.get("extra"),
            preset=spec.get("preset", True),
        )
        return out
    finally:
        if ray.is_initialized():
            ray.shutdown()
        cluster.shutdown()


def run_cluster(spec: dict[str, Any], timeout: float) -> dict[str, Any]:
    """Run ``cluster_child`` in a subprocess (a Cluster must not share this process's Ray state)."""
    proc = subprocess.run(
        [sys.executable, "-m", "csaot_dist.bench.scaling", "--cluster-child", json.dumps(spec)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=os.getcwd(),
    )
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
    raise RuntimeError(f"cluster run failed (exit {proc.returncode}):\n{tail}")


# -------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> None:
    cores = os.cpu_count() or 1
    ap = argparse.ArgumentParser(
        prog="csaot bench scaling", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--workers",
        type=int,
        nargs="+",
        default=list(range(1, 2 * cores + 1)),
        help="worker counts (default 1 .. 2 x cores)",
    )
    ap.add_argument("--seconds", type=float, default=40.0, help="measured seconds per system run (and raw env run)")
    ap.add_argument("--warmup", type=float, default=15.0, help="seconds of sampling left out before measuring")
    ap.add_argument(
        "--startup",
        type=float,
        default=30.0,
        help="allowance for Ray/actor start-up inside each run's wall-time budget",
    )
    ap.add_argument("--map", default="SingleTurn")
    ap.add_argument("--frame", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    ap.add_argument(
        "--methods",
        nargs="+",
        default=["csaot"],
        choices=["csaot", "single", "config"],
        help="method presets over the config; config: the --config YAML's own method, no preset over it "
        "(e.g. --config configs/recommended/SingleTurn.yaml --methods config)",
    )
    ap.add_argument("--config", default=None, help="base experiment YAML (default the smoke config)")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="config override for every system run, e.g. --set runtime.envs_per_worker=4",
    )
    ap.add_argument("--nodes", type=int, default=2, help="simulated Ray nodes for the cluster points (< 2: none)")
    ap.add_argument("--node-cpus", type=float, default=1.0, help="logical CPUs per simulated node")
    ap.add_argument(
        "--cluster-workers",
        type=int,
        nargs="+",
        default=None,
        help="worker counts on the cluster (default: the largest of --workers)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("docs/figures/scaling.png"),
        help="figure path; the CSV goes beside it with a .csv suffix",
    )
    ap.add_argument("--cluster-child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.cluster_child is not None:  # internal: one cluster measurement, result on stdout
        print("RESULT " + json.dumps(cluster_child(json.loads(args.cluster_child))), flush=True)
        return

    if "config" in args.methods and args.config is None:
        ap.error("--methods config needs --config (a YAML whose own method runs)")
    # label -> (the method that sizes the learners, whether its preset goes over the config)
    runs = {m: (m, True) for m in args.methods if m != "config"}
    if "config" in args.methods:
        from csaot_dist.config import load_config

        runs["config"] = (load_config(args.config).agents.method, False)
    workers = sorted(set(args.workers))
    cluster_workers = sorted(set(args.cluster_workers or [max(workers)])) if args.nodes >= 2 else []
    frame = tuple(args.frame)
    tmp = tempfile.mkdtemp(prefix="csaot-scaling-")
    store = f"sqlite:///{tmp}/mlflow.db"
    failures: list[str] = []

    raw: dict[int, float] = {}
    for n in sorted(set(workers) | set(cluster_workers)):
        print(f"raw env, {n} process(es), {args.seconds:.0f} s ...", flush=True)
        raw[n] = raw_env(n, args.map, frame, args.seconds)
        print(f"  {raw[n]:.1f} steps/s", flush=True)

    local: dict[str, dict[int, dict]] = {}
    for method in args.methods:
        for n in workers:
            print(f"{method}, {n} worker(s), local Ray ...", flush=True)
            try:
                res = run_system(
                    runs[method][0],
                    n,
                    args.map,
                    frame,
                    args.seconds,
                    args.warmup,
                    args.startup,
                    store,
                    f"{tmp}/ckpt",
                    config=args.config,
                    extra=args.overrides,
                    preset=runs[method][1],
                )
            except Exception as e:  # one failed point must not lose the others
                failures.append(f"{method}, {n} workers, local: {type(e).__name__}: {e}")
                print(f"  failed: {e}", flush=True)
                continue
            local.setdefault(method, {})[n] = res
            print(f"  {res['system_steps_per_s']:.1f} steps/s over {res['window_s']:.0f} s", flush=True)

    cluster: dict[str, dict[int, dict]] = {}
    for method in args.methods:
        for n in cluster_workers:
            print(f"{method}, {n} worker(s), {args.nodes}-node cluster ({args.node_cpus:g} CPUs each) ...", flush=True)
            spec = {
                "method": runs[method][0],
                "preset": runs[method][1],
                "workers": n,
                "map": args.map,
                "frame": list(frame),
                "seconds": args.seconds,
                "warmup": args.warmup,
                "startup": args.startup,
                "store": store,
                "ckpt": f"{tmp}/ckpt",
                "nodes": args.nodes,
                "node_cpus": args.node_cpus,
                "config": args.config,
                "extra": args.overrides,
            }
            try:
                res = run_cluster(spec, timeout=args.startup + args.warmup + args.seconds + 300)
            except Exception as e:
                failures.append(f"{method}, {n} workers, {args.nodes}-node cluster: {type(e).__name__}: {e}")
                print(f"  failed: {e}", flush=True)
                continue
            cluster.setdefault(method, {})[n] = res
            print(
                f"  {res['system_steps_per_s']:.1f} steps/s over {res['window_s']:.0f} s, workers on "
                f"{res['nodes_used']} node(s)",
                flush=True,
            )

    rows = make_rows(raw, local, cluster, args.nodes)
    print(
        f"\nmap {args.map}, frame {frame[0]}x{frame[1]}, {args.seconds:.0f} s measured after {args.warmup:.0f} s "
        f"warm-up, {cores} cores"
        + (
            f"; cluster: {args.nodes} simulated nodes x {args.node_cpus:g} CPUs on this machine"
            if cluster_workers
            else ""
        )
        + "\n"
    )
    print(markdown(rows))
    print()
    curves = {
        "raw env": raw,
        **{f"{m}, local Ray": {n: p["system_steps_per_s"] for n, p in pts.items()} for m, pts in local.items()},
    }
    for name, pts in curves.items():
        at, gains = bend(pts)
        steps = ", ".join(f"{a}->{b}: {g:+.2f}" for a, b, g in gains) if gains else "-"
        where = (
            f"bends at {at} worker{'' if at == 1 else 's'}" if at is not None else "does not bend in the measured range"
        )
        print(f"- {name}: {where} (marginal gain per added worker, as a fraction of the first worker's rate: {steps})")

    short = [
        f"{r['setup']} {r['method']} x{r['workers']} ({r['window_s']:.0f} s)"
        for r in rows
        if r.get("window_s") is not None and r["window_s"] < 0.6 * args.seconds
    ]
    if short:
        print(f"- short measuring windows (start-up ate into the budget; raise --startup): {', '.join(short)}")

    csv_path = args.out.with_suffix(".csv")
    write_csv(rows, csv_path)
    title = (
        f"{args.map} {frame[0]}x{frame[1]}, {cores} cores, {args.seconds:.0f} s after {args.warmup:.0f} s warm-up"
        + (f"; cluster = {args.nodes} simulated nodes" if cluster else "")
    )
    plot(raw, local, cluster, args.nodes, args.out, title)
    print(f"\nwrote {args.out} and {csv_path}")
    if failures:
        print("\nfailed points:\n" + "\n".join(f"- {f}" for f in failures))


if __name__ == "__main__":
    main()
