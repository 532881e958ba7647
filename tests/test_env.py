"""TrackingEnv: the Gymnasium face, the physics world's ground truth, episode ends, determinism."""

import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

import csaot_dist  # noqa: F401  (registers csaot/Tracking-v0)
from csaot_dist.config import ConfigError, EnvConfig, EpisodeRandomization
from csaot_dist.env.maps import PAPER_MAPS, MapSpec, load_map
from csaot_dist.env.procedural import generate_map
from csaot_dist.env.scripted import FollowTarget
from csaot_dist.env.tracking_env import TrackingEnv
from csaot_dist.env.world import MIN_START_GAP, World

REPO_MAPS = Path(__file__).resolve().parents[1] / "configs" / "maps"


def with_tracker(spec: MapSpec, **tracker) -> MapSpec:
    return spec.model_copy(update={"tracker": spec.tracker.model_copy(update=tracker)})


def run_follower(env: TrackingEnv, seed: int = 0) -> tuple[dict, int, bool, bool]:
    ctl = FollowTarget(env.config.control_period)
    obs, info = env.reset(seed=seed)
    lost = 0
    while True:
        obs, _, terminated, truncated, info = env.step(ctl.act(obs, info))
        lost += not info["target_visible"]
        if terminated or truncated:
            return info, lost, terminated, truncated


def test_check_env_passes():
    env = gym.make("csaot/Tracking-v0", map="SingleTurn", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings are failures too
        check_env(env.unwrapped)
    env.close()


def test_make_with_yaml_path_and_options():
    env = gym.make("csaot/Tracking-v0", map=str(REPO_MAPS / "SharpLoop.yaml"), frame_size=(48, 64))
    obs, info = env.reset(seed=0)
    assert obs["frame"].shape == (48, 64, 3) and info["map"] == "SharpLoop"
    env.close()


def test_unknown_and_invalid_options_are_named():
    with pytest.raises(TypeError, match="unknown TrackingEnv option.*framesize"):
        TrackingEnv("SingleTurn", framesize=(64, 64))
    with pytest.raises(ConfigError, match="env.renderer"):
        TrackingEnv("SingleTurn", renderer="vulkan")
    with pytest.raises(ValueError, match="render_mode"):
        TrackingEnv("SingleTurn", render_mode="human")


def test_target_straight_ahead_gives_a_centred_box_of_the_right_size():
    env = TrackingEnv("SingleTurn", start_jitter=0.0)
    _, info = env.reset(seed=0)
    x_l, y_l, x_r, y_r = info["target_bbox"]
    assert info["target_visible"]
    assert (x_l + x_r) / 2 == pytest.approx(0.5, abs=0.03)
    assert (y_l + y_r) / 2 == pytest.approx(0.5, abs=0.08)
    # Camera 1.9 m ahead of the tracker's centre, target's rear 1.8 m behind its centre, 6 m apart:
    # the 1.8 m wide car at 2.3 m in a 70-degree frame spans 1.8 / (2 * 2.3 * tan 35°) = 0.56 of it.
    assert x_r - x_l == pytest.approx(1.8 / (2 * 2.3 * np.tan(np.radians(35))), abs=0.03)
    assert info["target_distance"] == pytest.approx(6.0, abs=0.01)
    assert info["obstacle_distance"] == pytest.approx(6.0 - 1.8, abs=0.05)  # LIDAR hits the target's rear
    env.close()


def test_crash_into_an_obstacle_ends_with_minus_50():
    spec = MapSpec(
        name="Wall", max_episode_length=20, min_cumulative_reward=-150,
        target={"path": [[0, 30], [40, 30]], "speed": 2.0},
        tracker={"start": [0, 0, 0], "speed": 4.0},
        static_obstacles=[{"shape": "box", "position": [9, 0], "size": [2, 8, 2]}],
    )  # fmt: skip
    env = TrackingEnv(spec, start_jitter=0.0)
    env.reset(seed=0)
    for _ in range(5):
        _, reward, terminated, truncated, info = env.step([0.5, 0.0])
        if terminated:
            break
    assert terminated and not truncated
    assert info["collision"] and reward == -50.0 and info["reward_terms"] == {"collision": -50.0}
    assert info["obstacle_distance"] < 1.5 and info["collided_with"] == "static"
    env.close()


@pytest.mark.parametrize(
    ("kind", "extra"),
    [
        # a mover pacing across the tracker's lane 8 m ahead (its beat spans the lane, so it is there when the car is)
        (
            "mover",
            {"dynamic_obstacles": [{"shape": "box", "size": [2, 2, 2], "path": [[9, -1.5], [9, 1.5]], "speed": 0.5}]},
        ),
        ("target", {}),  # the target, 6 m ahead on the tracker's lane and slower
    ],
)
def test_a_collision_says_what_the_tracker_hit(kind: str, extra: dict) -> None:
    target = [[40, 30], [80, 30]] if kind == "mover" else [[6, 0], [80, 0]]
    spec = MapSpec(
        name="Hit", max_episode_length=20, min_cumulative_reward=-150,
        target={"path": target, "speed": 0.5}, tracker={"start": [0, 0, 0], "speed": 4.0}, **extra,
    )  # fmt: skip
    env = TrackingEnv(spec, start_jitter=0.0)
    _, info = env.reset(seed=0)
    assert info["collided_with"] == ""
    for _ in range(10):
        _, _, terminated, _, info = env.step([1.0, 0.0])
        if terminated:
            break
        assert info["collided_with"] == ""  # only a colliding step names a body
    assert info["collision"] and info["collided_with"] == kind
    env.close()


def test_standing_still_loses_the_target_and_the_patience_ends_the_episode():
    env = TrackingEnv(with_tracker(load_map("SingleTurn"), speed=0.0))
    _, info = env.reset(seed=0)
    seen_lost = []
    while True:
        _, reward, terminated, truncated, info = env.step([0.0, 0.0])
        seen_lost.append(info["lost_steps"])
        if terminated or truncated:
            break
    assert terminated and not truncated and not info["collision"]
    # The counter climbs 1, 2, 3 once the target has left the frame, and the third lost step ends it.
    assert seen_lost[-3:] == [1, 2, 3] and all(n == 0 for n in seen_lost[:-3])
    assert info["reward_terms"]["lost_end"] == -40.0 and info["reward_terms"]["lost"] == -1.0
    assert info["reward_terms"]["move"] == -3.0 and not info["target_visible"]
    assert reward == pytest.approx(sum(info["reward_terms"].values()))
    env.close()


def test_the_cr_threshold_still_ends_an_episode():
    # Without a lost patience, a stand-still tracker pays -3 (R_move) - 1 (R_nav) - 20 (R_lost) a step.
    env = TrackingEnv(with_tracker(load_map("SingleTurn"), speed=0.0), reward={"lost": -20.0, "lost_patience": 0})
    env.reset(seed=0)
    while True:
        _, _, terminated, truncated, info = env.step([0.0, 0.0])
        if terminated or truncated:
            break
    assert terminated and info["cumulative_reward"] <= -150 and info["episode_length"] < 15
    assert "lost_end" not in info["reward_terms"]
    env.close()


def test_follower_tracks_single_turn_for_the_whole_episode():
    env = TrackingEnv("SingleTurn")
    info, lost, terminated, truncated = run_follower(env)
    assert truncated and not terminated and info["episode_length"] == 15
    assert lost == 0 and info["cumulative_reward"] > -15
    env.close()


@pytest.mark.parametrize("name", PAPER_MAPS)
def test_every_shipped_map_runs_a_full_episode(name):
    env = TrackingEnv(name, frame_size=(32, 32))
    info, _, terminated, truncated = run_follower(env)
    assert terminated or truncated
    assert 1 <= info["episode_length"] <= load_map(name).max_episode_length
    env.close()


def test_bad_actions_raise_and_out_of_range_is_clipped():
    env = TrackingEnv("SingleTurn", frame_size=(16, 16))
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 0.0])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        env.step([np.nan, 0.0])
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, np.inf]))
    obs, *_ = env.step([7.0, -3.0])
    assert obs["acceleration"][0] == 0.5 and obs["steering"][0] == -0.5
    assert obs in env.observation_space
    env.close()


