"""CornerFollower (env/corner_follower.py, env/planar.py, env/rollouts.py): its geometry helpers against hand-computed values, its predictions
against the simulation, and full-length tracking of each paper map on seeded randomised test episodes."""

import math

import numpy as np
import pybullet as p
import pytest

from csaot_dist.config import EpisodeRandomization
from csaot_dist.env.corner_follower import CornerFollower
from csaot_dist.env.maps import load_map
from csaot_dist.env.planar import DistanceField, body_violations, box_distance, segment_hits_box, segment_point_distance
from csaot_dist.env.scripted import _drive
from csaot_dist.env.tracking_env import TrackingEnv
from csaot_dist.evaluate.evaluate import episode_seed

EVAL_RANDOM = EpisodeRandomization.evaluation()


# ------------------------------------------------------------------------------------ geometry
def testsegment_point_distance():
    # Segment (0,0)-(4,0): a point above its middle, beyond its end, before its start.
    d = segment_point_distance(0.0, 0.0, 4.0, 0.0, np.array([2.0, 7.0, -3.0]), np.array([3.0, 4.0, -4.0]))
    np.testing.assert_allclose(d, [3.0, 5.0, 5.0])
    # A degenerate (zero-length) segment is its point.
    assert float(segment_point_distance(1.0, 1.0, 1.0, 1.0, 4.0, 5.0)) == pytest.approx(5.0)


def testbox_distance():
    # A 4 x 2 box at (10, 0): beside a long face, off a corner, inside.
    d = box_distance(np.array([10.0, 15.0, 10.5]), np.array([4.0, 5.0, 0.2]), 10.0, 0.0, 0.0, 2.0, 1.0)
    np.testing.assert_allclose(d, [3.0, 5.0, 0.0])
    # Turned by 90 degrees its long axis is y: (10, 4) is 2 m beyond the end face, (13, 0) 2 m off a side.
    d = box_distance(np.array([10.0, 13.0]), np.array([4.0, 0.0]), 10.0, 0.0, math.pi / 2, 2.0, 1.0)
    np.testing.assert_allclose(d, [2.0, 2.0], atol=1e-12)


def testsegment_hits_box():
    box = (0.0, 0.0, 0.0, 1.0, 1.0)  # the unit square [-1, 1]^2
    ax = np.array([-5.0, -5.0, -5.0, 0.0, -5.0, 0.0])
    ay = np.array([0.0, 2.0, -5.0, 0.0, 0.5, 5.0])
    bx = np.array([5.0, 5.0, 5.0, 0.2, -2.0, 0.0])
    by = np.array([0.0, 2.0, 5.0, 0.1, 0.5, 1.2])
    # Through, above (parallel), the diagonal, inside, stops short, stops short (vertical).
    np.testing.assert_array_equal(segment_hits_box(ax, ay, bx, by, *box), [True, False, True, True, False, False])
    # A box turned 45 degrees: its corner reaches sqrt(2) along x, so a vertical line at x = 1.3 crosses it.
    turned = (0.0, 0.0, math.pi / 4, 1.0, 1.0)
    assert segment_hits_box(np.array(1.3), np.array(-3.0), np.array(1.3), np.array(3.0), *turned)
    assert not segment_hits_box(np.array(1.5), np.array(-3.0), np.array(1.5), np.array(3.0), *turned)


def test_field_interpolates_bilinearly_and_clamps():
    f = DistanceField(lambda x, y: 2.0 * x - y + 0.5 * x * y, (0.0, 0.0), (4.0, 3.0), 0.5)
    x, y = np.array([0.3, 1.75, 3.9]), np.array([0.2, 2.1, 0.05])
    # Bilinear interpolation is exact for a function bilinear in x and y.
    np.testing.assert_allclose(f(x, y), 2.0 * x - y + 0.5 * x * y, atol=1e-9)
    # Outside the grid: the nearest edge.
    assert float(f(np.array(-3.0), np.array(1.0))) == pytest.approx(-1.0)
    assert float(f(np.array(10.0), np.array(10.0))) == pytest.approx(2.0 * 4.0 - 3.0 + 0.5 * 12.0, abs=1e-4)


