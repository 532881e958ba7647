"""Observation and per-role action spaces: the contract between the env and the agents.

The env fills these; the agents size their networks from them. Bounds follow the paper: navigation
(acceleration m/s², steering rad) in [-0.5, 0.5]; detection bbox (x_l, y_l, x_r, y_r) and movement
centre (x_c, y_c) in normalised image coordinates [0, 1]; obstacle distance in [0, lidar range].
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from csaot_dist.methods import FIRST_LAYER, ROLES  # noqa: F401  (the agents of the PettingZoo face)

NAV_BOUND = 0.5


def observation_space(
    frame_size: tuple[int, int] = (84, 84),
    max_speed: float = 8.0,
    lidar_rays: int | None = None,
    lidar_rate: bool = False,
) -> spaces.Dict:
    """``lidar_rays``: also the LIDAR scan (``EnvConfig.lidar_observation``), each ray's range / lidar range;
    ``lidar_rate``: also its change since the last step (``EnvConfig.lidar_rate``)."""
    h, w = frame_size
    extra = {} if lidar_rays is None else {"lidar": spaces.Box(0.0, 1.0, shape=(lidar_rays,), dtype=np.float32)}
    if lidar_rate:
        if lidar_rays is None:
            raise ValueError("lidar_rate needs lidar_rays (the rate is the scan's change)")
        extra["lidar_rate"] = spaces.Box(-1.0, 1.0, shape=(lidar_rays,), dtype=np.float32)
    return spaces.Dict(
        {
            "frame": spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8),
            # Signed forward speed of the tracker (negative = reversing), m/s.
            "speed": spaces.Box(-max_speed, max_speed, shape=(1,), dtype=np.float32),
            # The acceleration command in force (the last navigation action's first entry), m/s².
            "acceleration": spaces.Box(-NAV_BOUND, NAV_BOUND, shape=(1,), dtype=np.float32),
            # The steering angle in force (the last navigation action's second entry), rad.
            "steering": spaces.Box(-NAV_BOUND, NAV_BOUND, shape=(1,), dtype=np.float32),
            **extra,
        }
    )


def action_space(role: str, lidar_range: float = 20.0) -> spaces.Box:
    if role == "detection":
        return spaces.Box(0.0, 1.0, shape=(4,), dtype=np.float32)
    if role == "movement":
        return spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
    if role == "obstacle":
        return spaces.Box(0.0, float(lidar_range), shape=(1,), dtype=np.float32)
    if role == "navigation":
        return spaces.Box(-NAV_BOUND, NAV_BOUND, shape=(2,), dtype=np.float32)
    raise KeyError(f"unknown role {role!r}; roles are {', '.join(ROLES)}")
