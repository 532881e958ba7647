"""Ground truth of one frame, as flat float32 vectors: labels for supervised first-layer agents and
the privileged state of an asymmetric critic. Pure functions of a ``TrackingEnv`` info dict.

Neither ever reaches an actor: the paper's agents see only the frame, speed, acceleration and
steering. ``truth_vector`` feeds the supervised losses of ``agents.first_layer=supervised``,
``privileged_vector`` the critic of ``agents.critic.privileged`` (both ``*-gt`` methods only).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

TRUTH_DIM = 6  # box x_l, y_l, x_r, y_r (zeros when not visible), visible, nearest-obstacle distance (m)
PRIVILEGED_BASE_DIM = 11  # what a privileged critic reads by default (agents.critic.movers: false)
MOVER_DIM = 5  # the nearest moving obstacle: position and velocity in the tracker's frame, and whether there is one
PRIVILEGED_DIM = PRIVILEGED_BASE_DIM + MOVER_DIM  # what fragments carry
MOVER_STATE = slice(PRIVILEGED_BASE_DIM, PRIVILEGED_DIM)  # the nearest mover's part: x, y, vx, vy (scaled), present
FIRST_LAYER_STATE = slice(4, 4 + TRUTH_DIM)  # visibility, box, obstacle distance / range: a first layer's targets
REL_SCALE = 20.0  # metres: relative positions are divided by this (about a map's sight range)
SPEED_SCALE = 10.0  # m/s: velocities are divided by this


def truth_vector(info: dict[str, Any]) -> np.ndarray:
    """float32 [6]: the frame's true box, visibility (0/1) and LIDAR nearest distance (m)."""
    box = np.asarray(info["target_bbox"], np.float32).reshape(4)
    visible = bool(info["target_visible"])
    return np.array(
        [*(box if visible else np.zeros(4, np.float32)), float(visible), float(info["obstacle_distance"])], np.float32
    )


def nearest_mover(info: dict[str, Any]) -> tuple[np.ndarray, float] | None:
    """The moving obstacle nearest the tracker (centre to centre): its state row (x, y, heading, speed) and
    its distance (m); None where the map has none (``info["dynamic_obstacles_state"]`` absent or empty)."""
    movers = np.asarray(info.get("dynamic_obstacles_state", ()), np.float64).reshape(-1, 4)
    if not len(movers):
        return None
    x, y = (float(v) for v in info["tracker_pose"][:2])
    dist = np.hypot(movers[:, 0] - x, movers[:, 1] - y)
    k = int(np.argmin(dist))
    return movers[k], float(dist[k])


def mover_state(tracker_pose: Any, mover: Any) -> list[float]:
    """One moving obstacle (its ``dynamic_obstacles_state`` row: x, y, heading, speed) in the tracker's frame, as
    ``privileged_vector``'s mover part: position / REL_SCALE, velocity / SPEED_SCALE, and 1."""
    x, y, yaw = (float(v) for v in tracker_pose)
    mx, my, heading, speed = (float(v) for v in mover)
    c, s = math.cos(yaw), math.sin(yaw)
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)
    return [
        (c * (mx - x) + s * (my - y)) / REL_SCALE,
        (-s * (mx - x) + c * (my - y)) / REL_SCALE,
        (c * vx + s * vy) / SPEED_SCALE,
        (-s * vx + c * vy) / SPEED_SCALE,
        1.0,
    ]


def privileged_vector(info: dict[str, Any], lidar_range: float, max_episode_length: int) -> np.ndarray:
    """float32 [16]: the target's position in the tracker's frame (x ahead, y left, / 20 m), sin and cos
    of its heading relative to the tracker, visibility, true box, obstacle distance / range, and the
    episode's progress (steps so far / max EL: the time left decides how much return is left); then the
    nearest moving obstacle (centre to centre): its position (/ 20 m) and velocity (/ 10 m/s) in the
    tracker's frame and 1, or zeros where the map has none (``info["dynamic_obstacles_state"]`` absent
    or empty). A critic reads the first 11 only unless ``agents.critic.movers``."""
    x, y, yaw = (float(v) for v in info["tracker_pose"])
    tx, ty, tyaw = (float(v) for v in info["target_pose"])
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = tx - x, ty - y
    rel = math.remainder(tyaw - yaw, math.tau)
    t = truth_vector(info)
    near = nearest_mover(info)
    mover = [0.0] * MOVER_DIM if near is None else mover_state((x, y, yaw), near[0])
    return np.array(
        [
            (c * dx + s * dy) / REL_SCALE,
            (-s * dx + c * dy) / REL_SCALE,
            math.sin(rel),
            math.cos(rel),
            t[4],
            *t[:4],
            t[5] / lidar_range,
            float(info["episode_length"]) / max(1, max_episode_length),
            *mover,
        ],
        np.float32,
    )
