"""The throughput bench's reference trainers (csaot_dist/bench/references: cleanrl.py, rllib.py)."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from csaot_dist.bench.references import common as ref_common
from csaot_dist.bench.references import rllib as ref_rllib
from csaot_dist.bench.references.cleanrl import cleanrl_ppo, gae
from csaot_dist.bench.references.common import FrameOnly, make_env
from csaot_dist.ppo.gae import gae as our_gae


def test_frame_only_wrapper_on_a_real_env():
    env = make_env("SingleTurn", (48, 40))
    try:
        space = env.observation_space
        assert space.shape == (48, 40, 3) and space.dtype == np.float32
        assert float(space.low.min()) == 0.0 and float(space.high.max()) == 1.0
        assert env.action_space == env.unwrapped.action_space
        obs, _ = env.reset(seed=0)
        frames = [obs]
        for _ in range(3):
            obs, *_ = env.step(np.zeros(2, np.float32))
            frames.append(obs)
        for f in frames:
            assert f.dtype == np.float32 and f.shape == (48, 40, 3)
            assert space.contains(f)
            assert 0.0 <= f.min() and f.max() <= 1.0
            np.testing.assert_allclose(f * 255, np.round(f * 255), atol=1e-3)  # a uint8 frame / 255
        assert max(float(f.max()) for f in frames) > 0.05  # the camera sees something, not a black frame
    finally:
        env.close()


def test_frame_only_maps_the_frame_entry():
    frame = np.arange(12, dtype=np.uint8).reshape(2, 2, 3) * 20
    out = FrameOnly.observation(None, {"frame": frame, "speed": np.ones(1, np.float32)})
    np.testing.assert_allclose(out, frame.astype(np.float32) / 255, rtol=1e-6)


def test_cleanrl_gae_by_hand_with_an_episode_end_in_the_middle():
    # CleanRL's convention: dones[t] = 1 when observation t starts a new episode. Here step 1 ends an
    # episode (dones[2] = 1), so step 1 is not bootstrapped and step 0's advantage runs into step 1's.
    rewards = np.array([1.0, 2.0, 3.0], np.float32)
    values = np.array([0.5, 0.4, 0.3], np.float32)
    dones = np.array([0.0, 0.0, 1.0], np.float32)
    adv, ret = gae(rewards, values, dones, next_value=np.float32(0.2), next_done=np.float32(0.0), gamma=0.9, lam=0.8)
    # t=2: 3 + 0.9*0.2 - 0.3 = 2.88; t=1: 2 - 0.4 = 1.6 (episode end); t=0: 1 + 0.9*0.4 - 0.5 + 0.9*0.8*1.6
    np.testing.assert_allclose(adv, [2.012, 1.6, 2.88], rtol=1e-5)
    np.testing.assert_allclose(ret, [2.512, 2.0, 3.18], rtol=1e-5)
    # The rollout's last step ending an episode: no bootstrap from next_value.
    adv2, _ = gae(rewards, values, dones, next_value=np.float32(100.0), next_done=np.float32(1.0), gamma=0.9, lam=0.8)
    assert adv2[2] == pytest.approx(3 - 0.3)


def test_cleanrl_gae_agrees_with_ours_per_env():
    rng = np.random.default_rng(0)
    T, N = 9, 3
    r, v = rng.normal(size=(T, N)).astype(np.float32), rng.normal(size=(T, N)).astype(np.float32)
    starts = (rng.random((T, N)) < 0.3).astype(np.float32)  # CleanRL: obs t starts an episode
    next_done, next_value = (rng.random(N) < 0.5).astype(np.float32), rng.normal(size=N).astype(np.float32)
    adv, ret = gae(r, v, starts, next_value, next_done, 0.97, 0.9)
    for i in range(N):
        ended = np.append(starts[1:, i], next_done[i])  # ours: done[t] = step t ended an episode
        a, rt = our_gae(r[:, i], v[:, i], ended, float(next_value[i]), 0.97, 0.9)
        np.testing.assert_allclose(adv[:, i], a, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ret[:, i], rt, rtol=1e-5, atol=1e-6)


def test_cleanrl_ppo_short_run_measures_a_rate():
    res = cleanrl_ppo(1, "SingleTurn", (64, 64), seconds=4.0, warmup=1.0)
    assert math.isfinite(res["steps_per_s"]) and res["steps_per_s"] > 0
    assert res["iterations"] >= 1


@pytest.mark.slow
def test_rllib_ppo_smoke(ray_session):

    why = ref_rllib.available()  # RLlib is the optional `bench` extra
    if why:
        pytest.skip(why)
    res = ref_rllib.rllib_ppo(1, "SingleTurn", (64, 64), seconds=3.0, warmup=1.0, init_ray=False)
    assert math.isfinite(res["steps_per_s"]) and res["steps_per_s"] > 0
    assert res["iterations"] >= 3


@pytest.mark.slow
def test_rllib_multi_agent_ppo_smoke(ray_session):
    """Four policies, one per role, on the PettingZoo face: the equal-work reference of `csaot bench train`."""
    why = ref_rllib.available()
    if why:
        pytest.skip(why)
    env = ref_common.rllib_multi_agent_env_creator({"map": "SingleTurn", "frame": [48, 48]})
    try:
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"detection", "movement", "obstacle", "navigation"} and obs["navigation"].shape == (
            48,
            48,
            3,
        )
        assert env.action_spaces["detection"].shape == (4,) and env.action_spaces["obstacle"].shape == (1,)
        _, rewards, term, trunc, _ = env.step({a: env.action_spaces[a].sample() for a in env.agents})
        assert set(rewards) == set(obs) and "__all__" in term and "__all__" in trunc
    finally:
        env.close()
    res = ref_rllib.rllib_ppo(
        1, "SingleTurn", (64, 64), seconds=3.0, warmup=1.0, init_ray=False, multi_agent=True, min_steady=2
    )
    assert math.isfinite(res["steps_per_s"]) and res["steps_per_s"] > 0
    assert res["iterations"] >= 3


def test_bench_skips_the_rllib_row_when_rllib_is_not_importable(monkeypatch, capsys):
    from csaot_dist.bench import train

    monkeypatch.setitem(sys.modules, "ray.rllib", None)  # import ray.rllib now raises ImportError
    assert train.reference("rllib", 1, "SingleTurn", (64, 64), 1.0, 1.0) is None
    assert "skipping the RLlib reference: RLlib is not importable" in capsys.readouterr().out
