"""One PPO update per role on a fixed batch of real fragments: the learner as it first was (the LSTM
replayed step by step, Adam with ``foreach``) against today's (the replay re-laid into one fused call, fused Adam),
side by side in one process.

    csaot bench learner --config configs/smoke.yaml --repeats 5

Fragments come from a seeded ``Sampler`` on the config (the env's own observations and episode
boundaries); both modes start every repeat from the same learner state, so their updates are the same
computation; the script also reports the largest difference of the updated parameters between modes.
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import numpy as np
import torch

from csaot_dist.bench.common import smoke_config


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench learner", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", type=Path, default=smoke_config(), help="experiment YAML (default: the smoke config)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=2, help="Sampler.sample() calls gathered into the batch")
    args = ap.parse_args(argv)

    from csaot_dist.agents.role_agent import RoleAgent
    from csaot_dist.config import load_config
    from csaot_dist.ppo import PPOLearner
    from csaot_dist.runtime.sampler import Sampler

    torch.set_num_threads(1)
    cfg = load_config(args.config, args.sets)
    sampler = Sampler(cfg, "bench-0", seed=11)
    try:
        frags = [f for _ in range(args.samples) for f in sampler.sample().fragments]
    finally:
        sampler.close()
    print(
        f"config {args.config.name} ({cfg.agents.method}), {len(frags)} fragments of {cfg.runtime.fragment_length} "
        f"steps, ppo {cfg.ppo.epochs} epochs x {cfg.ppo.minibatches} minibatches"
    )
    print(
        "| role | update, stepped LSTM + foreach Adam (ms) | update, fused LSTM + fused Adam (ms) | ratio | max parameter difference |"
    )
    print("|---|---:|---:|---:|---:|")
    for role in sorted({f.role for f in frags}):
        batch = [f for f in frags if f.role == role]
        base = PPOLearner(role, cfg, seed=0)
        times: dict[bool, list[float]] = {False: [], True: []}
        params: dict[bool, list[torch.Tensor]] = {}
        for _ in range(args.repeats):
            for fused in (False, True):
                learner = copy.deepcopy(base)
                RoleAgent.fused_replay = fused
                if not fused:  # the reference's optimizer: the same Adam, one foreach pass instead of the fused kernel
                    learner.optimizer = torch.optim.Adam(
                        learner._params, lr=cfg.ppo.learning_rate, eps=1e-5, foreach=True
                    )
                t0 = time.perf_counter()
                learner.update(batch)
                times[fused].append(time.perf_counter() - t0)
                params[fused] = [p.detach().clone() for p in learner.agent.parameters()]
        RoleAgent.fused_replay = True
        diff = max(float((a - b).abs().max()) for a, b in zip(params[False], params[True]))
        old, new = np.median(times[False]) * 1e3, np.median(times[True]) * 1e3
        print(f"| {role} | {old:.1f} | {new:.1f} | {new / old:.2f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
