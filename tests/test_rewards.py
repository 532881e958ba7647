"""The paper's reward functions against hand-computed values."""

import pytest

from csaot_dist.config import RewardConfig
from csaot_dist.env import rewards as R


def box_of_area(a: float, cx: float = 0.5, cy: float = 0.5) -> tuple[float, float, float, float]:
    """A square box of area ``a`` centred at (cx, cy)."""
    h = a**0.5 / 2
    return (cx - h, cy - h, cx + h, cy + h)


@pytest.mark.parametrize(
    ("area", "expected"), [(0.25, 1.0), (0.5, 0.0), (0.125, 0.5), (0.375, 0.5), (1.0, -2.0), (0.0, 0.0)]
)
def test_track_reward_peaks_at_a_quarter_of_the_frame(area, expected):
    assert R.track_reward(box_of_area(area), 1.0) == pytest.approx(expected)
    assert R.track_reward(box_of_area(area), 2.5) == pytest.approx(2.5 * expected)


def test_track_reward_not_visible_is_zero():
    assert R.track_reward(None, 1.0) == 0.0


def test_nav_reward_centre_corner_and_not_visible():
    assert R.nav_reward(box_of_area(0.04), 1.0) == pytest.approx(0.0)
    assert R.nav_reward((0.0, 0.0, 0.0, 0.0), 1.0) == pytest.approx(-1.0)  # centre in the corner
    assert R.nav_reward((0.5, 0.5, 1.0, 1.0), 2.0) == pytest.approx(-2.0 * 0.5)  # centre (0.75, 0.75)
    assert R.nav_reward(None, 1.5) == -1.5


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        ((0, 0, 1, 1), (0, 0, 1, 1), 1.0),
        ((0, 0, 0.5, 0.5), (0.5, 0.5, 1, 1), 0.0),
        ((0, 0, 0.5, 1), (0.25, 0, 0.75, 1), 1 / 3),  # overlap 0.25, union 0.75
        ((0, 0, 1, 1), (0.25, 0.25, 0.75, 0.75), 0.25),
        ((0.6, 0.6, 0.4, 0.4), (0, 0, 1, 1), 0.0),  # inverted prediction is empty
    ],
)
def test_iou(a, b, expected):
    assert R.iou(a, b) == pytest.approx(expected)


def test_behaviour_terms():
    assert R.move_reward(0.0, 0.0, 3.0, 0.05) == -3.0  # idling while stopped
    assert R.move_reward(0.0, -0.3, 3.0, 0.05) == -3.0  # braking while stopped
    assert R.move_reward(0.0, 0.2, 3.0, 0.05) == 0.0  # pulling away
    assert R.move_reward(2.0, -0.5, 3.0, 0.05) == 0.0  # braking while moving
    assert R.steer_reward(0.01, 0.1, 3.0, 0.05) == -3.0
    assert R.steer_reward(0.01, 0.0, 3.0, 0.05) == 0.0
    assert R.steer_reward(1.0, 0.4, 3.0, 0.05) == 0.0
    assert R.diff_reward(0.5, -0.5, 1.0) == pytest.approx(-1.0)
    assert R.diff_reward(0.2, 0.2, 1.0) == 0.0
    assert R.lost_reward(False, -20.0) == -20.0 and R.lost_reward(True, -20.0) == 0.0


def test_task_rewards():
    true = (0.25, 0.25, 0.75, 0.75)
    assert R.detection_reward(true, true, 2.0) == pytest.approx(2.0)
    assert R.detection_reward(true, None, 2.0) == 0.0
    assert R.movement_reward((0.5, 0.5), true, 1.0) == pytest.approx(0.0)
    assert R.movement_reward((0.0, 1.0), true, 1.0) == pytest.approx(-1.0)
    assert R.movement_reward((0.5, 0.5), None, 1.5) == -3.0  # worst Manhattan in the unit square, ×λ
    assert R.obstacle_reward(3.0, 5.0, 0.5) == pytest.approx(-1.0)
    assert R.obstacle_reward(5.0, 5.0, 1.0) == 0.0


def test_global_terms_sum_and_not_visible():
    cfg = RewardConfig()
    terms = R.global_terms(box_of_area(0.25), speed=3.0, accel=0.1, prev_accel=-0.1, steer=0.2, cfg=cfg)
    assert terms == pytest.approx({"track": 1.0, "nav": 0.0, "move": 0.0, "steer": 0.0, "diff": -0.2, "lost": 0.0})
    lost = R.global_terms(None, speed=0.0, accel=0.0, prev_accel=0.0, steer=0.1, cfg=cfg)
    assert lost == {"track": 0.0, "nav": -cfg.nav, "move": -3.0, "steer": -3.0, "diff": 0.0, "lost": cfg.lost}
    assert all(isinstance(v, float) for v in terms.values())


@pytest.mark.parametrize(
    ("lost_steps", "patience", "expected"),
    [(0, 3, None), (2, 3, None), (3, 3, -40.0), (5, 3, -40.0), (1, 1, -40.0), (100, 0, None)],
)
def test_lost_end_reward_after_patience_runs_out(lost_steps, patience, expected):
    assert R.lost_end_reward(lost_steps, patience, -40.0) == expected


def test_a_crash_may_not_be_cheaper_than_losing_the_target():
    from csaot_dist.config import ConfigError, config_from_dict

    # Defaults: losing costs at most -40 + 3 * (-1 - 1) = -46, a crash -50.
    RewardConfig()
    with pytest.raises(ConfigError, match="collision .* must not cost less than losing the target"):
        config_from_dict({"env": {"reward": {"collision": -45.0}}})
    config_from_dict({"env": {"reward": {"collision": -45.0, "lost_patience": 0}}})  # no lost end: no bound
