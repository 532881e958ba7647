"""The learning regression test: a short seeded serial run of the shipped recommended SingleTurn
config must track clearly better than doing nothing. A budget in env steps, never a clock: the run is
deterministic (serial mode, one seed), so it passes or fails the same on a busy machine."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csaot_dist.config import load_config
from csaot_dist.env.maps import load_map
from csaot_dist.evaluate.baseline_runs import baseline_config
from csaot_dist.evaluate.baselines import make_baseline
from csaot_dist.evaluate.evaluate import build_eval_policy, episode_seed, load_weights, run_episode, with_randomization
from csaot_dist.runtime.driver import train
from csaot_dist.runtime.method_env import MethodEnv

REPO = Path(__file__).resolve().parent.parent
RECOMMENDED = REPO / "configs" / "recommended" / "SingleTurn.yaml"
BUDGET = 12_000  # env steps: about 90 s of serial training on a 2-core machine
EPISODES = 20
MARGIN = 3.0  # the bar: EL at least 3 steps above the zero-action policy's on the same episodes

pytestmark = pytest.mark.slow


def _mean_el(policy, env: MethodEnv, seeds: list[int]) -> float:
    return float(np.mean([run_episode(policy, env, s).length for s in seeds]))


def regression_run(uri: str, tmp_path: Path, overrides: list[str] = ()) -> tuple[float, float, str]:
    """(trained EL, zero-action EL, run id) of the short seeded run on the same test episodes."""
    cfg = load_config(
        RECOMMENDED,
        [
            *overrides,
            "runtime.mode=serial",
            f"runtime.budget.env_steps={BUDGET}",
            "runtime.budget.wall_time_s=null",
            f"runtime.checkpoint_dir={tmp_path / 'ckpt'}",
            f"tracking.uri={uri}",
            "runtime.seed=0",
            "tracking.experiment=learning-regression",
        ],
    )
    result = train(cfg, show_progress=False)
    assert result.status == "FINISHED" and result.env_steps >= BUDGET

    spec = load_map("SingleTurn")
    seeds = [episode_seed(0, i) for i in range(EPISODES)]  # the evaluation seed space, never trained on
    test_cfg = with_randomization(cfg, True)
    policy = build_eval_policy(
        test_cfg, load_weights(test_cfg, result.run_id, uri, {r: str(p) for r, p in result.checkpoints.items()})
    )
    env = MethodEnv(test_cfg, spec)
    base_cfg = with_randomization(baseline_config(cfg), True)
    base_env = MethodEnv(base_cfg, spec)
    try:
        trained = _mean_el(policy, env, seeds)
        zero = _mean_el(make_baseline("zero-action", spec), base_env, seeds)
    finally:
        env.close()
        base_env.close()
    return trained, zero, result.run_id


def test_short_seeded_run_tracks_better_than_zero_action(mlflow_store, tmp_path):
    from mlflow import MlflowClient

    trained, zero, run_id = regression_run(mlflow_store, tmp_path)
    tags = MlflowClient(mlflow_store).get_run(run_id).data.tags
    assert (tags["method"], tags["paper_faithful"]) == ("csaot-gt", "false")  # derived from the config
    print(f"learning regression: trained EL {trained:.2f}, zero-action EL {zero:.2f} on {EPISODES} episodes")
    assert trained >= zero + MARGIN, f"trained EL {trained:.2f} vs zero-action {zero:.2f} (+{MARGIN} needed)"
