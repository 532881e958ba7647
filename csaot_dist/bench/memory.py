"""Leak check: resident memory of every worker and learner of a finished training run, from its MLflow
metrics (the target: over a 30-minute run neither may grow by more than 5 % after the first minute).

    csaot bench memory --uri sqlite:///mlflow.db --run RUN_ID [--limit 5]

Reads ``perf/worker_rss_mb_max`` (the largest worker's resident set, reported with every steps message)
and ``learner/<role>/rss_mb`` (each learner's, with its update stats), takes each series' first value
from one minute after the run's start on and its last value, and prints a Markdown table of both and
the growth. Exits 1 when a series grows by more than ``--limit`` per cent, 2 on a bad run id.
"""

from __future__ import annotations

import argparse
import sys


def growth_table(client, run_id: str, settle_s: float = 60.0) -> list[tuple[str, float, float, float, float]]:
    """(metric, value at ``settle_s``, last value, growth %, minutes covered) per RSS series of the run."""
    run = client.get_run(run_id)
    t0 = run.info.start_time
    rows = []
    for key in sorted(
        k
        for k in run.data.metrics
        if k == "perf/worker_rss_mb_max" or (k.startswith("learner/") and k.endswith("/rss_mb"))
    ):
        hist = sorted((m.timestamp, m.value) for m in client.get_metric_history(run_id, key))
        settled = [(t, v) for t, v in hist if t - t0 >= settle_s * 1000]
        if len(settled) < 2:
            continue
        first, last = settled[0][1], settled[-1][1]
        rows.append((key, first, last, 100.0 * (last - first) / first, (settled[-1][0] - t0) / 60000.0))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="csaot bench memory", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--uri", required=True, help="the run's tracking store")
    ap.add_argument("--run", required=True, help="MLflow run id of a `csaot train` run")
    ap.add_argument("--limit", type=float, default=5.0, help="largest allowed growth after the first minute, per cent")
    args = ap.parse_args(argv)
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    client = MlflowClient(args.uri)
    try:
        rows = growth_table(client, args.run)
    except MlflowException as e:
        print(f"no such run {args.run!r} in {args.uri}: {e.message}", file=sys.stderr)
        return 2
    if not rows:
        print(
            f"run {args.run} has no resident-memory series a minute after its start (too short, or no workers ran)",
            file=sys.stderr,
        )
        return 2
    print("| process (metric) | MiB at 1 min | MiB at the end | growth | minutes |")
    print("|---|---:|---:|---:|---:|")
    for key, first, last, pct, minutes in rows:
        print(f"| `{key}` | {first:.1f} | {last:.1f} | {pct:+.2f} % | {minutes:.1f} |")
    worst = max(r[3] for r in rows)
    print(f"\nlargest growth {worst:+.2f} % (limit {args.limit:.1f} %): {'ok' if worst <= args.limit else 'LEAK?'}")
    return 0 if worst <= args.limit else 1


if __name__ == "__main__":
    sys.exit(main())
