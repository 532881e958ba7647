"""``TrackingEnv``: the single-agent Gymnasium face of the tracking world (``csaot/Tracking-v0``)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from pydantic import ValidationError

from csaot_dist.config import ConfigError, EnvConfig, format_validation_error
from csaot_dist.env import rewards, spaces
from csaot_dist.env.maps import MapSpec, load_map
from csaot_dist.env.world import Sensed, World


def make_config(config: EnvConfig | None, options: dict[str, Any]) -> EnvConfig:
    """``config`` (or the defaults) with EnvConfig field overrides; unknown names fail by name."""
    base = config or EnvConfig()
    unknown = sorted(set(options) - set(EnvConfig.model_fields))
    if unknown:
        raise TypeError(
            f"unknown TrackingEnv option(s) {', '.join(unknown)}; options are EnvConfig fields: "
            f"{', '.join(sorted(EnvConfig.model_fields))}"
        )
    try:
        cfg = EnvConfig.model_validate({**base.model_dump(), **options})
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, "invalid env option(s):", prefix="env.")) from None
    if min(cfg.frame_size) < 1 or min(cfg.render_size) < 1:
        raise ConfigError(f"env.frame_size {cfg.frame_size} and env.render_size {cfg.render_size} must be positive")
    return cfg


class TrackingEnv(gym.Env):
    """Active object tracking: keep the red target car in the blue tracker's forward camera.

    Args:
        map: a shipped map name (``SingleTurn``, ``SimpleLoop``, ``SharpLoop``, ``Complex``), a path
            to a map-spec YAML, or a ``MapSpec``. Overrides ``config.map``.
        config: an ``EnvConfig``; defaults when None.
        render_mode: None or ``"rgb_array"`` (a chase view from behind and above the tracker,
            ``config.render_size``).
        **options: ``EnvConfig`` field overrides, e.g. ``frame_size=(64, 64)``, ``renderer="egl"``.

    Action: ``Box(-0.5, 0.5, (2,))`` = (acceleration m/s², steering rad) as in the paper. The
    acceleration integrates into the signed forward speed (negative drives backwards), capped at
    ``±max_speed``; steering is the front-wheel angle, **positive = right turn, negative = left** (the
    paper's convention), held for the whole ``control_period``. Out-of-range finite actions are
    clipped to the bounds; non-finite or wrongly shaped actions raise ``ValueError``.

    Observation: ``spaces.observation_space(frame_size, max_speed)``: the camera frame, the speed,
    and the acceleration and steering commands in force (zeros after reset); with
    ``EnvConfig.lidar_observation`` also ``lidar``, the scan (each ray's range / ``lidar_range``), and with
    ``EnvConfig.lidar_rate`` ``lidar_rate``, the scan's change since the last step.

    Reward: the paper's global reward, see ``rewards.global_terms``; ``RewardConfig.collision``
    (−50) on a colliding step; ``RewardConfig.lost_end`` (−40) added on the step that ends the episode
    for a lost target.

    Episode end (terminated): a collision; the target out of frame ``RewardConfig.lost_patience`` (3)
    steps in a row; or the cumulative reward <= the map's ``min_cumulative_reward``. Truncated:
    ``max_episode_length`` steps.

    ``info`` (from reset and every step; fresh objects each call):
        ``target_bbox`` np.float32[4] normalised (x_l, y_l, x_r, y_r), zeros when not visible;
        ``target_visible`` bool; ``obstacle_distance`` float, nearest LIDAR hit (m, ``lidar_range`` if
        none; the target counts as an obstacle); ``dynamic_obstacles_in_view`` bool[n], per dynamic
        obstacle (map order), whether the frame shows any of its pixels; ``dynamic_obstacles_bbox``
        np.float32[4], the normalised box around all their pixels (zeros when none shows);
        ``dynamic_obstacles_state`` np.float32[n, 4], each one's x, y, heading (direction of travel) and
        speed (m/s), privileged; ``collision`` bool; ``collided_with`` str, on a collision what the
        tracker touches (``mover``, ``static``, ``target``, several joined by ``+``), else empty;
        ``target_distance`` float,
        centre to centre (m); ``tracker_pose``, ``target_pose`` np.float32[3] (x, y, yaw),
        privileged, for scripted controllers; ``episode_length`` int; ``cumulative_reward`` float;
        ``reward_terms`` dict of the global reward's components (``track nav move steer diff lost``,
        plus ``lost_end`` on the step a lost target ends the episode, and ``collision`` on a crash,
        which replaces the sum); ``map`` str. From reset only: ``episode_params``, what the reset drew
        (``start_jitter`` [dx, dy, dyaw], ``target_speed_scale``, ``target_speed`` m/s, ``start_along``,
        ``start_across`` m, ``obstacle_phase`` m per dynamic obstacle; see ``EnvConfig.randomize``).

    ``timings``: cumulative wall seconds in physics, rendering and LIDAR and the step count since
    construction (an attribute, so that ``info`` stays deterministic).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}
    # Set in __init__ (narrower than gym.Env's Space annotations; for the type checker only).
    observation_space: gym.spaces.Dict
    action_space: gym.spaces.Box

    def __init__(
        self,
        map: str | Path | MapSpec | None = None,
        config: EnvConfig | None = None,
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use None or 'rgb_array'")
        self.config = make_config(config, options)
        self.map_spec = load_map(map if map is not None else self.config.map)
        self.render_mode = render_mode
        # One frame per decision step, so recordings play in simulated time.
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.config.control_period}
        self.observation_space = spaces.observation_space(
            self.config.frame_size,
            self.config.max_speed,
            self.config.lidar_rays if self.config.lidar_observation else None,
            self.config.lidar_rate,
        )
        self.action_space = spaces.action_space("navigation", self.config.lidar_range)
        self.world = World(self.map_spec, self.config)
        self.renderer = self.world.renderer  # the one in use: "tiny" or "egl"
        self._sensed: Sensed | None = None
        self._last_scan: np.ndarray | None = None  # the scan one step back (EnvConfig.lidar_rate)
        self._accel = self._steer = 0.0
        self._length, self._return, self._lost_steps = 0, 0.0, 0

    @property
    def timings(self) -> dict[str, float]:
        return dict(self.world.timings)

    @property
    def sensed(self) -> Sensed:
        """The last step's sensors and ground truth (after ``reset``)."""
        if self._sensed is None:
            raise RuntimeError("call reset() before step()")
        return self._sensed

    # --------------------------------------------------------------------------------------- API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; ``seed`` seeds the tracker's start jitter and ``config.randomize``'s draws.
        ``options`` is unused."""
        super().reset(seed=seed)
        self._accel = self._steer = 0.0
        self._length, self._return, self._lost_steps = 0, 0.0, 0
        self._sensed = self.world.reset(self.np_random)
        self._last_scan = self._sensed.lidar
        info = self._info({})
        info["episode_params"] = copy.deepcopy(self.world.episode_params)
        return self._observation(), info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        sensed = self.sensed
        accel, steer = self.check_action(action)
        speed_before, prev_accel = sensed.tracker_speed, self._accel
        self._accel, self._steer = accel, steer
        self._last_scan = sensed.lidar
        self._sensed = sensed = self.world.step(accel, -steer)  # world steering is + = left
        rcfg = self.config.reward
        self._lost_steps = 0 if sensed.bbox is not None else self._lost_steps + 1
        lost_end = None
        if sensed.collision:
            terms = {"collision": rcfg.collision}
        else:
            terms = rewards.global_terms(sensed.bbox, speed_before, accel, prev_accel, steer, rcfg)
            lost_end = rewards.lost_end_reward(self._lost_steps, rcfg.lost_patience, rcfg.lost_end)
            if lost_end is not None:
                terms["lost_end"] = lost_end
        reward = float(sum(terms.values()))
        self._length += 1
        self._return += reward
        terminated = sensed.collision or lost_end is not None or self._return <= self.map_spec.min_cumulative_reward
        truncated = not terminated and self._length >= self.map_spec.max_episode_length
        return self._observation(), reward, terminated, truncated, self._info(terms)

    def check_action(self, action: Any) -> tuple[float, float]:
        """(acceleration, steering) from a navigation action: shape (2,), finite, clipped to ±0.5."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"navigation action must have shape (2,) = (acceleration, steering), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"navigation action must be finite, got {a.tolist()}")
        lo, hi = float(self.action_space.low[0]), float(self.action_space.high[0])
        return min(max(float(a[0]), lo), hi), min(max(float(a[1]), lo), hi)

    def render(self) -> np.ndarray | None:  # type: ignore[override]  # gymnasium's RenderFrame is a TypeVar
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        return self.world.render_chase()

    def close(self) -> None:
        self.world.close()
        super().close()

    # ----------------------------------------------------------------------------------- helpers
    def _observation(self) -> dict[str, np.ndarray]:
        s = self.sensed
        obs = {
            "frame": s.frame,
            "speed": np.array([s.tracker_speed], dtype=np.float32),
            "acceleration": np.array([self._accel], dtype=np.float32),
            "steering": np.array([self._steer], dtype=np.float32),
        }
        if self.config.lidar_observation:
            lidar, last_scan = s.lidar, self._last_scan
            assert lidar is not None  # World always scans (Sensed.lidar is None only when built by hand)
            obs["lidar"] = lidar.copy()
            if self.config.lidar_rate:
                assert last_scan is not None  # the previous step's (or the reset's) scan
                obs["lidar_rate"] = (lidar - last_scan).astype(np.float32)
        return obs

    def _info(self, terms: dict[str, float]) -> dict[str, Any]:
        s = self.sensed
        return {
            "target_bbox": s.bbox.copy() if s.bbox is not None else np.zeros(4, dtype=np.float32),
            "target_visible": s.bbox is not None,
            "obstacle_distance": s.obstacle_distance,
            "dynamic_obstacles_in_view": np.array(s.dynamic_in_view, dtype=bool),
            "dynamic_obstacles_bbox": (
                s.dynamic_bbox.copy() if s.dynamic_bbox is not None else np.zeros(4, dtype=np.float32)
            ),
            "dynamic_obstacles_state": np.array(s.dynamic_state, dtype=np.float32).reshape(-1, 4),
            "collision": s.collision,
            "collided_with": "+".join(s.collided_with),
            "target_distance": s.target_distance,
            "lost_steps": self._lost_steps,
            "tracker_pose": np.array([s.tracker.x, s.tracker.y, s.tracker.yaw], dtype=np.float32),
            "target_pose": np.array([s.target.x, s.target.y, s.target.yaw], dtype=np.float32),
            "episode_length": self._length,
            "cumulative_reward": self._return,
            "reward_terms": dict(terms),
            "map": self.map_spec.name,
        }