def test_steering_sign_follows_the_paper():
    env = TrackingEnv("SingleTurn", frame_size=(16, 16), start_jitter=0.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step([0.0, 0.3])  # positive = right turn = clockwise
    assert info["tracker_pose"][2] < -0.1
    env.close()


def test_same_seed_same_actions_same_trajectory():
    def rollout(env: TrackingEnv, seed: int) -> list:
        rng = np.random.default_rng(3)
        obs, info = env.reset(seed=seed)
        out = [obs["frame"].copy(), info["tracker_pose"]]
        for _ in range(6):
            obs, reward, *_, info = env.step(rng.uniform(-0.5, 0.5, 2))
            out += [obs["frame"].copy(), obs["speed"], reward, info["tracker_pose"], info["target_pose"]]
        return out

    a, b = TrackingEnv("Complex"), TrackingEnv("Complex")
    first = rollout(a, 5)
    for other in (rollout(b, 5), rollout(a, 5)):  # a second env, and the same env reset again
        assert all(np.array_equal(x, y) for x, y in zip(first, other))
    assert not np.array_equal(first[1], rollout(a, 6)[1])  # another seed, another start
    a.close()
    b.close()


def test_several_envs_in_one_process_are_independent_and_close_disconnects():
    a, b = TrackingEnv("SingleTurn"), TrackingEnv("SharpLoop")
    assert a.world.client != b.world.client
    a.reset(seed=0)
    b.reset(seed=0)
    pose_b = b.step([0.0, 0.0])[4]["tracker_pose"]
    for _ in range(3):
        a.step([0.5, 0.5])
    b2 = TrackingEnv("SharpLoop")
    b2.reset(seed=0)
    assert np.array_equal(b2.step([0.0, 0.0])[4]["tracker_pose"], pose_b)
    client = a.world.client
    a.close()
    assert not p.isConnected(client)
    b.step([0.0, 0.0])  # still alive
    b.close()
    b2.close()


def test_render_is_a_chase_view():
    env = TrackingEnv("SingleTurn", render_mode="rgb_array", render_size=(60, 80))
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (60, 80, 3) and frame.dtype == np.uint8
    assert env.metadata["render_fps"] == 1.0
    env.close()


def test_timings_split_physics_render_lidar():
    env = TrackingEnv("SingleTurn", frame_size=(16, 16))
    env.reset(seed=0)
    env.step([0.0, 0.0])
    t = env.timings
    assert t["steps"] == 1 and t["physics_s"] > 0 and t["render_s"] > 0 and t["lidar_s"] > 0
    env.close()


def test_scripted_target_drives_a_hard_procedural_route():
    spec = generate_map(3, 1.0)
    spec = with_tracker(spec, speed=0.0, start=(spec.tracker.start[0] - 50, spec.tracker.start[1] - 50, 0.0))
    world = World(spec, EnvConfig(frame_size=(8, 8)))
    world.reset(np.random.default_rng(0))
    route = spec.target_path()
    for _ in range(spec.max_episode_length + 10):
        sensed = world.step(0.0, 0.0)
        assert route.min_distance(sensed.target.x, sensed.target.y) < 1.5  # stays on its road
    assert world.driver.progress > route.length - 1.0  # and gets to the end
    world.close()


# ------------------------------------------------------------------------------ randomised episodes
EVAL_RANDOM = EpisodeRandomization.evaluation()


def test_randomize_off_is_todays_reset_exactly():
    """Randomisation off draws nothing beyond the start jitter: the start is the map's plus the jitter of
    a generator seeded like the env's, the target cruises at the map's speed, obstacles start at their
    first waypoint, and the env's generator is left where three draws leave it."""
    from gymnasium.utils import seeding

    assert not EnvConfig().randomize.enabled
    env = TrackingEnv("Complex", frame_size=(16, 16))
    _, info = env.reset(seed=11)
    rng, _ = seeding.np_random(11)
    j = env.config.start_jitter
    dx, dy, dyaw = rng.uniform(-j, j), rng.uniform(-j, j), rng.uniform(-j, j) * 0.1
    assert env.np_random.bit_generator.state == rng.bit_generator.state
    x, y, yaw = env.map_spec.tracker.start
    np.testing.assert_allclose(info["tracker_pose"], [x + dx, y + dy, yaw + dyaw], atol=1e-5)
    assert info["episode_params"] == {
        "start_jitter": [dx, dy, dyaw],
        "target_speed_scale": 1.0,
        "target_speed": env.map_spec.target.speed,
        "start_along": 0.0,
        "start_across": 0.0,
        "obstacle_phase": [0.0] * 3,
        "route_start": None,
        "encounter": None,
    }
    assert env.world.driver.cruise == env.map_spec.target.speed
    for o, spec in zip(env.world.dynamic, env.map_spec.dynamic_obstacles, strict=True):
        pos, _ = p.getBasePositionAndOrientation(o.body, physicsClientId=env.world.client)
        np.testing.assert_allclose(pos[:2], spec.path[0], atol=1e-6)
    env.close()


def test_randomize_draws_are_seeded_bounded_and_applied():
    env = TrackingEnv("Complex", frame_size=(16, 16), randomize=EVAL_RANDOM)
    spec, lengths = env.map_spec, [o.route.length for o in env.world.dynamic]
    seen = []
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        ep = info["episode_params"]
        assert 0.8 <= ep["target_speed_scale"] <= 1.2
        assert ep["target_speed"] == pytest.approx(spec.target.speed * ep["target_speed_scale"])
        assert env.world.driver.cruise == pytest.approx(ep["target_speed"])
        assert abs(ep["start_along"]) <= 2.0 and abs(ep["start_across"]) <= 0.5
        assert all(0.0 <= d < n for d, n in zip(ep["obstacle_phase"], lengths, strict=True))
        # The tracker stands where the draws put it, still behind the target (no overlap at reset).
        x, y, yaw = spec.tracker.start
        dx, dy, _ = ep["start_jitter"]
        c, s = np.cos(yaw), np.sin(yaw)
        want = (
            x + dx + ep["start_along"] * c - ep["start_across"] * s,
            y + dy + ep["start_along"] * s + ep["start_across"] * c,
        )
        np.testing.assert_allclose(info["tracker_pose"][:2], want, atol=1e-4)
        assert info["target_distance"] >= MIN_START_GAP - 1e-6 and not info["collision"]
        for o, d in zip(env.world.dynamic, ep["obstacle_phase"], strict=True):
            pos, _ = p.getBasePositionAndOrientation(o.body, physicsClientId=env.world.client)
            np.testing.assert_allclose(pos[:2], o.route.point_at(d), atol=1e-6)
        seen.append((ep, obs["frame"].copy()))
        # The same seed gives the same episode: the same draws and the same first frame.
        obs2, info2 = env.reset(seed=seed)
        assert info2["episode_params"] == ep and np.array_equal(obs2["frame"], obs["frame"])
    draws = {(e["target_speed_scale"], e["start_along"], e["start_across"], *e["obstacle_phase"]) for e, _ in seen}
    assert len(draws) == len(seen)  # every seed its own episode
    scales = [e["target_speed_scale"] for e, _ in seen]
    assert min(scales) < 0.95 and max(scales) > 1.05  # the whole range is used, not a sliver of it
    env.close()


def test_randomize_options_are_independent_and_the_start_gap_is_clamped():
    # Turning obstacle phases on leaves the other draws as they were.
    a = TrackingEnv("Complex", frame_size=(8, 8), randomize=EVAL_RANDOM)
    b = TrackingEnv("Complex", frame_size=(8, 8), randomize=EVAL_RANDOM.model_copy(update={"obstacle_phase": False}))
    pa, pb = a.reset(seed=3)[1]["episode_params"], b.reset(seed=3)[1]["episode_params"]
    assert pb["obstacle_phase"] == [0.0] * 3 and min(pa["obstacle_phase"]) > 0
    assert {k: pa[k] for k in pa if k != "obstacle_phase"} == {k: pb[k] for k in pb if k != "obstacle_phase"}
    a.close()
    b.close()
    # A shift along the heading that would put the tracker on the target stops MIN_START_GAP behind it.
    env = TrackingEnv(
        "SingleTurn", frame_size=(8, 8), start_jitter=0.0, randomize=EpisodeRandomization(start_along=5.0)
    )
    alongs = []
    for seed in range(20):
        _, info = env.reset(seed=seed)
        alongs.append(info["episode_params"]["start_along"])
        assert info["target_distance"] >= MIN_START_GAP - 1e-6 and not info["collision"]
    assert max(alongs) == pytest.approx(6.0 - MIN_START_GAP) and min(alongs) < -1.0
    env.close()


def test_follower_tracks_single_turn_under_eval_randomization():
    env = TrackingEnv("SingleTurn", frame_size=(32, 32), randomize=EVAL_RANDOM)
    for seed in range(5):
        info, lost, terminated, truncated = run_follower(env, seed)
        assert truncated and not terminated and info["episode_length"] == 15, seed
    env.close()


def test_route_start_places_a_chase_along_the_route_seeded():
    """With ``route_start`` on, the target starts at the drawn arc length of its route, the tracker behind
    it facing it (the target in the first frame), never inside anything; the same seed, the same start."""
    from csaot_dist.config import RouteStart

    env = TrackingEnv(
        "SimpleLoop",
        frame_size=(32, 32),
        start_jitter=0.0,
        route_start=RouteStart(probability=1.0, max_fraction=0.9, gap=6.0),
    )
    route = env.world.driver.route
    starts = []
    for seed in range(10):
        obs, info = env.reset(seed=seed)
        s = info["episode_params"]["route_start"]
        assert s is not None and 0.0 <= s <= 0.9 * route.length
        starts.append(s)
        np.testing.assert_allclose(info["target_pose"][:2], route.point_at(s), atol=1e-4)
        assert info["target_pose"][2] == pytest.approx(route.heading_at(s), abs=1e-4)
        assert env.world.driver.progress == pytest.approx(s)
        # On a straight the gap is the route gap; across a bend the chord is shorter, never overlapping.
        assert MIN_START_GAP - 1e-6 <= info["target_distance"] <= 6.0 + 1e-4 and not info["collision"]
        x, y, yaw = info["tracker_pose"]
        tx, ty, _ = info["target_pose"]
        assert abs(np.arctan2(ty - y, tx - x) - yaw) < 1e-3  # facing the target
        assert info["target_visible"]
        obs2, info2 = env.reset(seed=seed)
        assert info2["episode_params"] == info["episode_params"] and np.array_equal(obs2["frame"], obs["frame"])
    assert len(set(starts)) == len(starts) and max(starts) - min(starts) > 0.3 * route.length
    env.close()


def test_route_start_share_and_open_route_start():
    from csaot_dist.config import RouteStart

    env = TrackingEnv(
        "SingleTurn",
        frame_size=(16, 16),
        start_jitter=0.0,
        route_start=RouteStart(probability=0.5, max_fraction=0.5, gap=8.0),
    )
    draws = [env.reset(seed=seed)[1]["episode_params"]["route_start"] for seed in range(40)]
    mid = [d for d in draws if d is not None]
    assert 10 <= len(mid) <= 30  # about half the episodes start along the route
    # Near an open route's start the tracker stands on the first segment extended backwards.
    for seed in range(40):
        _, info = env.reset(seed=seed)
        s = info["episode_params"]["route_start"]
        if s is not None and s < 8.0:
            x0, y0 = env.world.driver.route.points[0]
            h = env.world.driver.route.heading_at(0.0)
            np.testing.assert_allclose(
                info["tracker_pose"][:2], [x0 + (s - 8.0) * np.cos(h), y0 + (s - 8.0) * np.sin(h)], atol=1e-4
            )
            break
    else:
        pytest.fail("no route start within the gap of the start in 40 seeds")
    env.close()


def test_crossings_by_hand():
    from csaot_dist.env.paths import Polyline, crossings

    route = Polyline([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], loop=False)  # 10 m east, then 10 m north
    beat = Polyline([[4.0, -2.0], [4.0, 2.0]], loop=True)  # 4 m north across it at x = 4, and back
    # Out at 2 m along the beat (northbound), back at 4 + 2 = 6 m (southbound); both at 4 m along the route.
    assert crossings(route, beat) == [
        (pytest.approx(4.0), pytest.approx(2.0)),
        (pytest.approx(4.0), pytest.approx(6.0)),
    ]
    diagonal = Polyline([[12.0, 5.0], [8.0, 9.0]], loop=False)  # crosses the northbound leg at (10, 7)
    assert crossings(route, diagonal) == [(pytest.approx(17.0), pytest.approx(2.0 * 2**0.5))]
    assert crossings(route, Polyline([[0.0, 1.0], [9.0, 1.0]], loop=False)) == []  # parallel, apart


def test_encounter_starts_meet_a_crossing_obstacle():
    """An encounter start puts the tracker ``lead`` seconds of cruise before a crossing of a mover's beat with
    the route and phases that mover to be there then: FollowTarget, blind to movers, hits most of them; the
    CornerFollower, which plans around them, none; seeded like every start."""
    from csaot_dist.config import RouteStart
    from csaot_dist.env.corner_follower import CornerFollower

    rs = RouteStart(probability=1.0, encounter=1.0, encounter_lead=(4.0, 8.0))
    env = TrackingEnv("Complex", frame_size=(16, 16), start_jitter=0.0, route_start=rs)
    w = env.world
    assert [(i, round(s)) for i, s, _ in w._crossings] == [(0, 45), (0, 45), (1, 138), (1, 138), (2, 188), (2, 188)]
    hits = {"follow": 0, "corner": 0}
    for seed in range(8):
        _, info = env.reset(seed=seed)
        p_ = info["episode_params"]
        e = p_["encounter"]
        assert 4.0 <= e["lead"] <= 8.0 and abs(e["offset"]) <= rs.encounter_spread
        i, beat = e["obstacle"], w.dynamic[e["obstacle"]].route
        # After ``lead`` seconds the mover is ``offset`` metres along its beat from one of its crossings.
        there = beat.wrap(e["phase"] + w.dynamic[i].speed * e["lead"] - e["offset"])
        assert any(
            c[:2] == (i, e["crossing"]) and np.allclose(beat.point_at(there), beat.point_at(c[2])) for c in w._crossings
        )
        assert p_["route_start"] == pytest.approx(e["crossing"] - p_["target_speed"] * e["lead"] + rs.gap)
        assert p_["obstacle_phase"][i] == e["phase"] and w.dynamic[i].distance == e["phase"]
        _, again = env.reset(seed=seed)
        assert again["episode_params"] == p_
        for name, ctl in (("follow", FollowTarget(1.0)), ("corner", CornerFollower.for_map(env.map_spec, 1.0))):
            obs, info = env.reset(seed=seed)
            for _ in range(int(e["lead"]) + 4):
                obs, _, terminated, truncated, info = env.step(ctl.act(obs, info))
                if terminated or truncated:
                    break
            hits[name] += info["collision"]
    assert hits["corner"] == 0 and hits["follow"] >= 4, hits
    env.close()


def test_encounter_starts_leave_maps_without_crossings_and_other_configs_unchanged():
    from csaot_dist.config import RouteStart

    for name in ("SimpleLoop", "Complex"):
        plain = TrackingEnv(name, frame_size=(16, 16), randomize=EVAL_RANDOM, route_start=RouteStart(probability=0.5))
        meet = TrackingEnv(
            name,
            frame_size=(16, 16),
            randomize=EVAL_RANDOM,
            route_start=RouteStart(probability=0.5, encounter=0.0 if name == "Complex" else 1.0),
        )
        for seed in range(6):
            a, b = plain.reset(seed=seed)[1]["episode_params"], meet.reset(seed=seed)[1]["episode_params"]
            assert a == b and a["encounter"] is None, (name, seed)
        plain.close()
        meet.close()
    from csaot_dist.config import config_from_dict

    with pytest.raises(ConfigError, match=r"env\.route_start.*encounter_lead"):
        config_from_dict({"env": {"route_start": {"encounter_lead": [5.0, 2.0]}}})


def test_evaluation_never_uses_the_route_start_curriculum():
    from csaot_dist.config import Config, RouteStart
    from csaot_dist.evaluate.evaluate import with_randomization

    cfg = Config(env=EnvConfig(route_start=RouteStart(probability=1.0)))
    for randomize in (True, False):
        assert with_randomization(cfg, randomize).env.route_start.probability == 0.0


def _drive_episode(env: TrackingEnv, ctl, seed: int) -> dict:
    ctl.reset()
    obs, info = env.reset(seed=seed)
    while True:
        obs, _, terminated, truncated, info = env.step(ctl.act(obs, info))
        if terminated or truncated:
            return info


def test_route_follower_tracks_simple_loop_from_test_and_curriculum_starts():
    """The route teacher tracks SimpleLoop under the evaluation randomisation (where FollowTarget meets the
    target on a lobe in 5 of 20 test episodes) and from route starts of the curriculum."""
    from csaot_dist.config import RouteStart
    from csaot_dist.env.scripted import RouteFollower
    from csaot_dist.evaluate.evaluate import episode_seed

    for route_start in (RouteStart(), RouteStart(probability=1.0)):
        env = TrackingEnv("SimpleLoop", frame_size=(32, 32), randomize=EVAL_RANDOM, route_start=route_start)
        ctl = RouteFollower(env.map_spec.target_path(), env.config.control_period)
        for i in range(4):
            info = _drive_episode(env, ctl, episode_seed(0, i))
            assert info["episode_length"] == 25 and not info["collision"], (route_start, i, info["episode_length"])
        env.close()


def test_info_says_which_moving_obstacles_the_frame_shows():
    """``dynamic_obstacles_in_view`` (one flag per moving obstacle) and their box come from the frame's
    segmentation: a mover placed ahead and to the left of the tracker shows (in the frame's left half, beside
    the target), ones put far behind it do not."""
    env = TrackingEnv(map="Complex", frame_size=(64, 64))
    try:
        obs, info = env.reset(seed=0)
        n = len(env.map_spec.dynamic_obstacles)
        assert n > 0 and info["dynamic_obstacles_in_view"].shape == (n,)
        w = env.world
        state = info["dynamic_obstacles_state"]  # privileged: x, y, heading, speed of each
        assert state.shape == (n, 4)
        np.testing.assert_allclose(state, [(*o.pose(), o.speed) for o in w.dynamic], atol=1e-5)
        x, y, yaw = info["tracker_pose"]
        mover = w.dynamic[0]
        for k, o in enumerate(w.dynamic):  # every mover far behind the tracker; then mover 0 8 m ahead, 3 m left
            p.resetBasePositionAndOrientation(
                o.body,
                [x - 60 * np.cos(yaw) + 5 * k, y - 60 * np.sin(yaw), o.z],
                [0, 0, 0, 1],
                physicsClientId=w.client,
            )
        hidden = w._sense(False)
        assert not any(hidden.dynamic_in_view) and hidden.dynamic_bbox is None
        ahead = [x + 8 * np.cos(yaw) - 3 * np.sin(yaw), y + 8 * np.sin(yaw) + 3 * np.cos(yaw), mover.z]
        p.resetBasePositionAndOrientation(mover.body, ahead, [0, 0, 0, 1], physicsClientId=w.client)
        shown = w._sense(False)
        assert shown.dynamic_in_view[0] and not any(shown.dynamic_in_view[1:])
        box = shown.dynamic_bbox
        assert box is not None and 0 <= box[0] < box[2] <= 0.5 and 0 <= box[1] < box[3] <= 1  # the left half
    finally:
        env.close()


def test_lidar_observation_is_the_scan_the_obstacle_distance_comes_from():
    """``env.lidar_observation``: obs['lidar'] holds each ray's range / lidar_range, ray 0 straight ahead;
    its minimum is the obstacle distance; off by default (the observation as before)."""
    assert "lidar" not in TrackingEnv("SingleTurn", frame_size=(16, 16)).reset(seed=0)[0]
    env = TrackingEnv("SingleTurn", frame_size=(16, 16), start_jitter=0.0, lidar_observation=True, lidar_rays=24)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    scan = obs["lidar"]
    assert scan.shape == (24,) and scan.dtype == np.float32 and env.observation_space["lidar"].contains(scan)
    assert scan.min() * 20.0 == pytest.approx(info["obstacle_distance"], abs=1e-4)
    # The target stands straight ahead of the tracker at the start: ray 0 meets its rear, half a car
    # length (1.8 m) short of its centre; the rays to the side and behind meet nothing on the open road.
    assert scan[0] * 20.0 == pytest.approx(info["target_distance"] - 1.8, abs=0.05)
    assert scan[6] == 1.0 and scan[12] == 1.0
    for _ in range(3):
        obs, *_, info = env.step(np.zeros(2, np.float32))
        assert obs["lidar"].min() * 20.0 == pytest.approx(info["obstacle_distance"], abs=1e-4)
    env.close()


def test_lidar_rate_is_the_scans_change_since_the_last_step():
    """``env.lidar_rate``: obs['lidar_rate'] is this step's scan minus the last one (zeros after reset), the
    scan itself unchanged by it (an encounter start, so that a mover crosses the rays); needs the observed scan."""
    from csaot_dist.config import RouteStart

    kw = dict(
        frame_size=(16, 16),
        start_jitter=0.0,
        lidar_observation=True,
        route_start=RouteStart(probability=1.0, encounter=1.0, encounter_lead=(3.0, 3.0)),
    )
    env, plain = TrackingEnv("Complex", lidar_rate=True, **kw), TrackingEnv("Complex", **kw)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    ref, _ = plain.reset(seed=3)
    assert "lidar_rate" not in ref and env.observation_space["lidar_rate"].contains(obs["lidar_rate"])
    assert not obs["lidar_rate"].any()
    last, biggest = obs["lidar"], 0.0
    for _ in range(6):
        obs, _, terminated, truncated, info = env.step(np.array([0.1, 0.0], np.float32))
        ref, *_ = plain.step(np.array([0.1, 0.0], np.float32))
        np.testing.assert_array_equal(obs["lidar"], ref["lidar"])
        np.testing.assert_allclose(obs["lidar_rate"], obs["lidar"] - last, atol=1e-7)
        assert obs["lidar_rate"].dtype == np.float32 and env.observation_space["lidar_rate"].contains(obs["lidar_rate"])
        biggest = max(biggest, float(np.abs(obs["lidar_rate"]).max()))
        last = obs["lidar"]
        if terminated or truncated:
            break
    assert biggest > 0.05
    env.close()
    plain.close()
    with pytest.raises(ConfigError, match="lidar_rate=true needs lidar_observation=true"):
        TrackingEnv("SingleTurn", frame_size=(16, 16), lidar_rate=True)


@pytest.mark.parametrize("option", ["clearance", "mover_clearance"])
def test_a_wider_corner_teacher_clearance_passes_movers_wider(option):
    """``CornerFollower(clearance=...)`` (``agents.teacher.clearance``) and ``mover_clearance`` (the movers' alone):
    on encounter starts a larger clearance keeps the tracker farther from the mover it meets (the room an
    imitating student has for error), and still never hits it."""
    from csaot_dist.config import RouteStart
    from csaot_dist.env.corner_follower import CornerFollower

    env = TrackingEnv(
        "Complex",
        frame_size=(16, 16),
        start_jitter=0.0,
        route_start=RouteStart(probability=1.0, encounter=1.0, encounter_lead=(4.0, 8.0)),
    )
    closest: dict[float, list[float]] = {0.6: [], 1.2: []}
    for seed in range(6):
        for clearance, out in closest.items():
            ctl = CornerFollower.for_map(env.map_spec, 1.0, **{option: clearance})
            obs, info = env.reset(seed=seed)
            e = info["episode_params"]["encounter"]
            near = np.inf
            for _ in range(int(e["lead"]) + 4):
                obs, _, terminated, truncated, info = env.step(ctl.act(obs, info))
                mover = info["dynamic_obstacles_state"][e["obstacle"]]
                near = min(near, float(np.hypot(*(mover[:2] - info["tracker_pose"][:2]))))
                assert not info["collision"], (seed, clearance)
                if terminated or truncated:
                    break
            out.append(near)
    gain = np.array(closest[1.2]) - np.array(closest[0.6])
    assert gain.mean() > 0.3 and (gain > -0.1).all(), closest
    env.close()


def test_the_corner_teachers_horizon_comes_from_the_config_and_a_longer_one_still_evades():
    """``agents.teacher.horizon``: ``runtime.teachers.corner_teacher`` plans that many decision steps (3 by
    default); at 4 it still never hits the mover of an encounter start."""
    from csaot_dist.config import config_from_dict
    from csaot_dist.runtime.teachers import corner_teacher

    def cfg(**teacher: object):
        return config_from_dict(
            {"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "kind": "corner", **teacher}}}
        )

    start = {"probability": 1.0, "encounter": 1.0, "encounter_lead": (4.0, 8.0)}
    env = TrackingEnv("Complex", frame_size=(16, 16), start_jitter=0.0, route_start=start)
    assert corner_teacher(env.map_spec, cfg()).horizon == 3
    ctl = corner_teacher(env.map_spec, cfg(horizon=4))
    assert ctl.horizon == 4
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        ctl.reset()
        for _ in range(int(info["episode_params"]["encounter"]["lead"]) + 4):
            obs, _, terminated, truncated, info = env.step(ctl.act(obs, info))
            assert not info["collision"], seed
            if terminated or truncated:
                break
    env.close()
    with pytest.raises(ConfigError, match=r"agents\.teacher\.horizon"):
        cfg(horizon=0)
    with pytest.raises(ConfigError, match=r"agents\.teacher\.horizon needs agents\.teacher\.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "horizon": 4}}})


def test_the_mover_clearance_leaves_the_static_obstacles_alone():
    """``mover_clearance`` grows only the movers' discs: on a map without movers the plan is the default one to
    the bit (so is ``evade="speed"``'s), and on one with movers each predicted disc is wider by ``mover_clearance - clearance``."""
    from csaot_dist.env.corner_follower import CornerFollower

    env = TrackingEnv("SharpLoop", frame_size=(16, 16))  # static obstacles, no movers
    plain, wide, speed = (
        CornerFollower.for_map(env.map_spec, 1.0, **kw) for kw in ({}, {"mover_clearance": 2.0}, {"evade": "speed"})
    )
    obs, info = env.reset(seed=1)
    for _ in range(8):
        action = plain.act(obs, info)
        np.testing.assert_array_equal(wide.act(obs, info), action)
        np.testing.assert_array_equal(speed.act(obs, info), action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    complex_env = TrackingEnv("Complex", frame_size=(16, 16))
    spec = complex_env.map_spec
    complex_env.close()
    radii = {
        mc: [r for _, r in CornerFollower.for_map(spec, 1.0, mover_clearance=mc)._predict_movers(0.0, 3)]
        for mc in (None, 1.5)
    }
    np.testing.assert_allclose(np.array(radii[1.5]) - np.array(radii[None]), 0.9)
    with pytest.raises(ValueError, match="mover_clearance must be >= 0"):
        CornerFollower.for_map(spec, 1.0, mover_clearance=-0.1)


def test_a_corner_teacher_that_evades_by_speed_keeps_its_blind_twins_steering():
    """``CornerFollower(evade="speed")`` (``agents.teacher.evade``): on encounter starts it answers the mover by
    braking or waiting, its steering that of its mover-blind twin on most steps where the movers change its label
    (the cheapest plan, ``evade="any"``, swerves on nearly all), and it still never hits the mover."""
    from csaot_dist.config import RouteStart
    from csaot_dist.env.corner_follower import CornerFollower

    env = TrackingEnv(
        "Complex",
        frame_size=(16, 16),
        start_jitter=0.0,
        route_start=RouteStart(probability=1.0, encounter=1.0, encounter_lead=(4.0, 8.0)),
    )
    same_steer: dict[str, list[bool]] = {"any": [], "speed": []}
    for seed in range(6):
        for evade, out in same_steer.items():
            ctl = CornerFollower.for_map(env.map_spec, 1.0, evade=evade)
            obs, info = env.reset(seed=seed)
            for _ in range(int(info["episode_params"]["encounter"]["lead"]) + 4):
                action, blind = ctl.act_and_blind(obs, info)
                if np.abs(action - blind).max() > 0.2:  # agents.teacher.evasion_gap's default
                    out.append(bool(action[1] == blind[1]))
                obs, _, terminated, truncated, info = env.step(action)
                assert not info["collision"], (seed, evade)
                if terminated or truncated:
                    break
    env.close()
    assert len(same_steer["speed"]) >= 5, same_steer
    # (12 seeds: 57 % of 28 such steps against 8 % of 24; a swerve only where no speed clears the mover)
    assert np.mean(same_steer["speed"]) >= 0.5 and np.mean(same_steer["speed"]) > np.mean(same_steer["any"]) + 0.3
    with pytest.raises(ValueError, match="evade must be one of any, speed"):
        CornerFollower.for_map(env.map_spec, 1.0, evade="swerve")


def test_the_corner_teachers_mover_blind_plan_is_a_blind_copys_to_the_bit():
    """``CornerFollower.act_and_blind`` (``agents.teacher.evasion_weight``'s labels): its action is ``act``'s,
    and its blind one is what a ``movers="none"`` copy that followed the same states takes, bit for bit, along
    encounter episodes on Complex, where the two differ on some steps (the movers change the plan)."""
    import copy

    from csaot_dist.config import RouteStart
    from csaot_dist.env.corner_follower import CornerFollower

    env = TrackingEnv(
        "Complex",
        frame_size=(16, 16),
        start_jitter=0.0,
        route_start=RouteStart(probability=1.0, encounter=1.0, encounter_lead=(4.0, 8.0)),
    )
    parted = 0
    for seed in range(3):
        teacher, both = (CornerFollower.for_map(env.map_spec, 1.0) for _ in range(2))
        blind = copy.copy(teacher)
        blind.movers = "none"
        obs, info = env.reset(seed=seed)
        for _ in range(12):
            action, blind_action = both.act_and_blind(obs, info)
            np.testing.assert_array_equal(action, teacher.act(obs, info))
            np.testing.assert_array_equal(blind_action, blind.act(obs, info))
            parted += int(np.abs(action - blind_action).max() > 0.2)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
    assert parted > 0, "the movers never changed the plan: the test shows nothing"
    env.close()