def _rollouts_by_sample(ctl: CornerFollower, x: float, y: float, yaw: float, speed: float):
    """The rollouts as a loop over samples: the speed clamped at each, then the chord at the mid heading."""
    dt, n = ctl.period / ctl.SUBSTEPS, len(ctl.rollouts.accel)
    px, py, pyaw, pv = np.full(n, x), np.full(n, y), np.full(n, yaw), np.full(n, speed)
    out = []
    for j in range(ctl.horizon * ctl.SUBSTEPS):
        h = j // ctl.SUBSTEPS
        pv = np.clip(pv + ctl.rollouts.accel[:, h] * dt, -ctl.max_speed, ctl.max_speed)
        w = pv * ctl.rollouts.k[:, h]
        mid = (pyaw + 0.5 * w * dt).astype(np.float32)
        px, py, pyaw = px + pv * np.cos(mid) * dt, py + pv * np.sin(mid) * dt, pyaw + w * dt
        out.append((px, py, pyaw))
    return [np.stack([o[i] for o in out], axis=1) for i in range(3)]


@pytest.mark.parametrize("speed", [0.0, 4.3, 7.6, -7.9])  # the last two reach the speed limit within the horizon
def test_rollouts_are_the_sample_by_sample_bicycle_to_the_bit(speed):
    ctl = CornerFollower.for_map(load_map("Complex"), 1.0, 6.0, max_speed=8.0)
    got = ctl.rollouts(3.0, -2.0, 0.7, speed)
    for a, b in zip(got, _rollouts_by_sample(ctl, 3.0, -2.0, 0.7, speed), strict=True):
        np.testing.assert_array_equal(a, b)
    # After one decision step each sequence's pose is near the bicycle model's exact arc (_drive finely
    # integrated): five samples a step put it within a few cm even at full lock.
    for i in (0, 27, len(ctl.rollouts.accel) - 1):
        end = _drive(
            3.0, -2.0, 0.7, speed, float(ctl.rollouts.accel[i, 0]), float(ctl.rollouts.steer_left[i, 0]), 1.0, n=2000
        )
        if abs(speed) + 0.5 < ctl.max_speed:  # _drive knows no speed limit
            np.testing.assert_allclose([got[k][i, ctl.SUBSTEPS - 1] for k in range(3)], end, atol=0.06)


# ---------------------------------------------------------------------------------- prediction
def test_predictions_match_the_simulation():
    """The target's predicted path (its own pure-pursuit controller) and the dynamic obstacles' predicted
    positions (phases from the reset's info) agree with where the world puts them a step later."""
    env = TrackingEnv("Complex", frame_size=(16, 16), randomize=EVAL_RANDOM)
    ctl = CornerFollower.for_map(env.map_spec, env.config.control_period)
    K = ctl.SUBSTEPS
    obs, info = env.reset(seed=episode_seed(0, 1))
    worst_target = worst_mover = 0.0
    for _ in range(40):
        action = ctl.act(obs, info)
        t = info["target_pose"]
        predicted = ctl._predict_target(float(t[0]), float(t[1]), float(t[2]), K)[K - 1]
        movers = [pos[K - 1] for pos, _ in ctl._predict_movers(info["episode_length"] * env.config.control_period, K)]
        obs, _, terminated, truncated, info = env.step(action)
        worst_target = max(worst_target, math.dist(predicted, info["target_pose"][:2]))
        for o, q in zip(env.world.dynamic, movers, strict=True):
            pos = p.getBasePositionAndOrientation(o.body, physicsClientId=env.world.client)[0]
            worst_mover = max(worst_mover, math.dist(q, pos[:2]))
        assert not (terminated or truncated)
    env.close()
    assert worst_target < 0.15 and worst_mover < 1e-3, (worst_target, worst_mover)


