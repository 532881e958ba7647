"""The sampling room: batched inference over several envs per worker, and fragments that replay exactly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from csaot_dist.agents import build_policy
from csaot_dist.config import config_from_dict, load_config
from csaot_dist.env.spaces import ROLES, observation_space
from csaot_dist.runtime.sampler import Sampler

SMOKE = Path(__file__).resolve().parent.parent / "configs" / "smoke.yaml"


def test_act_batch_rows_equal_single_acts() -> None:
    cfg = config_from_dict({"env": {"frame_size": [40, 48]},
                            "agents": {"encoder": {"feature_dim": 32}, "mlp_hidden": 32, "lstm_hidden": 24,
                                       "mop": {"hidden": 16}}})
    policy = build_policy(cfg.agents, cfg.env, seed=2)
    space = observation_space((40, 48), cfg.env.max_speed)
    space.seed(3)
    obs = [space.sample() for _ in range(3)]
    # Row 1 starts an episode (its given state must be ignored), rows 0 and 2 carry different states.
    warm = policy.act(obs[2], None, True, deterministic=True).state
    states = [policy.initial_state(), warm, warm]
    starts = [False, True, False]
    batch = policy.act_batch(obs, states, starts, deterministic=True)
    for i in range(3):
        one = policy.act(obs[i], states[i], starts[i], deterministic=True)
        for r in ROLES:
            np.testing.assert_allclose(batch[i].actions[r], one.actions[r], atol=1e-5)
            np.testing.assert_allclose(batch[i].value[r], one.value[r], atol=1e-5)
            np.testing.assert_allclose(batch[i].state[r][0], one.state[r][0], atol=1e-5)
            np.testing.assert_array_equal(batch[i].state_in[r][0], one.state_in[r][0])
    assert not np.allclose(batch[0].actions["navigation"], batch[2].actions["navigation"])
    with pytest.raises(ValueError, match="previous state"):
        policy.act_batch(obs[:1], [None], [False])
    with pytest.raises(ValueError, match="equally many"):
        policy.act_batch(obs[:2], [None], [True])


def test_several_envs_per_worker_give_fragments_that_replay_exactly() -> None:
    cfg = load_config(SMOKE, ["runtime.envs_per_worker=3", "runtime.fragment_length=12", "env.frame_size=[40, 48]"])
    sampler = Sampler(cfg, "w0-test", seed=5)
    try:
        first = sampler.sample()
        second = sampler.sample()
    finally:
        sampler.close()
    T = 12
    for batch in (first, second):
        assert batch.steps == 3 * T and len(batch.fragments) == 3 * len(ROLES)
        for f in batch.fragments:
            f.validate()
            assert len(f.reward) == T
    # Each role's fragments carry consecutive sequence numbers, three per sample() call.
    for r in ROLES:
        seqs = [f.seq for b in (first, second) for f in b.fragments if f.role == r]
        assert seqs == list(range(6))
    # The three envs' fragments differ (own seeds), and a fragment of the second call replays from its
    # stored h0/c0 to the log-probs and values that the batched rollout recorded (ε = 0 here).
    nav = [f for f in second.fragments if f.role == "navigation"]
    assert not np.array_equal(nav[0].frame, nav[1].frame)
    for f in second.fragments:
        agent = sampler.policy.agents[f.role]
        t = lambda a, dtype=torch.float32: torch.as_tensor(a, dtype=dtype).unsqueeze(0)  # noqa: E731
        with torch.no_grad():
            ev = agent.evaluate(t(f.frame, torch.uint8), t(f.vec), t(f.extra), t(f.action), t(f.start, torch.bool),
                                t(f.h0), t(f.c0))
        np.testing.assert_allclose(ev.logprob[0].numpy(), f.logprob, atol=2e-4)
        np.testing.assert_allclose(ev.value[0].numpy(), f.value, atol=2e-4)
