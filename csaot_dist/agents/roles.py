"""The roles' interface: which roles a method has, what each reads beside the frame (navigation: the first
layer's estimates), and the observation vector every role sees."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from csaot_dist.methods import FIRST_LAYER, METHODS

NAVIGATION_EXTRA_DIM = 8  # detection bbox 4 + movement centre 2 + obstacle distance / lidar_range 1 + visible 1
LSTMState = tuple[torch.Tensor, torch.Tensor]  # (h, c), each [B, L]


def base_method(method: str) -> str:
    """``csaot`` or ``single``: the role layout of a method (``csaot-gt`` has CSAOT's roles)."""
    return METHODS[method].layout


def roles_for(method: str) -> tuple[str, ...]:
    """The roles of ``method``, one learner each (``methods.METHODS``); KeyError for an unknown one."""
    if method not in METHODS:
        raise KeyError(f"no learner roles for unknown method {method!r}; methods are {', '.join(METHODS)}")
    return METHODS[method].roles


def extra_dim(role: str, method: str) -> int:
    """Size of a role's extra input: the first layer's estimates for CSAOT navigation, else 0."""
    if role not in roles_for(method):
        raise KeyError(f"role {role!r} is not part of method {method!r}; its roles are {roles_for(method)}")
    return NAVIGATION_EXTRA_DIM if (base_method(method) == "csaot" and role == "navigation") else 0


def obs_vector(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The non-image observation as float32 [3] (speed, acceleration, steering), as fragments store it."""
    return np.concatenate(
        [np.asarray(obs[k], dtype=np.float32).reshape(1) for k in ("speed", "acceleration", "steering")]
    )


def navigation_extra(estimates: dict[str, np.ndarray], visible: float, lidar_range: float) -> np.ndarray:
    """The navigation agent's view of the first layer: the estimated bbox and centre (in [0, 1]), the
    estimated distance / range, and the target-visible estimate in [0, 1]."""
    missing = [r for r in FIRST_LAYER if r not in estimates]
    if missing:
        raise KeyError(f"navigation needs the first-layer estimates of this step; missing {missing}")
    return np.concatenate(
        [
            np.asarray(estimates["detection"], np.float32).reshape(4),
            np.asarray(estimates["movement"], np.float32).reshape(2),
            np.asarray(estimates["obstacle"], np.float32).reshape(1) / np.float32(lidar_range),
            np.asarray([visible], np.float32),
        ]
    ).astype(np.float32)


def box_visible(box: np.ndarray) -> float:
    """The paper-faithful visible estimate from a predicted box alone: 1 if it has positive area."""
    return float(box[2] > box[0] and box[3] > box[1])


@dataclass
class StepOutput:
    alpha: torch.Tensor  # [B, A]
    beta: torch.Tensor  # [B, A]
    value: torch.Tensor  # [B]
    state: LSTMState  # state after this step
    experts: torch.Tensor | None  # [B, K] chosen experts (None without MoP)
    visibility: torch.Tensor | None = None  # [B] logit of "target visible" (supervised detection only)


@dataclass
class EvalOutput:
    logprob: torch.Tensor  # [B, T] log π_θ(action) in env units
    entropy: torch.Tensor  # [B, T]
    value: torch.Tensor  # [B, T]
    load_balance_loss: torch.Tensor  # scalar (0 unless noisy gate in training mode)
    experts: torch.Tensor | None  # [B, T, K] chosen experts (None without MoP)
    mean: torch.Tensor  # [B, T, A] the Beta means in env units (the supervised estimate)
    visibility: torch.Tensor | None  # [B, T] visibility logit (supervised detection only)
    alpha: torch.Tensor | None = None  # [B, T, A] the policy's Beta parameters
    beta: torch.Tensor | None = None
    core: torch.Tensor | None = None  # [B, T, C] memory output, and the MLP's input [B, T, D]: what an
    inputs: torch.Tensor | None = None  # AGAC adversary reads (detached there)
