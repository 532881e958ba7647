"""What the reference trainers (rllib.py, cleanrl.py) share: the frame-only env they train on.

``FrameOnly`` wraps ``TrackingEnv`` so that its observation is the camera frame alone, as a float32
``Box(0, 1, (H, W, 3))`` (the uint8 frame / 255). The Dict's speed, acceleration and steering entries
are dropped: RLlib's default catalog builds an encoder for a single Box only (a CNN for a 3-D one),
and both references should see the same input. Our own agents see all four entries.
"""

from __future__ import annotations

import argparse
from typing import cast

import gymnasium as gym
import numpy as np


class FrameOnly(gym.ObservationWrapper):
    """TrackingEnv's ``obs["frame"]`` (uint8 H×W×3) as float32 in [0, 1]; the action space is unchanged."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        obs_spaces = cast(gym.spaces.Dict, env.observation_space)  # TrackingEnv's: a Dict of Boxes
        h, w, c = cast(gym.spaces.Box, obs_spaces["frame"]).shape
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(h, w, c), dtype=np.float32)

    def observation(self, observation: dict) -> np.ndarray:
        return frame_only(observation)


def frame_only(observation: dict) -> np.ndarray:
    """TrackingEnv's observation as the references see it: the uint8 frame as float32 in [0, 1]."""
    return np.asarray(observation["frame"], dtype=np.float32) * np.float32(1.0 / 255.0)


def make_tracking_env(map_name: str = "SingleTurn", frame: tuple[int, int] = (64, 64)) -> gym.Env:
    """TrackingEnv on ``map_name`` with ``frame`` = (H, W) camera frames: the env of the bench's raw-env
    row and, wrapped, of both references."""
    import torch

    torch.set_num_threads(1)  # one env per process on a shared machine: no OpenMP spinning
    from csaot_dist.config import EnvConfig
    from csaot_dist.env import TrackingEnv

    return TrackingEnv(map=map_name, config=EnvConfig(map=map_name, frame_size=tuple(frame)))


def make_env(map_name: str = "SingleTurn", frame: tuple[int, int] = (64, 64)) -> gym.Env:
    """``make_tracking_env`` wrapped in ``FrameOnly``: what the references train on."""
    return FrameOnly(make_tracking_env(map_name, frame))


def rllib_env_creator(env_config: dict) -> gym.Env:
    """RLlib's env creator: ``env_config`` = {"map": ..., "frame": [H, W]}."""
    return make_env(env_config["map"], tuple(env_config["frame"]))


def standalone_args(
    doc: str, count_help: str, multi_agent: bool = False, argv: list[str] | None = None
) -> argparse.Namespace:
    """The standalone command line both references take: ``--n`` processes, seconds, warm-up, map, frame."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", "--envs", "--workers", dest="n", type=int, default=1, help=count_help)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--warmup", type=float, default=5.0)
    ap.add_argument("--map", default="SingleTurn")
    ap.add_argument("--frame", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    if multi_agent:
        ap.add_argument(
            "--multi-agent", action="store_true", help="four policies, one per CSAOT role (PettingZoo face)"
        )
    return ap.parse_args(argv)


def rllib_multi_agent_env_creator(env_config: dict):
    """RLlib's creator for the multi-agent reference: the PettingZoo face's four roles as an RLlib
    ``MultiAgentEnv``, each agent seeing the frame alone (as ``FrameOnly``) with its own action space and
    reward (``TrackingParallelEnv``'s task rewards; navigation the global one). Written against RLlib's
    ``MultiAgentEnv`` directly: its PettingZoo wrappers assume one action space for every agent."""
    import torch
    from ray.rllib.env.multi_agent_env import MultiAgentEnv

    from csaot_dist.config import EnvConfig
    from csaot_dist.env.parallel import TrackingParallelEnv
    from csaot_dist.env.spaces import ROLES

    torch.set_num_threads(1)

    class RolesFrameOnly(MultiAgentEnv):
        def __init__(self, config: dict) -> None:
            super().__init__()
            frame = tuple(config["frame"])
            self.par = TrackingParallelEnv(map=config["map"], config=EnvConfig(map=config["map"], frame_size=frame))
            self.agents = self.possible_agents = list(ROLES)
            space = gym.spaces.Box(0.0, 1.0, shape=(*frame, 3), dtype=np.float32)
            self.observation_spaces = dict.fromkeys(ROLES, space)
            self.action_spaces = {r: self.par.action_space(r) for r in ROLES}

        @staticmethod
        def _frames(obs: dict) -> dict:
            return {r: frame_only(o) for r, o in obs.items()}

        def reset(self, *, seed=None, options=None):
            obs, _ = self.par.reset(seed=seed, options=options)
            return self._frames(obs), {r: {} for r in obs}

        def step(self, actions: dict):
            obs, rewards, term, trunc, _ = self.par.step(actions)
            done, cut = any(term.values()), any(trunc.values())  # the roles end together
            return (
                self._frames(obs),
                {r: float(v) for r, v in rewards.items()},
                {**term, "__all__": done},
                {**trunc, "__all__": cut},
                {r: {} for r in obs},
            )

        def close(self) -> None:
            self.par.close()

    return RolesFrameOnly(env_config)
