"""Where the time goes: a cProfile of a rollout worker and of a learner, each on its own, bucketed.

    csaot bench profile --seconds 15
    csaot bench profile --method single --seconds 15  # the SingleAgent baseline
    csaot bench profile --py-spy --py-spy-seconds 90  # also a flame graph of a Ray run

The two parts of the system are profiled directly, in this one process, one after the other, so each
profile holds that part's code and nothing else (no Ray, no zenoh threads, no driver):

1. worker: a ``Sampler`` (csaot_dist/runtime/sampler.py) stepping its env with the role agents'
   inference, and every fragment it emits encoded as the worker sends it (``Fragment.to_arrays`` +
   the safetensors codec), for ``--seconds``;
2. learner: for each role in turn, a batch of ``ppo.batch_fragments`` of those encoded fragments
   decoded and validated as the learner receives them (codec + ``parse_fragment``), one
   ``PPOLearner.update``, and the new weights encoded as the learner publishes them, for ``--seconds``.

Each function's own time (cProfile's tottime) goes to one bucket: physics/pybullet (PyBullet calls
and the env's own Python: world, vehicles, rewards), rendering (getCameraImage, camera.py), LIDAR
(rayTestBatch, lidar.py), policy forward (csaot_dist/agents; in the learner this is the training
forward pass), fragment encoding/safetensors (fragment building, codec, safetensors, weight
messages), PPO loss/backward/optimizer (csaot_dist/ppo, autograd, torch.optim, grad clipping), other.
A function without a bucket of its own (a numpy or torch builtin, an nn.Module's __call__) inherits
the buckets of its callers, split by how much of its time each caller accounts for, so e.g. a
``conv2d`` called by the agents counts as policy forward and ``np.frombuffer`` called by camera.py
as rendering. Shares add up to 100 % of the profiled time. cProfile adds a fixed cost per Python
call, which inflates call-heavy code (torch module dispatch) against C-heavy code (PyBullet): read
the shares as a ranking, and ``csaot bench env`` / ``csaot bench agents`` for unprofiled timings.

``--py-spy`` (needs py-spy, ``pip install -e .[bench]``) also records a sampling flame graph (SVG) of
a real Ray training run (``csaot train`` on the same config for ``--py-spy-seconds`` of wall time,
start-up included; all its subprocesses: driver, rollout workers, learners, Ray's own daemons). In
the SVG each process is one tower (``process PID: "ray::RolloutWorker..."``); click one to zoom. py-spy reads other processes' memory (ptrace); where that is not permitted
(containers without CAP_SYS_PTRACE, kernel.yama.ptrace_scope >= 2) the script says so and carries on.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from csaot_dist.bench.common import smoke_config
from csaot_dist.bench.profile_buckets import (  # noqa: F401  (re-exported)
    BUCKETS,
    ENCODING,
    LIDAR,
    OTHER,
    PHYSICS,
    POLICY,
    PPO,
    RENDERING,
    Func,
    bucket_shares_of,
    bucket_times,
    classify,
    norm_path,
    shares,
)


# ------------------------------------------------------------------------------------- profiling
def load_cfg(config: str | Path | None, method: str, overrides: Iterable[str] = ()) -> Any:
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.generalize import method_overrides

    return load_config(config, [*method_overrides(method), *overrides])


def profile_worker(cfg: Any, seconds: float) -> tuple[pstats.Stats, dict[str, Any]]:
    """cProfile of a Sampler for ``seconds``: env steps, inference, fragments built and encoded.
    Returns the stats and {steps, fragments, payloads (role -> list of encoded fragments), wall_s}."""
    import torch

    from csaot_dist.runtime.sampler import Sampler
    from csaot_dist.transport.codec import encode

    torch.set_num_threads(cfg.runtime.torch_threads)
    sampler = Sampler(cfg, "profile-0", cfg.runtime.seed + 1000)
    payloads: dict[str, list[bytes]] = defaultdict(list)
    sampler.sample()  # first reset and first forward passes out of the profile (one-off costs)
    prof = cProfile.Profile()
    steps = frags = 0
    t0 = time.perf_counter()
    try:
        prof.enable()
        while time.perf_counter() - t0 < seconds:
            batch = sampler.sample()
            for frag in batch.fragments:
                payloads[frag.role].append(encode(*frag.to_arrays()))
            steps += batch.steps
            frags += len(batch.fragments)
        prof.disable()
    finally:
        sampler.close()
    wall = time.perf_counter() - t0
    return pstats.Stats(prof), {"steps": steps, "fragments": frags, "payloads": dict(payloads), "wall_s": wall}


def profile_learner(cfg: Any, payloads: dict[str, list[bytes]], seconds: float) -> tuple[pstats.Stats, dict[str, Any]]:
    """cProfile of the learners' work for ``seconds``: per role in turn, decode + validate a batch of
    encoded fragments, one PPO update, encode the new weights. Returns the stats and {updates, wall_s}."""
    import torch

    from csaot_dist.ppo import PPOLearner
    from csaot_dist.runtime import messages as msg
    from csaot_dist.transport.codec import decode

    torch.set_num_threads(cfg.runtime.torch_threads)
    n = cfg.ppo.batch_fragments
    roles = [r for r in payloads if len(payloads[r]) >= 1]
    if not roles:
        raise RuntimeError("the worker produced no fragments to learn from; raise --seconds")
    learners = {r: PPOLearner(r, cfg, seed=cfg.runtime.seed + i) for i, r in enumerate(roles)}
    cursor = {r: 0 for r in roles}

    def batch_for(role: str) -> list[bytes]:
        pool = payloads[role]
        out = [pool[(cursor[role] + k) % len(pool)] for k in range(n)]
        cursor[role] = (cursor[role] + n) % len(pool)
        return out

    def one_update(role: str) -> None:
        lrn = learners[role]
        frags = [
            msg.parse_fragment(decode(p, max_bytes=cfg.transport.max_payload_bytes, kind="fragment"))
            for p in batch_for(role)
        ]
        lrn.update(frags)
        msg.encode_weights(role, lrn.version, lrn.epsilon, lrn.weights())

    for r in roles:  # first update of each role (allocator warm-up, lazy inits) out of the profile
        one_update(r)
    prof = cProfile.Profile()
    updates, i = 0, 0
    t0 = time.perf_counter()
    prof.enable()
    while time.perf_counter() - t0 < seconds:
        one_update(roles[i % len(roles)])
        updates += 1
        i += 1
    prof.disable()
    return pstats.Stats(prof), {"updates": updates, "wall_s": time.perf_counter() - t0, "roles": roles}


# ---------------------------------------------------------------------------------------- output
def _short(func: Func) -> str:
    filename, line, name = func
    if filename == "~":
        return name
    path = norm_path(filename)
    for marker in ("/site-packages/", "/csaot_dist/", "/lib/python"):
        if marker in path:
            tail = path.rsplit(marker, 1)[1]
            path = ("csaot_dist/" + tail) if marker == "/csaot_dist/" else tail
            break
    return f"{path}:{line}({name})"


def top_table(st: pstats.Stats, key: str, n: int = 15) -> str:
    """Markdown table of the top ``n`` functions by ``key`` ('cumulative' or 'tottime')."""
    raw = st.stats  # type: ignore[attr-defined]
    idx = 3 if key == "cumulative" else 2
    total = sum(v[2] for v in raw.values()) or 1.0
    rows = sorted(raw.items(), key=lambda kv: kv[1][idx], reverse=True)[:n]
    dist = bucket_shares_of(raw)
    lines = [
        f"| function | calls | tottime s | cumtime s | % of profile ({'cum' if idx == 3 else 'own'}) | bucket |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for func, (cc, nc, tt, ct, _) in rows:
        calls = f"{nc}" if nc == cc else f"{nc}/{cc}"
        d = dist(func)
        bucket = max(d, key=d.get)
        lines.append(
            f"| `{_short(func)[:90]}` | {calls} | {tt:.3f} | {ct:.3f} | {100 * (ct if idx == 3 else tt) / total:.1f} | {bucket} |"
        )
    return "\n".join(lines)


def bucket_table(times: dict[str, float]) -> str:
    pct = shares(times)
    lines = ["| bucket | seconds | share |", "| --- | --- | --- |"]
    for b in sorted(times, key=lambda k: -times[k]):
        lines.append(f"| {b} | {times[b]:.2f} | {pct[b]:.1f} % |")
    lines.append(f"| total | {sum(times.values()):.2f} | 100 % |")
    return "\n".join(lines)


def report(title: str, st: pstats.Stats, summary: str, n: int) -> dict[str, float]:
    times = bucket_times(st.stats)  # type: ignore[attr-defined]
    print(f"\n## {title}\n\n{summary}\n\n### time by bucket\n\n{bucket_table(times)}")
    print(f"\n### top {n} by cumulative time\n\n{top_table(st, 'cumulative', n)}")
    print(f"\n### top {n} by own time (tottime)\n\n{top_table(st, 'tottime', n)}")
    return times


# ----------------------------------------------------------------------------------------- py-spy
def run_py_spy(config: str, method: str, overrides: list[str], seconds: float, out: Path) -> str:
    """Record a flame graph of a Ray training run; returns a line saying what happened (never raises)."""
    exe = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(exe).is_file():
        return "py-spy: not installed (pip install py-spy, or pip install -e .[bench]); no flame graph"
    tmp = tempfile.mkdtemp(prefix="csaot-pyspy-")
    from csaot_dist.evaluate.generalize import method_overrides

    sets = [
        *method_overrides(method),
        "runtime.budget.env_steps=100000000",
        f"runtime.budget.wall_time_s={seconds}",
        f"tracking.uri=sqlite:///{tmp}/mlflow.db",
        "tracking.experiment=profile",
        f"runtime.checkpoint_dir={tmp}/ckpt",
        "tracking.log_checkpoints=false",
        *overrides,
    ]
    train = [sys.executable, "-m", "csaot_dist.cli", "train", "--config", config, "--no-progress"]
    for s in sets:
        train += ["--set", s]
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [exe, "record", "--subprocesses", "--rate", "50", "--format", "flamegraph", "-o", str(out), "--", *train]
    print(
        f"\npy-spy: recording a {seconds:.0f} s Ray training run: {' '.join(cmd[:8])} ... -- csaot train ...",
        flush=True,
    )
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 240)
    except subprocess.TimeoutExpired:
        return f"py-spy: the recorded run did not finish within {seconds + 240:.0f} s; no flame graph"
    except OSError as e:
        return f"py-spy: could not start ({e}); no flame graph"
    text = proc.stdout + proc.stderr
    if proc.returncode != 0 or not out.is_file():
        hint = ""
        if any(w in text.lower() for w in ("permission", "ptrace", "operation not permitted", "sys_ptrace")):
            hint = (
                " — py-spy needs ptrace: run as root, give the container CAP_SYS_PTRACE, or set "
                "kernel.yama.ptrace_scope to 0 or 1"
            )
        tail = " | ".join(line for line in text.strip().splitlines()[-4:])
        return f"py-spy: failed (exit {proc.returncode}){hint}; last output: {tail[-600:]}"
    return f"py-spy: flame graph of the Ray run written to {out} ({out.stat().st_size // 1024} KiB)"


# ------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench profile", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", default=str(smoke_config()), help="experiment YAML (default: the smoke config)")
    ap.add_argument("--method", choices=["csaot", "single"], default="csaot")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override key=value")
    ap.add_argument("--seconds", type=float, default=20.0, help="profiled seconds per part (worker, then learner)")
    ap.add_argument("--top", type=int, default=15, help="rows of the top-N tables")
    ap.add_argument("--save", type=Path, default=None, help="also write worker.prof / learner.prof here (snakeviz)")
    ap.add_argument("--py-spy", dest="py_spy", action="store_true", help="also record a flame graph of a Ray run")
    ap.add_argument("--py-spy-out", type=Path, default=Path("docs/figures/profile_flame.svg"))
    ap.add_argument(
        "--py-spy-seconds",
        type=float,
        default=60.0,
        help="wall-time budget of the recorded run, Ray and actor start-up included (~15-30 s)",
    )
    args = ap.parse_args(argv)

    cfg = load_cfg(args.config, args.method, args.overrides)
    print(
        f"# Profile: {args.method} on {cfg.env.map}, frame {cfg.env.frame_size[0]}x{cfg.env.frame_size[1]}, "
        f"fragment {cfg.runtime.fragment_length} steps, batch {cfg.ppo.batch_fragments} fragments x "
        f"{cfg.ppo.epochs} epochs x {cfg.ppo.minibatches} minibatches, torch threads {cfg.runtime.torch_threads}, "
        f"{os.cpu_count()} cores, {args.seconds:.0f} s per part (cProfile on)"
    )

    wst, winfo = profile_worker(cfg, args.seconds)
    wtimes = report(
        "Rollout worker (Sampler: env + inference + fragment encoding)",
        wst,
        f"{winfo['steps']} env steps, {winfo['fragments']} fragments in {winfo['wall_s']:.1f} s: "
        f"{winfo['steps'] / winfo['wall_s']:.1f} env steps/s under the profiler",
        args.top,
    )
    lst, linfo = profile_learner(cfg, winfo["payloads"], args.seconds)
    ltimes = report(
        "Learner (decode + PPOLearner.update + weights encoding)",
        lst,
        f"{linfo['updates']} updates over roles {', '.join(linfo['roles'])} in {linfo['wall_s']:.1f} s: "
        f"{linfo['wall_s'] / max(1, linfo['updates']):.3f} s per update "
        f"({cfg.ppo.batch_fragments * cfg.runtime.fragment_length} steps each) under the profiler",
        args.top,
    )
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
        wst.dump_stats(str(args.save / "worker.prof"))
        lst.dump_stats(str(args.save / "learner.prof"))
        print(f"\nraw profiles: {args.save / 'worker.prof'}, {args.save / 'learner.prof'} (e.g. snakeviz, pstats)")
    wp, lp = shares(wtimes), shares(ltimes)
    print("\n## Summary\n\n| bucket | worker | learner |\n| --- | --- | --- |")
    for b in BUCKETS:
        print(f"| {b} | {wp[b]:.1f} % | {lp[b]:.1f} % |")
    if args.py_spy:
        print("\n" + run_py_spy(args.config, args.method, args.overrides, args.py_spy_seconds, args.py_spy_out))


if __name__ == "__main__":
    main()
