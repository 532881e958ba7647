"""agents.mover_tracker: odometry against the env's own pose change, the detector and the tracker on synthetic scans
of a static world with moving disks (hand-placed, so the truth is exact), and the target's centre from its image box
in the env."""

import math

import numpy as np
import pytest

from csaot_dist.agents.mover_tracker import (
    MoverTracker,
    MoverTrackerParams,
    compose,
    odometry,
    relative,
    target_from_view,
)

RAYS, RANGE = 180, 20.0


def scan_of(pose, disks):
    """A 2-D LIDAR scan (ranges / RANGE) from ``pose`` (x, y, yaw) of circles (cx, cy, r): the analytic ray-circle
    intersection, RAYS rays from the car's heading counter-clockwise, as env.lidar."""
    ang = pose[2] + np.linspace(0.0, 2 * np.pi, RAYS, endpoint=False)
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    best = np.full(RAYS, RANGE)
    for cx, cy, r in disks:
        o = np.array([pose[0] - cx, pose[1] - cy])
        b = d @ o
        disc = b**2 - (o @ o - r * r)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        hit = (disc > 0) & (t > 0)
        best = np.where(hit & (t < best), t, best)
    return np.minimum(best / RANGE, 1.0)


def to_car(pose, x, y):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([c * (x - pose[0]) + s * (y - pose[1]), -s * (x - pose[0]) + c * (y - pose[1])])


# a corridor of pillars along y = ±6, every 2 m: the static world
PILLARS = [(float(x), side * 6.0, 0.5) for x in range(-10, 60, 2) for side in (-1, 1)]


def drive(mover_at, steps=14, speed=3.0, turn=0.01, params=None, target_at=None):
    """The car drives along the corridor at ``speed`` m/step turning ``turn`` rad/step; ``mover_at(k)`` is the
    mover's (x, y) at step k or None. Yields (estimate, truth position and velocity in the car's frame or None)."""
    tracker = MoverTracker(RAYS, RANGE, 1.0, params)
    pose, prev = np.zeros(3), None
    for k in range(steps):
        disks = list(PILLARS)
        m = mover_at(k)
        if m is not None:
            disks.append((m[0], m[1], 0.4))
        target = None
        if target_at is not None:
            t = target_at(k)
            disks.append((t[0], t[1], 0.9))
            target = to_car(pose, *t)
        delta = None if prev is None else relative(prev, pose)
        est = tracker.step(scan_of(pose, disks), delta, target)
        truth = None
        if m is not None and mover_at(k + 1) is not None:
            w = np.subtract(mover_at(k + 1), m)  # world displacement over the step: its velocity (1 s steps)
            c, s = math.cos(pose[2]), math.sin(pose[2])
            truth = (to_car(pose, *m), np.array([c * w[0] + s * w[1], -s * w[0] + c * w[1]]))
        yield est, truth
        prev = pose
        pose = compose(pose, np.array([speed, 0.0, turn]))


def test_a_static_world_reports_no_mover_while_the_car_drives_and_turns():
    assert all(est[4] == 0 for est, _ in drive(lambda k: None, steps=16))


def test_a_crossing_mover_is_found_where_it_is_with_its_velocity():
    """A mover crossing the corridor 14 m ahead at 1.2 m/s: once within 12 m and seen for two steps, the estimate is
    within 0.6 m of its centre (the scan sees its near face, 0.4 m from the centre), its velocity within 0.6 m/s (the
    face the scan sees shifts as the car closes in) and its crossing speed within 0.3 m/s."""
    seen = 0
    for est, truth in drive(lambda k: (14.0, -4.0 + 1.2 * k) if k < 8 else None, steps=8):
        if truth is None or np.hypot(*truth[0]) >= 12:
            continue
        seen += 1
        if seen >= 3:
            assert est[4] == 1
            assert np.hypot(*(est[:2] - truth[0])) < 0.6
            assert np.hypot(*(est[2:4] - truth[1])) < 0.6
            assert abs(est[3] - truth[1][1]) < 0.3
    assert seen >= 3


