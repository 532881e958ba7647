"""One evaluation episode and one map's task: the deterministic policy on seeded test episodes.

Reproducible: episode ``i`` of every map resets its env with a seed derived from (seed, i) in the
evaluation seed space (``episode_seed``: never a training seed), and the policy acts deterministically
(each Beta's mean, no ε), so the same seed gives the same numbers. ``evaluate.py`` runs these per map
as Ray tasks and logs them; ``record.py`` films one.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from csaot_dist.config import Config, config_from_dict
from csaot_dist.env.maps import MapSpec
from csaot_dist.env.rewards import iou
from csaot_dist.env.truth import privileged_vector
from csaot_dist.evaluate.tables import EpisodeResult
from csaot_dist.runtime.method_env import MethodEnv

Weights = dict[str, dict[str, torch.Tensor]]  # role -> state tensors
TASK_CPUS = 0.5  # one env + batch-1 inference is single-threaded; two map tasks share a core


class EvalError(RuntimeError):
    """An evaluation that cannot run: unknown run, missing checkpoint, unknown map."""


# Evaluation episodes draw their reset seeds from their own space, disjoint from training's: training
# resets use small integers (runtime/sampler.py: slot seed + 7919 * resets, slot seeds runtime.seed +
# 1000 * (worker + 1) + 104729 * slot, all far below 2**40), evaluation seeds are 62 bits of
# SeedSequence([EVAL_SALT, seed, index]) with bit 62 set, so every one is >= 2**62 and none can be a
# training seed (tests/test_evaluate.py checks the first 10k training resets of seeds 0..9).
EVAL_SALT = 0x65E7A1  # "eval"; fixed: changing it changes every evaluation's episodes
EVAL_SEED_BASE = 1 << 62


def episode_seed(seed: int, index: int) -> int:
    """Env reset seed of evaluation episode ``index``: distinct for every (seed, index), the same on
    every map, and never a training reset seed (see ``EVAL_SALT``)."""
    low = int(np.random.SeedSequence([EVAL_SALT, seed, index]).generate_state(1, np.uint64)[0])
    return EVAL_SEED_BASE | (low & (EVAL_SEED_BASE - 1))


# Validation episodes (``csaot tune``'s, and ``csaot eval --validation``) have a third space: bit 61 set and
# bit 62 clear, so that a setting is chosen on episodes no reported number comes from.
VAL_SALT = 0x7A11D  # "valid"; fixed: changing it changes every validation episode
VAL_SEED_BASE = 1 << 61


def validation_seed(seed: int, index: int) -> int:
    """Env reset seed of validation episode ``index``: in [2**61, 2**62), so never a training reset seed
    (< 2**40) nor a test episode's (``episode_seed``, >= 2**62)."""
    low = int(np.random.SeedSequence([VAL_SALT, seed, index]).generate_state(1, np.uint64)[0])
    return VAL_SEED_BASE | (low & (VAL_SEED_BASE - 1))


SPLITS = {"test": episode_seed, "validation": validation_seed}  # csaot eval --validation


# ------------------------------------------------------------------------------------ one episode
@dataclass(frozen=True)
class StepView:
    """What the agents saw and chose at one decision step, before the env takes it (for recordings)."""

    t: int
    obs: dict[str, np.ndarray]
    info: dict[str, Any]  # ground truth of ``obs``'s frame
    actions: dict[str, np.ndarray]
    cumulative_reward: float  # up to, not including, this step


def run_episode(
    policy: Any, env: MethodEnv, seed: int, observer: Callable[[StepView], None] | None = None
) -> EpisodeResult:
    """One deterministic episode; ``observer`` sees each step after the agents chose and before the env
    steps, so ``env.render()`` inside it shows the same moment as the camera frame."""
    from csaot_dist.evaluate.baselines import accepts_info

    obs, info = env.reset(seed)
    state, start = None, True
    length, cr, collision, collided_with = 0, 0.0, False, ""
    ious: list[float] = []
    with_info = accepts_info(policy)  # baselines read the ground truth; a trained Policy never does
    with_privileged = getattr(policy, "reads_privileged", False)  # agents.mover_input, a diagnostic
    while True:
        kwargs: dict[str, Any] = {"info": info} if with_info else {}
        if with_privileged:
            kwargs["privileged"] = privileged_vector(info, env.lidar_range, env.spec.max_episode_length)
        out = policy.act(obs, state, start=start, deterministic=True, **kwargs)
        # The detection action is a box for THIS frame, so it is scored against this frame's truth,
        # with the IoU of the detection reward (an inverted box scores 0).
        if "detection" in out.actions and bool(info["target_visible"]):
            ious.append(iou(out.actions["detection"], info["target_bbox"]))
        if observer is not None:
            observer(StepView(length, obs, info, out.actions, cr))
        next_obs, rewards, term, trunc, next_info = env.step(out.actions)
        length += 1
        cr += rewards["navigation"]  # the global reward
        if next_info["collision"]:
            collision, collided_with = True, next_info["collided_with"]
        if term or trunc:
            break
        assert next_obs is not None  # MethodEnv returns no observation only once the episode has ended
        obs, info, state, start = next_obs, next_info, out.state, False
    mean_iou = None
    if "detection" in policy.roles:
        mean_iou = float(np.mean(ious)) if ious else float("nan")
    return EpisodeResult(
        map=env.spec.name,
        seed=seed,
        length=length,
        cumulative_reward=cr,
        max_length=env.spec.max_episode_length,
        collision=collision,
        iou=mean_iou,
        collided_with=collided_with,
    )


def build_eval_policy(cfg: Config, weights: Weights) -> Any:
    from csaot_dist.agents import build_policy

    policy = build_policy(cfg.agents, cfg.env, seed=cfg.runtime.seed)
    missing = set(policy.roles) - set(weights)
    if missing:
        raise EvalError(f"no weights for role(s) {', '.join(sorted(missing))} (method {cfg.agents.method})")
    for role in policy.roles:
        policy.load_role_weights(role, weights[role])
    policy.eval()
    return policy


def map_episodes(
    cfg_data: dict[str, Any],
    weights: dict[str, dict[str, np.ndarray]],
    spec_data: dict[str, Any],
    seeds: Sequence[int],
    blind: bool = False,
) -> Iterator[EpisodeResult]:
    """The body of one map's Ray task: yields one ``EpisodeResult`` per seed (``blind``: all-zero frames)."""
    from csaot_dist.evaluate.baselines import BlindPolicy

    cfg = config_from_dict(cfg_data, "eval task")
    torch.set_num_threads(cfg.runtime.torch_threads)
    # Arrays from the object store are read-only; the policy gets its own copies.
    policy = build_eval_policy(
        cfg, {r: {k: torch.from_numpy(v.copy()) for k, v in t.items()} for r, t in weights.items()}
    )
    if blind:
        policy = BlindPolicy(policy)
    env = MethodEnv(cfg, MapSpec.model_validate(spec_data))
    try:
        for s in seeds:
            yield run_episode(policy, env, s)
    finally:
        env.close()
