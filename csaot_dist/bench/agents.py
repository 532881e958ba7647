"""Per-step inference cost of a worker's role agents at batch size 1 on one CPU core.

Times ``Policy.act`` (everything a worker pays per env step: the four agents' forward passes,
sampling, log-probs) for three policy heads: MoP with the sparse path (only the K chosen experts
run; the default at batch size 1), MoP forced onto the dense path (all n experts), and a plain MLP
head (``use_mop=False``). Also reports the frame encoders' share, and ``Policy.act_batch`` per env
step for a worker with B envs (``runtime.envs_per_worker``: one forward pass for all of them).
With ``--config`` (a training YAML, e.g. ``configs/recommended/Complex.yaml``) it also times that
config's ``act_batch`` with the first layer's agents fused into one batched pass per layer
(``agents/fused.py``, the default where their shapes allow) against one pass per role, the two
alternating in one process, in CPU time (so a busy machine shifts both alike). Prints Markdown tables.

    csaot bench agents [--steps 300] [--repeats 5] [--frame 84 84] [--batches 1 2 4 8] [--config YAML]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from typing import cast

import numpy as np
import torch

from csaot_dist.agents import Policy, RoleAgent, build_policy
from csaot_dist.config import config_from_dict
from csaot_dist.env.spaces import observation_space


def time_per_call(fn, steps: int, repeats: int) -> tuple[float, float]:
    """(median, min) milliseconds per call over ``repeats`` runs of ``steps`` calls, after a warm-up."""
    for _ in range(30):
        fn()
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(steps):
            fn()
        runs.append((time.perf_counter() - t) / steps * 1e3)
    return statistics.median(runs), min(runs)


def make_policy(frame: tuple[int, int], use_mop: bool, dense: bool) -> Policy:
    cfg = config_from_dict({"env": {"frame_size": list(frame)}, "agents": {"use_mop": use_mop}})
    policy = build_policy(cfg.agents, cfg.env)
    if dense:
        for agent in policy.agents.values():
            agent.mop.forward = functools.partial(agent.mop.forward, dense=True)  # type: ignore[union-attr,method-assign]
    return policy


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench agents", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frame", type=int, nargs=2, default=(84, 84), metavar=("H", "W"))
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 2, 4, 8], help="envs per worker to time")
    ap.add_argument("--config", help="also time this training config's act_batch, fused first layer against per role")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    frame = tuple(args.frame)
    space = observation_space(frame)
    space.seed(0)
    obs = space.sample()
    rng = np.random.default_rng(0)

    print(
        f"torch {torch.__version__}, 1 thread, frame {frame[0]}x{frame[1]}, batch size 1, "
        f"{args.repeats} runs x {args.steps} steps\n"
    )
    print("| policy head (4 role agents) | act ms/step, median | min |")
    print("|---|---|---|")
    for name, use_mop, dense in (
        ("MoP, sparse (default)", True, False),
        ("MoP, dense", True, True),
        ("plain MLP (use_mop=False)", False, False),
    ):
        policy = make_policy(frame, use_mop, dense)
        state = policy.act(obs, None, True, rng=rng).state
        med, best = time_per_call(
            lambda: policy.act(obs, state, False, epsilon={"navigation": 0.5}, rng=rng), args.steps, args.repeats
        )
        print(f"| {name} | {med:.2f} | {best:.2f} |")

    policy = make_policy(frame, True, False)
    frames = torch.from_numpy(obs["frame"]).unsqueeze(0)
    with torch.inference_mode():
        med, best = time_per_call(
            lambda: [cast(RoleAgent, a).encoder(frames) for a in policy.agents.values()], args.steps, args.repeats
        )
    print(f"| of which the four CNN encoders | {med:.2f} | {best:.2f} |")

    print(
        "\n| envs per worker (one act_batch per step) | ms per call, median | ms per env step | speed-up per env step |"
    )
    print("|---|---|---|---|")
    base = None
    for b in args.batches:
        many = [space.sample() for _ in range(b)]
        states = [o.state for o in policy.act_batch(many, [None] * b, [True] * b, rng=rng)]
        med, _ = time_per_call(
            lambda: policy.act_batch(many, states, [False] * b, epsilon={"navigation": 0.5}, rng=rng),
            max(args.steps // b, 20),
            args.repeats,
        )
        base = base or med
        print(f"| {b} | {med:.2f} | {med / b:.2f} | {base / (med / b):.1f} x |")
    if args.config:
        fused_against_per_role(args.config, args.batches, args.steps, args.repeats)


def fused_against_per_role(config: str, batches: list[int], steps: int, repeats: int) -> None:
    """The config's ``act_batch`` with ``Policy.fuse_first_layer`` on and off, alternating, in CPU ms."""
    from csaot_dist.config import load_config

    cfg = load_config(config)
    policy = build_policy(cfg.agents, cfg.env)
    fused = policy._first_layer_fusion()[0]
    space = observation_space(
        cast(tuple[int, int], tuple(cfg.env.frame_size)),
        cfg.env.max_speed,
        lidar_rays=cfg.env.lidar_rays if cfg.env.lidar_observation else None,
    )
    space.seed(1)
    rng = np.random.default_rng(1)
    print(
        f"\n{config}: first-layer roles fused: {', '.join(fused) or 'none (shapes differ)'}; CPU ms per env step, "
        f"{repeats} alternating repeats of {steps} env steps"
    )
    print("| envs per worker | one pass per role | fused first layer | ratio |")
    print("|---:|---:|---:|---:|")
    for b in batches:
        many = [space.sample() for _ in range(b)]
        states = [o.state for o in policy.act_batch(many, [None] * b, [True] * b, rng=rng)]
        cpu = {True: 0.0, False: 0.0}
        calls = max(steps // b, 20)
        for rep in range(repeats):
            for fuse in (False, True) if rep % 2 == 0 else (True, False):
                policy.fuse_first_layer = fuse
                for _ in range(10):  # warm-up
                    policy.act_batch(many, states, [False] * b, rng=rng)
                t = time.process_time()
                for _ in range(calls):
                    policy.act_batch(many, states, [False] * b, rng=rng)
                cpu[fuse] += time.process_time() - t
        per_step = {k: 1e3 * v / (repeats * calls * b) for k, v in cpu.items()}
        print(f"| {b} | {per_step[False]:.3f} | {per_step[True]:.3f} | {per_step[True] / per_step[False]:.2f} |")


if __name__ == "__main__":
    main()
