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
    cfg = config_from_dict(
        {
            "env": {"frame_size": [40, 48]},
            "agents": {"encoder": {"feature_dim": 32}, "mlp_hidden": 32, "lstm_hidden": 24, "mop": {"hidden": 16}},
        }
    )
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
            ev = agent.evaluate(
                t(f.frame, torch.uint8), t(f.vec), t(f.extra), t(f.action), t(f.start, torch.bool), t(f.h0), t(f.c0)
            )
        np.testing.assert_allclose(ev.logprob[0].numpy(), f.logprob, atol=2e-4)
        np.testing.assert_allclose(ev.value[0].numpy(), f.value, atol=2e-4)


# ------------------------------------------------------------------------ the fused first layer
WEIGHTS = Path(__file__).resolve().parent.parent / "configs" / "weights"


def _fused_policy(seed: int = 2, **agents):
    """A small policy on a shipped frozen encoder: the pre-trained one for csaot-gt, the label-free one for csaot."""
    kind, path = (
        ("autoencoder", WEIGHTS / "autoencoder64.safetensors")
        if agents.get("method") == "csaot"
        else ("pretrained", WEIGHTS / "encoder64.safetensors")
    )
    base = {
        "encoder": {"kind": kind, "weights_path": str(path), "freeze": True, "feature_dim": 32},
        "mlp_hidden": 32,
        "lstm_hidden": 24,
        "mop": {"hidden": 16},
    }
    cfg = config_from_dict({"env": {"frame_size": [64, 64]}, "agents": {**base, **agents}})
    return cfg, build_policy(cfg.agents, cfg.env, seed=seed)


def _rollout(policy, obs, fuse: bool, priv=None):
    """Four batched steps of three envs (row 1 starting an episode at step 2), sampled from one seeded rng."""
    policy.fuse_first_layer = fuse
    rng = np.random.default_rng(0)
    states, starts, outs = [None] * 3, [True] * 3, []
    for t in range(4):
        out = policy.act_batch(obs, states, starts, rng=rng, privileged=priv)
        outs.append(out)
        states, starts = [o.state for o in out], [False, t == 1, False]
    return outs


def _assert_same_steps(a, b) -> None:
    for step_a, step_b in zip(a, b, strict=True):
        for x, y in zip(step_a, step_b, strict=True):
            for r in ROLES:
                np.testing.assert_allclose(x.actions[r], y.actions[r], atol=1e-5)
                np.testing.assert_allclose(x.logprob[r], y.logprob[r], atol=1e-4)
                np.testing.assert_allclose(x.value[r], y.value[r], atol=1e-5)
                np.testing.assert_allclose(x.state[r][0], y.state[r][0], atol=1e-5)
                np.testing.assert_allclose(x.state[r][1], y.state[r][1], atol=1e-5)


@pytest.mark.parametrize(
    "agents",
    [
        {"method": "csaot-gt", "first_layer": "supervised", "critic": {"separate": True, "privileged": True}},
        {"method": "csaot", "critic": {"separate": True}},  # PPO first layer: its critics are fused too
        {"method": "csaot", "critic": {"separate": False}},  # the paper's linear value head on the trunk
        {"method": "csaot-gt", "critic": {"separate": True, "privileged": True}},  # PPO first layer, privileged critics
    ],
    ids=["supervised-privileged", "ppo-separate-critic", "ppo-linear-value", "ppo-privileged-critic"],
)
def test_the_fused_first_layer_acts_as_the_roles_one_by_one(agents) -> None:
    """Policy.act_batch steps detection, movement and obstacle as one batched pass per layer (agents/fused.py)
    where their shapes allow; the actions, log-probs, values, states and chosen experts are the per-role pass's,
    and after new weights are loaded (the learners' broadcast) the fused pass uses them."""
    from csaot_dist.env.spaces import FIRST_LAYER
    from csaot_dist.env.truth import PRIVILEGED_DIM

    cfg, policy = _fused_policy(**agents)
    assert policy._first_layer_fusion()[0] == FIRST_LAYER
    space = observation_space((64, 64), cfg.env.max_speed)
    space.seed(3)
    obs = [space.sample() for _ in range(3)]
    priv = [np.random.default_rng(i).normal(size=PRIVILEGED_DIM).astype(np.float32) for i in range(3)]
    _assert_same_steps(_rollout(policy, obs, True, priv), _rollout(policy, obs, False, priv))
    _, other = _fused_policy(seed=9, **agents)
    before = _rollout(policy, obs, True, priv)
    for role in FIRST_LAYER:
        policy.load_role_weights(role, other.role_weights(role))
    after = _rollout(policy, obs, True, priv)
    assert not np.allclose(before[0][0].actions["detection"], after[0][0].actions["detection"])
    _assert_same_steps(after, _rollout(policy, obs, False, priv))


def test_agents_of_other_shapes_are_not_fused() -> None:
    # A noisy gate (its noise belongs to training), and an encoder each role trains itself (nothing shared).
    assert _fused_policy(method="csaot-gt", mop={"hidden": 16, "gate": "noisy"})[1]._first_layer_fusion() == ((), None)
    cfg = config_from_dict({"env": {"frame_size": [40, 48]}, "agents": {"encoder": {"feature_dim": 32}}})
    assert build_policy(cfg.agents, cfg.env, seed=2)._first_layer_fusion() == ((), None)
