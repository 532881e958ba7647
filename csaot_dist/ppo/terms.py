"""The small pieces of the loss and its bookkeeping: running return statistics, linear schedules, a
masked mean, the imitation term's per-step weights and box IoU (the supervised detection's score)."""

from __future__ import annotations

import math

import numpy as np
import torch

from csaot_dist.config import TeacherConfig
from csaot_dist.env.truth import MOVER_STATE, REL_SCALE


class RunningMoments:
    """Running mean and variance of a scalar stream (Chan et al.'s parallel update)."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: np.ndarray) -> None:
        if x.size == 0:
            return
        bm, bv, bc = float(x.mean()), float(x.var()), x.size
        delta, total = bm - self.mean, self.count + bc
        self.mean += delta * bc / total
        self.var = (self.var * self.count + bv * bc + delta**2 * self.count * bc / total) / total
        self.count = total

    @property
    def std(self) -> float:
        return max(float(np.sqrt(self.var)), 1e-3)

    def state(self) -> list[float]:
        return [self.mean, self.var, self.count]

    def load(self, v: list[float]) -> None:
        self.mean, self.var, self.count = (float(x) for x in v)


def linear_schedule(start: float, end: float, steps: int | None, t: float) -> float:
    """``start`` moving linearly to ``end`` over ``steps`` (then ``end``); ``start`` when ``steps`` is None."""
    if steps is None:
        return start
    return start + (end - start) * min(t / steps, 1.0)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1)


def imitation_weights(
    privileged: torch.Tensor,
    teacher: TeacherConfig,
    scan: torch.Tensor | None = None,
    lidar_range: float = 0.0,
    gap: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Per-step weights of the imitation term, and the indicators they were made of (``near_mover``,
    ``near_obstacle``, ``evasion``; the switched-on ones): 1, plus ``teacher.mover_weight`` where ``near_mover``,
    plus ``teacher.obstacle_weight`` where ``near_obstacle`` (``scan``: the LIDAR scan navigation observed), plus
    ``teacher.evasion_weight`` where ``evasion``: the label's ``gap`` to a mover-blind twin's exceeds
    ``teacher.evasion_gap`` (``fragment.teacher_gap``); a negative ``evasion_weight`` scales those steps' weight by
    ``1 + evasion_weight`` instead (-1: 0).
    The evasions and the clearance that a teacher keeps are a few per cent of the steps, so a plain mean
    lets the plain tracking of all other steps decide the fit."""
    weights = torch.ones(privileged.shape[:-1], dtype=privileged.dtype, device=privileged.device)
    near: dict[str, torch.Tensor] = {}
    if teacher.mover_weight > 0:
        near["near_mover"] = near_mover(privileged, teacher.mover_radius)
        weights = weights + teacher.mover_weight * near["near_mover"]
    if teacher.obstacle_weight > 0:
        assert scan is not None, "obstacle_weight reads the LIDAR scan (config validation asks for lidar_input)"
        near["near_obstacle"] = near_obstacle(privileged, scan, lidar_range, teacher.obstacle_radius)
        weights = weights + teacher.obstacle_weight * near["near_obstacle"]
    if teacher.evasion_weight != 0:
        assert gap is not None, "evasion_weight reads the label's gap to the mover-blind twin (fragment.teacher_gap)"
        near["evasion"] = (gap > teacher.evasion_gap).to(privileged.dtype)
        if teacher.evasion_weight > 0:
            weights = weights + teacher.evasion_weight * near["evasion"]
        else:  # a share of what the step would weigh; -1: no imitation there at all
            weights = weights * (1 + teacher.evasion_weight * near["evasion"])
    return weights, near


def near_mover(privileged: torch.Tensor, radius: float) -> torch.Tensor:
    """float [...]: 1 where a moving obstacle's centre is within ``radius`` m of the tracker's (the privileged
    state [..., 16], env/truth.py)."""
    mover = privileged[..., MOVER_STATE]
    near = (mover[..., 4] > 0.5) & (torch.hypot(mover[..., 0], mover[..., 1]) * REL_SCALE < radius)
    return near.to(privileged.dtype)


TARGET_HALF_EXTENT = 2.1  # metres: half the target car's diagonal (3.6 x 1.8 m) and a margin


def near_obstacle(privileged: torch.Tensor, scan: torch.Tensor, lidar_range: float, radius: float) -> torch.Tensor:
    """float [...]: 1 where some ray of the LIDAR ``scan`` [..., rays] (each ray's range / ``lidar_range``, ray 0
    ahead, counter-clockwise) outside the target's sector hits within ``radius`` m. The sector is
    the target's angular half-extent at its true distance (privileged x ahead, y left, / REL_SCALE) widened by
    one ray's spacing, so that the target car itself never counts as an obstacle."""
    rays = scan.shape[-1]
    angles = torch.arange(rays, dtype=scan.dtype, device=scan.device) * (2 * math.pi / rays)
    x, y = privileged[..., 0] * REL_SCALE, privileged[..., 1] * REL_SCALE
    bearing = torch.atan2(y, x)
    half = torch.atan2(torch.full_like(x, TARGET_HALF_EXTENT), torch.hypot(x, y)) + 2 * math.pi / rays
    off = torch.remainder(angles - bearing[..., None] + math.pi, 2 * math.pi) - math.pi
    near = (scan * lidar_range < radius) & (off.abs() > half[..., None])
    return near.any(-1).to(privileged.dtype)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of boxes [..., 4] (x_l, y_l, x_r, y_r); 0 for an empty union (as ``rewards.iou``)."""
    w = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    h = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = w * h
    area = lambda x: (x[..., 2] - x[..., 0]).clamp(min=0) * (x[..., 3] - x[..., 1]).clamp(min=0)  # noqa: E731
    union = area(a) + area(b) - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(union))
