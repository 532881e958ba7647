"""The PettingZoo ``ParallelEnv`` face: the four CSAOT roles acting on one tracking world.

Every role sees the same observation (the paper's "unified observation"); the dict is shared by the
four agents of a step, not copied, so treat it as read-only. Only the navigation action moves the
tracker. Rewards: detection ``IoU·λ_detect``, movement ``−Manhattan·λ_movement``, obstacle
``−|a − d|·λ_obstacle`` (see ``rewards``), navigation the global reward. All agents end together.

The first layer's task rewards score each prediction against the ground truth of the frame it was
made from (the observation handed out by the previous ``reset``/``step``), not the frame after the
step: the box in the next frame also depends on navigation's action, and under a random policy two
consecutive true boxes overlap with an IoU of only ~0.3, which would cap what detection can earn.

``infos[agent]`` is one dict shared by the four agents: the ``TrackingEnv`` info keys (of the new
frame) plus ``actions`` (each role's action as taken, float32 arrays, for logging), ``task_rewards``
(the first-layer rewards) and ``scored_truth`` (the ground truth they were scored against).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces as gspaces
from pettingzoo import ParallelEnv

from csaot_dist.config import EnvConfig
from csaot_dist.env import rewards
from csaot_dist.env.maps import MapSpec
from csaot_dist.env.spaces import FIRST_LAYER, ROLES, action_space
from csaot_dist.env.tracking_env import TrackingEnv


class TrackingParallelEnv(ParallelEnv):
    # v1: the first layer's task rewards score the frame the prediction was made from (v0: the next frame).
    # The Gymnasium face (csaot/Tracking-v0) is unchanged: same observations, actions, global reward.
    metadata = {"name": "csaot_tracking_v1", "render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self,
        map: str | Path | MapSpec | None = None,
        config: EnvConfig | None = None,
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        self.env = TrackingEnv(map, config, render_mode, **options)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.env.metadata["render_fps"]}
        self.possible_agents = list(ROLES)
        self.agents: list[str] = []
        self._obs_space = self.env.observation_space
        self._act_spaces = {r: action_space(r, self.env.config.lidar_range) for r in ROLES}
        self.observation_spaces = dict.fromkeys(ROLES, self._obs_space)
        self.action_spaces = dict(self._act_spaces)

    def observation_space(self, agent: str) -> gspaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> gspaces.Space:
        return self._act_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """Start an episode (``seed`` as ``TrackingEnv.reset``; ``options`` is unused)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.agents = list(ROLES)
        self._truth = self._truth_of(info)
        return dict.fromkeys(ROLES, obs), dict.fromkeys(ROLES, info)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("the episode is over; call reset()")
        missing = [r for r in ROLES if r not in actions]
        if missing:
            raise KeyError(f"actions missing for {', '.join(missing)}; every role acts every step")
        taken = {r: self._check(r, actions[r]) for r in FIRST_LAYER}
        obs, reward, terminated, truncated, info = self.env.step(actions["navigation"])
        taken["navigation"] = np.array(self.env.check_action(actions["navigation"]), dtype=np.float32)

        lam = self.env.config.reward
        seen = self._truth  # the ground truth of the frame the first layer predicted from
        true_box = seen["target_bbox"] if seen["target_visible"] else None
        task = {
            "detection": rewards.detection_reward(taken["detection"].tolist(), true_box, lam.detect),
            "movement": rewards.movement_reward(taken["movement"].tolist(), true_box, lam.movement),
            "obstacle": rewards.obstacle_reward(float(taken["obstacle"][0]), seen["obstacle_distance"], lam.obstacle),
        }
        info["actions"] = taken
        info["task_rewards"] = dict(task)
        info["scored_truth"] = seen
        self._truth = self._truth_of(info)
        agents = self.agents
        if terminated or truncated:
            self.agents = []
        return (
            dict.fromkeys(agents, obs),
            {**task, "navigation": reward},
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            dict.fromkeys(agents, info),
        )

    @staticmethod
    def _truth_of(info: dict[str, Any]) -> dict[str, Any]:
        return {
            "target_bbox": np.array(info["target_bbox"], np.float32, copy=True),
            "target_visible": bool(info["target_visible"]),
            "obstacle_distance": float(info["obstacle_distance"]),
        }

    def _check(self, role: str, action: Any) -> np.ndarray:
        """A first-layer action as float32 of its space's shape, finite, clipped to the bounds."""
        space = self._act_spaces[role]
        a = np.asarray(action, dtype=np.float32)
        if a.shape != space.shape:
            raise ValueError(f"{role} action must have shape {space.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{role} action must be finite, got {a.tolist()}")
        return np.clip(a, space.low, space.high)

    def render(self) -> np.ndarray | None:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def parallel_env(map: str | Path | MapSpec | None = None, **options: Any) -> TrackingParallelEnv:
    """``TrackingParallelEnv(map, **options)``; options are ``config``, ``render_mode`` or EnvConfig fields."""
    return TrackingParallelEnv(map, **options)
