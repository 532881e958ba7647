"""agents.mover_shaping: the pure potential and shaping term against hand-computed values, the config's
refusal in the paper-faithful methods, and the sampler shipping exactly γΦ(s') − Φ(s) on top of navigation's
env reward (the other roles' rewards, the actions and the reported episodes unchanged)."""

from __future__ import annotations

import numpy as np
import pytest

from csaot_dist.config import ConfigError, MoverShapingConfig, config_from_dict
from csaot_dist.env.truth import MOVER_STATE, REL_SCALE, nearest_mover
from csaot_dist.runtime.shaping import info_potential, mover_potential, shaping_term


def test_potential_by_hand() -> None:
    assert mover_potential(None, 10.0, 6.0) == 0.0  # no mover on the map
    assert mover_potential(0.0, 10.0, 6.0) == -10.0
    assert mover_potential(1.5, 10.0, 6.0) == pytest.approx(-7.5)  # -10 * (1 - 1.5/6)
    assert mover_potential(6.0, 10.0, 6.0) == 0.0
    assert mover_potential(9.0, 10.0, 6.0) == 0.0  # beyond reach: nothing, never a bonus


def test_shaping_term_by_hand() -> None:
    pot = MoverShapingConfig(coef=10.0, reach=6.0)
    # from 4.5 m (Φ = -2.5) to 3 m (Φ = -5): 0.99 * -5 + 2.5 = -2.45
    assert shaping_term(-2.5, -5.0, 0.99, pot) == pytest.approx(-2.45)
    assert shaping_term(-5.0, -2.5, 0.99, pot) == pytest.approx(2.525)  # moving away gives it back
    assert shaping_term(0.0, 0.0, 0.99, pot) == 0.0
    pen = MoverShapingConfig(coef=10.0, reach=6.0, potential=False)
    assert shaping_term(-2.5, -5.0, 0.99, pen) == -5.0  # the penalty of the state reached


def test_nearest_mover_and_its_potential_from_an_info_dict() -> None:
    info = {
        "tracker_pose": np.array([1.0, 2.0, 0.3]),
        "dynamic_obstacles_state": np.array([[10.0, 2.0, 0.0, 1.0], [1.0, 5.0, 1.0, 2.0]], np.float32),
    }
    row, dist = nearest_mover(info)
    np.testing.assert_array_equal(row, [1.0, 5.0, 1.0, 2.0])
    assert dist == pytest.approx(3.0)
    assert info_potential(info, MoverShapingConfig(coef=4.0, reach=6.0)) == pytest.approx(-2.0)
    assert nearest_mover({"tracker_pose": np.zeros(3), "dynamic_obstacles_state": np.zeros((0, 4))}) is None
    assert nearest_mover({"tracker_pose": np.zeros(3)}) is None


def test_mover_shaping_is_refused_in_the_paper_faithful_method() -> None:
    with pytest.raises(ConfigError, match=r"agents\.mover_shaping\.coef > 0 need method csaot-gt"):
        config_from_dict({"agents": {"method": "csaot", "mover_shaping": {"coef": 5.0}}})
    with pytest.raises(ConfigError, match=r"agents\.mover_shaping\.reach"):
        config_from_dict({"agents": {"method": "csaot-gt", "mover_shaping": {"coef": 5.0, "reach": 0}}})


def _config(coef: float):
    start = {"probability": 1.0, "max_fraction": 0.9, "gap": 6.0, "encounter": 1.0}  # a mover within a few steps
    return config_from_dict(
        {
            "env": {"frame_size": [36, 36], "map": "Complex", "route_start": start},
            "agents": {
                "method": "csaot-gt",
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
                "mover_shaping": {"coef": coef, "reach": 8.0},
            },
            "runtime": {"envs_per_worker": 2, "fragment_length": 24},
        }
    )


def _potential(privileged: np.ndarray, coef: float, reach: float) -> np.ndarray:
    """Φ per step from the fragment's privileged state (the nearest mover's position / REL_SCALE, presence)."""
    mover = privileged[:, MOVER_STATE]
    dist = REL_SCALE * np.hypot(mover[:, 0], mover[:, 1])
    return np.where(mover[:, 4] > 0, -coef * np.maximum(0.0, 1.0 - dist / reach), 0.0)


def test_the_sampler_adds_the_shaping_term_to_navigations_reward_only() -> None:
    from csaot_dist.runtime.sampler import Sampler

    plain, shaped = Sampler(_config(0.0), "w0", seed=5), Sampler(_config(10.0), "w0", seed=5)
    gamma = shaped.cfg.ppo.gamma
    checked = moved = 0
    episodes_plain, episodes_shaped = [], []
    for _ in range(6):
        a, b = plain.sample(), shaped.sample()
        episodes_plain += a.episodes
        episodes_shaped += b.episodes
        for fa, fb in zip(a.fragments, b.fragments, strict=True):
            np.testing.assert_array_equal(fa.action, fb.action)  # the term changes no action
            np.testing.assert_array_equal(fa.privileged, fb.privileged)
            if fa.role != "navigation":
                np.testing.assert_array_equal(fa.reward, fb.reward)
                continue
            phi = _potential(fb.privileged, 10.0, 8.0)
            # within an episode s' is the next row; the episode's last state is not in the fragment
            inner = ~fb.done[:-1]
            want = fa.reward[:-1] + gamma * phi[1:] - phi[:-1]
            np.testing.assert_allclose(fb.reward[:-1][inner], want[inner], atol=1e-4)
            checked += int(inner.sum())
            moved += int((np.abs(fb.reward - fa.reward) > 1e-3).sum())
    assert checked > 100 and moved > 10, "no step near a mover"
    assert episodes_plain, "no episode ended"
    # what is reported is the env's reward
    assert [e.cumulative_reward for e in episodes_plain] == [e.cumulative_reward for e in episodes_shaped]
    plain.close()
    shaped.close()