# ------------------------------------------------------------------------------------ tracking
def _episode(env: TrackingEnv, ctl: CornerFollower, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    ctl.reset()
    while True:
        obs, _, terminated, truncated, info = env.step(ctl.act(obs, info))
        if terminated or truncated:
            return info


# Evaluation-job episodes (episode_seed(0, i)) where FollowTarget or RouteFollower fail: SimpleLoop 4
# (FollowTarget meets the target on a lobe), SharpLoop 0 and 4 (FollowTarget loses it / meets it; the
# RouteFollower loses it in every episode), Complex 1 and 9 (both hit a crossing obstacle).
@pytest.mark.parametrize(
    ("map_name", "episodes"),
    [("SingleTurn", (0, 1)), ("SimpleLoop", (0, 4)), ("SharpLoop", (0, 4)), ("Complex", (1, 9))],
)
def test_corner_follower_tracks_randomised_test_episodes_to_full_length(map_name, episodes):
    env = TrackingEnv(map_name, frame_size=(32, 32), randomize=EVAL_RANDOM)
    ctl = CornerFollower.for_map(env.map_spec, env.config.control_period)
    for i in episodes:
        info = _episode(env, ctl, episode_seed(0, i))
        assert info["episode_length"] == env.map_spec.max_episode_length and not info["collision"], (
            map_name,
            i,
            info["episode_length"],
            info["collision"],
        )
    env.close()


def test_corner_follower_without_the_reset_info_estimates_the_target_speed():
    """Started mid-way (no ``episode_params``), it takes the target's speed from its motion."""
    env = TrackingEnv("SharpLoop", frame_size=(32, 32), randomize=EVAL_RANDOM)
    ctl = CornerFollower.for_map(env.map_spec, env.config.control_period)
    obs, info = env.reset(seed=episode_seed(0, 0))
    info = {k: v for k, v in info.items() if k != "episode_params"}
    cruise = env.world.driver.cruise
    while True:
        obs, _, terminated, truncated, info = env.step(ctl.act(obs, info))
        if terminated or truncated:
            break
    assert ctl._cruise == pytest.approx(cruise, rel=0.05)
    assert info["episode_length"] == 45 and not info["collision"]
    env.close()


@pytest.mark.parametrize("reset_info", [True, False])
def test_observe_on_the_skipped_steps_keeps_every_label_that_of_a_teacher_labelling_all(reset_info):
    """agents.teacher.label_every: a teacher that only follows (``observe``) every other step gives, on the
    steps it labels, the very action of one that labels every step, with the reset's info (the cruise speed
    drawn) and without it (the cruise speed estimated from the target's motion, which a teacher that merely
    skipped the steps would estimate over two steps as if over one)."""
    env = TrackingEnv("Complex", frame_size=(32, 32), randomize=EVAL_RANDOM)
    every = CornerFollower.for_map(env.map_spec, env.config.control_period, movers="seen")
    half = CornerFollower.for_map(env.map_spec, env.config.control_period, movers="seen")
    skipped = CornerFollower.for_map(env.map_spec, env.config.control_period, movers="seen")  # no observe
    obs, info = env.reset(seed=episode_seed(0, 1))
    if not reset_info:
        info = {k: v for k, v in info.items() if k != "episode_params"}
    differs = 0
    for t in range(30):
        action = every.act(obs, info)
        if t % 2 == 0:
            assert np.array_equal(half.act(obs, info), action), t
            differs += int(not np.array_equal(skipped.act(obs, info), action))
        else:
            half.observe(obs, info)
        obs, _, terminated, truncated, info = env.step(action)
        assert not (terminated or truncated)
    assert half._seen == every._seen and half._cruise == every._cruise
    if not reset_info:  # the test can fail: without observe the estimate and the labels drift
        assert skipped._cruise != every._cruise and differs > 0
    env.close()


def test_obstacle_violation_skips_only_discs_that_cannot_touch():
    """The front and rear discs are read only where the centre disc is near an obstacle (a Lipschitz
    bound of the static field, the triangle inequality for a moving one): the violations equal reading
    every disc at every sample; the static share returned beside the total is, to the bit, the total
    without the movers (the mover-blind plan's, CornerFollower.act_and_blind)."""
    from csaot_dist.env.maps import load_map

    ctl = CornerFollower.for_map(load_map("Complex"), 1.0, 6.0)
    rng = np.random.default_rng(3)
    ox, oy, _ = ctl._discs[0] if ctl._discs else ctl._boxes[0][:3]
    # Rollouts (rows) scattered around a static obstacle, each sample near its row's centre: some touch.
    X = ox + rng.uniform(-10.0, 10.0, (300, 1)) + rng.uniform(-1.0, 1.0, (300, 15))
    Y = oy + rng.uniform(-10.0, 10.0, (300, 1)) + rng.uniform(-1.0, 1.0, (300, 15))
    YAW = rng.uniform(-math.pi, math.pi, (300, 15))
    # A moving obstacle crossing the same patch: one position per sample.
    mover = (np.stack([ox + np.linspace(-8.0, 8.0, 15), oy + np.linspace(5.0, -5.0, 15)], axis=1), 0.8)
    limit = ctl.CAR_RADIUS + ctl.clearance
    totals = []
    for movers in ([], [mover]):
        static_only, got = body_violations(
            X,
            Y,
            YAW,
            circles=ctl.CAR_CIRCLES,
            limit=limit,
            origin=(ox, oy),
            reach=10.0 + limit,
            static=ctl._static,
            movers=movers,
        )
        want = np.zeros(len(X))
        for o in ctl.CAR_CIRCLES:
            cx, cy = X + o * np.cos(YAW), Y + o * np.sin(YAW)
            want += np.maximum(limit - ctl._static(cx, cy), 0.0).sum(axis=1)
            for pos, rad in movers:
                want += np.maximum(limit + rad - np.hypot(cx - pos[None, :, 0], cy - pos[None, :, 1]), 0.0).sum(axis=1)
        assert (got > 0).sum() > 10 and (got == 0).sum() > 10
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
        totals.append((static_only, got))
    (none_static, none_total), (static_only, with_mover) = totals
    np.testing.assert_array_equal(none_static, none_total)
    np.testing.assert_array_equal(static_only, none_total)
    assert (with_mover > static_only).any()  # the mover adds violations somewhere


def test_seen_movers_enter_the_plan_only_once_the_frame_showed_them():
    from csaot_dist.env.maps import load_map

    with pytest.raises(ValueError, match="movers"):
        CornerFollower.for_map(load_map("Complex"), 1.0, 6.0, movers="psychic")
    env = TrackingEnv(map="Complex", frame_size=(64, 64))
    try:
        obs, info = env.reset(seed=0)
        ctl = CornerFollower.for_map(env.map_spec, 1.0, 6.0, movers="seen")
        n = len(ctl._movers)
        with pytest.raises(KeyError, match="dynamic_obstacles_in_view"):
            ctl.act(obs, {k: v for k, v in info.items() if k != "dynamic_obstacles_in_view"})
        ctl.reset()
        ctl.act(obs, {**info, "dynamic_obstacles_in_view": np.zeros(n, bool)})
        assert ctl._predict_movers(0.0, 5) == []  # none shown yet: none planned around
        shown = np.zeros(n, bool)
        shown[1] = True
        ctl.act(obs, {**info, "dynamic_obstacles_in_view": shown})
        ctl.act(obs, {**info, "dynamic_obstacles_in_view": np.zeros(n, bool)})  # out of view again: remembered
        assert len(ctl._predict_movers(0.0, 5)) == 1
        ctl.reset()
        assert ctl._seen == [False] * n
        now = CornerFollower.for_map(env.map_spec, 1.0, 6.0, movers="visible")  # no memory: only while shown
        now.act(obs, {**info, "dynamic_obstacles_in_view": shown})
        assert len(now._predict_movers(0.0, 5)) == 1
        now.act(obs, {**info, "dynamic_obstacles_in_view": np.zeros(n, bool)})
        assert now._predict_movers(0.0, 5) == []
        with pytest.raises(ValueError, match="flags"):
            now.act(obs, {**info, "dynamic_obstacles_in_view": np.zeros(n + 1, bool)})
        blind = CornerFollower.for_map(env.map_spec, 1.0, 6.0, movers="none")
        blind.act(obs, info)
        assert blind._predict_movers(0.0, 5) == []
    finally:
        env.close()


def test_smooth_weight_holds_the_steering_the_car_has():
    """smooth_weight costs each unit of change from obs["steering"] (paper convention, + = right): very
    large, the first steering is the held one's grid cell; 0, the plan is the one without the term."""
    env = TrackingEnv(map="SingleTurn", frame_size=(32, 32))
    try:
        obs, info = env.reset(seed=0)
        plain = CornerFollower.for_map(env.map_spec, 1.0, 6.0).act(obs, info)
        assert np.array_equal(CornerFollower.for_map(env.map_spec, 1.0, 6.0, smooth_weight=0.0).act(obs, info), plain)
        for held in (-0.3, 0.2, 0.5):
            ctl = CornerFollower.for_map(env.map_spec, 1.0, 6.0, smooth_weight=1e4)
            action = ctl.act({**obs, "steering": np.array([held], np.float32)}, info)
            assert action[1] == pytest.approx(held, abs=1e-6), (held, action)
    finally:
        env.close()


def test_accel_smooth_weight_holds_the_acceleration_the_car_has():
    """accel_smooth_weight costs each unit of change from obs["acceleration"]: very large, the first
    acceleration is the held one's grid cell; 0, the plan is the one without the term."""
    env = TrackingEnv(map="SingleTurn", frame_size=(32, 32))
    try:
        obs, info = env.reset(seed=0)
        plain = CornerFollower.for_map(env.map_spec, 1.0, 6.0).act(obs, info)
        assert np.array_equal(
            CornerFollower.for_map(env.map_spec, 1.0, 6.0, accel_smooth_weight=0.0).act(obs, info), plain
        )
        for held in (-0.5, -0.25, 0.25, 0.5):
            ctl = CornerFollower.for_map(env.map_spec, 1.0, 6.0, accel_smooth_weight=1e4)
            action = ctl.act({**obs, "acceleration": np.array([held], np.float32)}, info)
            assert action[0] == pytest.approx(held, abs=1e-6), (held, action)
    finally:
        env.close()
