"""Training throughput of the full system against the raw env and two reference trainers, side by side.

    csaot bench train --workers 2 --seconds 60        (or: csaot bench train ...)

1. raw env: N processes stepping TrackingEnv with random actions (the ceiling);
2. references (``--references``, default both; ``--references none`` or nothing skips them):
   ``rllib``: Ray RLlib PPO on the new API stack, N env runners (``references/rllib.py``; needs the
   ``bench`` extra, skipped with a message when RLlib is not importable); ``rllib-ma``: the same with
   four policies, one per CSAOT role, on the PettingZoo face (equal work: the ratio column compares with it);
   ``cleanrl``: CleanRL-style PPO, N env processes and one learner process (``references/cleanrl.py``).
   Both train on the frame only, without LSTM or MoP; their module docstrings say what else differs;
3. CSAOT: the full system (N Ray rollout workers, four PPO learners, zenoh, MLflow), once per
   ``--envs-per-worker`` value (default 1 and 4: each worker steps that many envs with one batched
   forward pass per step);
4. SingleAgent: the same runtime with one learner, likewise;
5. ``--configs``: YAMLs as they ship (only map, workers and budget set), and each again with every
   ``--variants`` setting, so that an option's cost is measured beside the config without it.
Throughput of 2 to 4 is the slope of env steps over the steady part of the run (the first
``--warmup`` seconds of sampling are left out, so Ray start-up and the first weights do not count).
Prints a Markdown table with the ratios to the raw env (and to RLlib multi-agent, when its row is there), and
where our workers' time went.
"""

from __future__ import annotations

import argparse
import functools
import os
import tempfile
import traceback
from collections.abc import Callable
from pathlib import Path

from csaot_dist.bench.common import raw_env, run_system
from csaot_dist.methods import METHODS

REFERENCES = {
    "rllib": "RLlib PPO (new API stack)",
    "rllib-ma": "RLlib multi-agent PPO (4 policies, one per role)",
    "cleanrl": "CleanRL-style PPO (1 process)",
}


def system(
    method: str,
    n: int,
    map_name: str,
    frame: tuple[int, int],
    seconds: float,
    warmup: float,
    store: str,
    ckpt: str,
    envs_per_worker: int = 1,
    startup: float = 30.0,
    config: str | None = None,
    overrides: list[str] | None = None,
) -> dict[str, float]:
    """One training run of our system, measured as every system row is (``common.run_system``).
    ``config``: a YAML of its own (its method, networks, teacher) instead of the smoke config;
    ``overrides``: KEY=VALUE settings on top of it."""
    res = run_system(
        method,
        n,
        map_name,
        frame,
        seconds,
        warmup,
        startup,
        store,
        ckpt,
        config=config,
        preset=config is None,
        extra=[f"runtime.envs_per_worker={envs_per_worker}", *(overrides or [])],
    )
    return {"steps_per_s": res["system_steps_per_s"], **res}