def test_a_mover_walking_away_along_a_ray_is_found_by_its_vanished_points():
    """The car stands; the mover walks straight away from it: each scan's hit lies behind the last one's, never in
    old free space, so only the vanish rule finds it."""
    away = lambda k: (3.0 + 1.0 * k, 0.0)  # noqa: E731
    found = [est[4] for est, _ in drive(away, steps=6, speed=0.0, turn=0.0)]
    assert all(found[2:])
    params = MoverTrackerParams(vanish_link=0.0, coast=0)
    assert not any(est[4] for est, _ in drive(away, steps=6, speed=0.0, turn=0.0, params=params))


def test_points_around_the_target_are_not_a_mover():
    """The target car moves too: a moving disk at the target's given centre is dropped, the same disk elsewhere
    reported."""
    target = lambda k: (10.0 + 3.0 * k, -2.0 + 0.7 * k)  # noqa: E731  # the target drives ahead, changing lanes
    assert not any(e[4] for e, _ in drive(lambda k: None, steps=8, target_at=target))
    # without its centre the tracker takes it for a mover
    tracker = MoverTracker(RAYS, RANGE, 1.0)
    pose, prev, reported = np.zeros(3), None, []
    for k in range(6):
        delta = None if prev is None else relative(prev, pose)
        reported.append(tracker.step(scan_of(pose, PILLARS + [(*target(k), 0.9)]), delta, None)[4])
        prev, pose = pose, compose(pose, np.array([3.0, 0.0, 0.0]))
    assert any(reported)


def test_a_scan_of_another_size_is_refused():
    with pytest.raises(ValueError, match="36 rays, built for 180"):
        MoverTracker(RAYS, RANGE, 1.0).step(np.ones(36), None, None)


def test_odometry_is_the_envs_pose_change():
    """The car's observed speed before a step and its acceleration and steering after it give the step's pose change
    through the kinematic model, as the env moved it (random gentle actions, until a contact)."""
    from csaot_dist.env import TrackingEnv
    from csaot_dist.env.vehicles import WHEELBASE

    env = TrackingEnv("SingleTurn")
    cfg = env.config
    obs, info = env.reset(seed=3)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(12):
        speed, pose = float(obs["speed"][0]), np.asarray(info["tracker_pose"], np.float64)
        obs, _, term, trunc, info = env.step(rng.uniform([-0.3, -0.08], [0.3, 0.08]).astype(np.float32))
        if info["collision"]:
            break
        delta = odometry(
            speed, float(obs["acceleration"][0]), float(obs["steering"][0]), control_period=cfg.control_period,
            physics_hz=cfg.physics_hz, max_speed=cfg.max_speed, wheelbase=WHEELBASE,
        )  # fmt: skip
        true = relative(pose, np.asarray(info["tracker_pose"], np.float64))
        true[2] = (true[2] + math.pi) % (2 * math.pi) - math.pi
        assert delta[:2] == pytest.approx(true[:2], abs=2e-3)
        assert delta[2] == pytest.approx(true[2], abs=1e-3)
        checked += 1
        if term or trunc:
            break
    env.close()
    assert checked >= 5


def test_the_targets_centre_from_its_image_box_and_the_scan():
    """Straight ahead at 6 m (the env's start): the box's columns and the scan's nearest hit between them place the
    target's centre within 0.3 m; with no hit inside the box's bearings there is no answer."""
    from csaot_dist.env import TrackingEnv
    from csaot_dist.env.vehicles import LENGTH

    env = TrackingEnv("SingleTurn", start_jitter=0.0, lidar_observation=True, lidar_rays=RAYS)
    obs, info = env.reset(seed=0)
    cfg = env.config
    h, w = cfg.frame_size
    view = {"fov_deg": cfg.camera_fov, "aspect": w / h, "eye_ahead": LENGTH / 2 + 0.1}
    centre = target_from_view(np.asarray(info["target_bbox"]), np.asarray(obs["lidar"]), cfg.lidar_range, **view)
    truth = relative(np.asarray(info["tracker_pose"], np.float64), np.asarray(info["target_pose"], np.float64))
    env.close()
    assert centre is not None and np.hypot(*(centre - truth[:2])) < 0.3
    assert target_from_view(np.asarray(info["target_bbox"]), np.ones(RAYS), cfg.lidar_range, **view) is None
