"""The env face a method trains and is evaluated on, shared by the sampler and the evaluation jobs.

CSAOT steps the PettingZoo env (four roles, each its own reward); SingleAgent the Gymnasium env
(navigation only, the global reward). Both are reduced to one observation (all roles see the same),
a reward per role, the episode flags and the ground-truth info.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from csaot_dist.config import Config
from csaot_dist.env.maps import MapSpec


def train_map_pool(cfg: Config) -> list[str]:
    """Every map a run trains on: ``runtime.train_maps`` (default ``[env.map]``) then references to the
    generated ``runtime.procedural_train`` maps."""
    from csaot_dist.env.procedural import procedural_pool

    p = cfg.runtime.procedural_train
    return [*(cfg.runtime.train_maps or [cfg.env.map]), *procedural_pool(p.count, p.seed, p.difficulty)]


class MethodEnv:
    def __init__(self, cfg: Config, map: str | Path | MapSpec, render_mode: str | None = None) -> None:
        from csaot_dist.env import TrackingEnv, parallel_env

        self.csaot = cfg.agents.base_method == "csaot"
        self.task_rewards = cfg.agents.task_rewards
        self.lidar_range = cfg.env.lidar_range
        if self.csaot:
            self.env = parallel_env(map=map, config=cfg.env, render_mode=render_mode)
            self.spec: MapSpec = self.env.env.map_spec
        else:
            self.env = TrackingEnv(map=map, config=cfg.env, render_mode=render_mode)
            self.spec = self.env.map_spec
        self.map_name = self.spec.name  # metrics use the map's own name, also for a spec given by path

    def reset(self, seed: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        return (obs["navigation"], info["navigation"]) if self.csaot else (obs, info)

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray] | None, dict[str, float], bool, bool, dict[str, Any]]:
        """Returns (observation, reward per role, terminated, truncated, info)."""
        if self.csaot:
            obs, rew, term, trunc, infos = self.env.step(actions)
            rewards = {r: float(v) for r, v in rew.items()}
            if not self.task_rewards:  # ablation: the first layer learns from the global reward too
                rewards = {r: rewards["navigation"] for r in rewards}
            return (
                obs.get("navigation"),
                rewards,
                bool(term["navigation"]),
                bool(trunc["navigation"]),
                infos["navigation"],
            )
        obs, r, term, trunc, info = self.env.step(actions["navigation"])
        return obs, {"navigation": float(r)}, bool(term), bool(trunc), info

    def render(self) -> np.ndarray:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


class MapPool:
    """The maps a sampler's envs play: ``maps`` (default: ``train_map_pool``, the generated maps last) and
    each one's loaded spec (a generated map costs ~0.1 s to build, so each is built once). Up to one map
    per env, each env keeps its map (``drawing`` False); with more maps than envs each env draws the map of
    its next episode (``draw``), a generated one with probability ``runtime.procedural_train.share``."""

    def __init__(self, cfg: Config, maps: list[str] | None = None) -> None:
        self.names = list(maps or train_map_pool(cfg))
        self.share = cfg.runtime.procedural_train.share
        self._generated = 0 if maps else cfg.runtime.procedural_train.count  # the pool's last entries
        self.drawing = len(self.names) > cfg.runtime.envs_per_worker
        self._specs: dict[str, MapSpec] = {}

    def draw(self, rng: np.random.Generator) -> str:
        split = len(self.names) - self._generated
        named, generated = self.names[:split], self.names[split:]
        if self.share is None or not named or not generated:
            return self.names[int(rng.integers(len(self.names)))]
        group = generated if rng.random() < self.share else named
        return group[int(rng.integers(len(group)))]

    def spec(self, source: str) -> MapSpec:
        if source not in self._specs:
            from csaot_dist.env.maps import load_map

            self._specs[source] = load_map(source)
        return self._specs[source]