def reference(
    name: str, n: int, map_name: str, frame: tuple[int, int], seconds: float, warmup: float
) -> dict[str, float] | None:
    """One reference row, or None (with a printed reason) when it cannot run here."""
    run: Callable[[int, str, tuple[int, int], float, float], dict[str, float]]
    if name in ("rllib", "rllib-ma"):
        from csaot_dist.bench.references import rllib as ref_rllib

        why = ref_rllib.available()
        if why:
            print(
                f"skipping the RLlib reference: RLlib is not importable ({why}); "
                'install it with pip install -e ".[bench]"',
                flush=True,
            )
            return None
        run = functools.partial(ref_rllib.rllib_ppo, multi_agent=name == "rllib-ma")
    else:
        from csaot_dist.bench.references import cleanrl as ref_cleanrl

        run = ref_cleanrl.cleanrl_ppo
    try:
        return run(n, map_name, frame, seconds, warmup)
    except Exception:  # noqa: BLE001 -- one failed reference must not lose the other rows
        traceback.print_exc()
        print(f"the {REFERENCES[name]} reference failed (traceback above); its row is left out", flush=True)
        return None


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seconds", type=float, default=60.0, help="measured seconds per system")
    ap.add_argument("--warmup", type=float, default=20.0)
    ap.add_argument("--map", default="SingleTurn")
    ap.add_argument("--frame", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    ap.add_argument(
        "--methods",
        nargs="*",
        default=["csaot", "single"],
        help="methods on the smoke config (one row per --envs-per-worker value; none: only --configs)",
    )
    ap.add_argument(
        "--envs-per-worker",
        type=int,
        nargs="+",
        default=[1, 4],
        help="runtime.envs_per_worker values to run each method with (one row each)",
    )
    ap.add_argument(
        "--configs",
        nargs="*",
        default=[],
        metavar="YAML",
        help="also run these configs (e.g. configs/recommended/SingleTurn.yaml: the one that reaches the "
        "learning targets), one row per config and --envs-per-worker value; their map is --map",
    )
    ap.add_argument(
        "--variants",
        nargs="*",
        default=[],
        metavar="'KEY=VALUE ...'",
        help="each --configs row again with these settings, one row per variant (a variant: one or more "
        "KEY=VALUE separated by spaces, e.g. 'agents.teacher.label_every=2'), side by side in one run",
    )
    ap.add_argument(
        "--references",
        nargs="*",
        default=list(REFERENCES),
        choices=[*REFERENCES, "none"],
        help="reference trainers to run after the raw env (none, or nothing: skip them)",
    )
    args = ap.parse_args(argv)
    refs = [r for r in args.references if r != "none"]
    from csaot_dist.config import load_config

    variants = [[], *(v.split() for v in args.variants)]
    # Each config's method per variant; a bad path or key fails now, not after the rows before it have run.
    methods = {
        (config, i): load_config(config, v).agents.method for config in args.configs for i, v in enumerate(variants)
    }
    frame = tuple(args.frame)
    tmp = tempfile.mkdtemp(prefix="csaot-bench-")
    store = f"sqlite:///{tmp}/mlflow.db"
    raw = raw_env(args.workers, args.map, frame, args.seconds)
    rows: list[tuple[str, float, dict[str, float]]] = [("raw env, random actions", raw, {})]
    rllib = None
    for name in refs:
        res = reference(name, args.workers, args.map, frame, args.seconds, args.warmup)
        if res is not None:
            rows.append((REFERENCES[name], res["steps_per_s"], res))
            if name == "rllib-ma" and res["steps_per_s"] > 0:  # equal work: CSAOT's rows are compared with it
                rllib = res["steps_per_s"]
    for method in args.methods:
        for e in args.envs_per_worker:
            res = system(method, args.workers, args.map, frame, args.seconds, args.warmup, store, f"{tmp}/ckpt", e)
            label = METHODS[method].label_with_learners
            rows.append((f"{label}, {e} env{'s' if e > 1 else ''}/worker", res["steps_per_s"], res))
    for config in args.configs:
        for i, variant in enumerate(variants):
            method = methods[config, i]
            for e in args.envs_per_worker:
                res = system(
                    method,
                    args.workers,
                    args.map,
                    frame,
                    args.seconds,
                    args.warmup,
                    store,
                    f"{tmp}/ckpt",
                    e,
                    config=str(Path(config).resolve()),
                    overrides=variant,
                )
                shown = f" with `{' '.join(variant)}`" if variant else ""
                rows.append(
                    (f"`{config}`{shown} ({method}), {e} env{'s' if e > 1 else ''}/worker", res["steps_per_s"], res)
                )
    print(
        f"\n{args.workers} workers/processes, map {args.map}, frame {frame[0]}x{frame[1]}, "
        f"{args.seconds:.0f} s measured after {args.warmup:.0f} s warm-up, {os.cpu_count()} cores\n"
    )
    vs_rllib = " ratio to RLlib |" if rllib is not None else ""
    print(
        f"| system | env steps/s | ratio to raw env |{vs_rllib} worker time: inference | env | teacher | transport | "
        "learner CPU (cores busy) | policy lag (median) | fragments dropped |"
    )
    print("| --- " * (10 + (rllib is not None)) + "|")
    for name, rate, res in rows:

        def pct(k: str, res: dict = res) -> str:
            return f"{res[k] * 100:.0f} %" if k in res else "-"

        lag = f"{res['policy_lag_median']:.1f}" if "policy_lag_median" in res else "-"
        busy = f"{res['learner_busy']:.2f}" if "learner_busy" in res else "-"
        ratio_rllib = f" {rate / rllib:.2f} |" if rllib is not None else ""
        drop = f"{res['dropped_frac'] * 100:.1f} %" if "dropped_frac" in res else "-"
        print(
            f"| {name} | {rate:.1f} | {rate / raw:.2f} |{ratio_rllib} {pct('inference_frac')} | {pct('env_frac')} | "
            f"{pct('teacher_frac')} | {pct('transport_frac')} | {busy} | {lag} | {drop} |"
        )


if __name__ == "__main__":
    main()
