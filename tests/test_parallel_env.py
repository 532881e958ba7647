"""The PettingZoo face: API test, per-role rewards, logged actions, shared observation."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from csaot_dist.env import ROLES, parallel_env
from csaot_dist.env.maps import load_map
from csaot_dist.env.spaces import action_space


def test_parallel_api_test_passes():
    env = parallel_env(map="SingleTurn", frame_size=(32, 32))
    parallel_api_test(env, num_cycles=40)
    env.close()


def test_role_spaces_match_the_contract():
    env = parallel_env(map="SingleTurn", lidar_range=15.0)
    for role in ROLES:
        assert env.action_space(role) == action_space(role, 15.0)
        assert env.observation_space(role) is env.observation_space("navigation")
    env.close()


def test_task_rewards_score_the_frame_the_prediction_was_made_from():
    """A perfect prediction of the frame the first layer saw earns the full task reward, although
    the target has moved by the time the env has stepped (the reward must not score the next frame)."""
    env = parallel_env(map="SingleTurn", start_jitter=0.0)
    obs, infos = env.reset(seed=0)
    seen = infos["navigation"]
    seen_box, seen_dist = seen["target_bbox"].copy(), seen["obstacle_distance"]
    cx, cy = (seen_box[0] + seen_box[2]) / 2, (seen_box[1] + seen_box[3]) / 2
    actions = {
        "detection": seen_box,
        "movement": np.array([cx, cy], dtype=np.float32),
        "obstacle": np.array([seen_dist], dtype=np.float32),
        "navigation": np.array([0.3, 0.2], dtype=np.float32),
    }
    obs, rewards, terms, truncs, infos = env.step(actions)
    info = infos["detection"]
    assert all(infos[r] is info for r in ROLES) and all(obs[r] is obs["navigation"] for r in ROLES)
    lam = env.env.config.reward
    assert not np.allclose(info["target_bbox"], seen_box)  # the next frame differs ...
    assert rewards["detection"] == pytest.approx(lam.detect)  # ... but the seen one is what is scored
    assert rewards["movement"] == pytest.approx(0.0, abs=1e-6)
    assert rewards["obstacle"] == pytest.approx(0.0, abs=1e-5)
    assert np.array_equal(info["scored_truth"]["target_bbox"], seen_box)
    # Second step: scored against the frame the first step returned, with hand-computed values.
    prev = info
    pb = prev["target_bbox"]
    pcx, pcy = (pb[0] + pb[2]) / 2, (pb[1] + pb[3]) / 2
    actions2 = {**actions, "movement": np.array([0.5, 0.5], np.float32), "obstacle": np.array([25.0], np.float32)}
    _, rewards2, *_, infos2 = env.step(actions2)
    assert rewards2["movement"] == pytest.approx(-(abs(0.5 - pcx) + abs(0.5 - pcy)) * lam.movement, abs=1e-6)
    assert rewards2["obstacle"] == pytest.approx(-abs(20.0 - prev["obstacle_distance"]) * lam.obstacle, abs=1e-5)
    assert infos2["navigation"]["actions"]["obstacle"][0] == 20.0  # clipped to the LIDAR range
    assert rewards["navigation"] == pytest.approx(sum(info["reward_terms"].values()))
    assert np.array_equal(info["actions"]["detection"], seen_box)
    assert info["task_rewards"] == {r: rewards[r] for r in ("detection", "movement", "obstacle")}
    assert not any(terms.values()) and not any(truncs.values())
    env.close()


def test_not_visible_task_rewards_are_the_worst_bounded_values():
    spec = load_map("SingleTurn")
    spec = spec.model_copy(
        update={"tracker": spec.tracker.model_copy(update={"start": (-6.0, 0.0, np.pi), "speed": 0.0})}
    )
    env = parallel_env(map=spec, start_jitter=0.0)  # facing away from the target
    obs, infos = env.reset(seed=0)
    assert not infos["navigation"]["target_visible"]
    acts = {r: env.action_space(r).sample() for r in ROLES}
    _, rewards, *_ = env.step(acts)
    assert rewards["detection"] == 0.0 and rewards["movement"] == -2.0
    env.close()


def test_every_role_must_act_and_actions_are_checked():
    env = parallel_env(map="SingleTurn", frame_size=(16, 16))
    env.reset(seed=0)
    acts = {r: env.action_space(r).sample() for r in ROLES}
    with pytest.raises(KeyError, match="movement"):
        env.step({r: a for r, a in acts.items() if r != "movement"})
    with pytest.raises(ValueError, match="detection action must have shape"):
        env.step({**acts, "detection": np.zeros(3)})
    with pytest.raises(ValueError, match="obstacle action must be finite"):
        env.step({**acts, "obstacle": np.array([np.nan])})
    env.close()


def test_episode_end_removes_all_agents():
    env = parallel_env(map="SingleTurn", frame_size=(16, 16))
    env.reset(seed=0)
    acts = {r: env.action_space(r).sample() for r in ROLES}
    for _ in range(20):
        _, _, terms, truncs, _ = env.step(acts)
        if any(terms.values()) or any(truncs.values()):
            break
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(acts)
    env.close()
