"""The small pieces of the loss and its bookkeeping: running return statistics, linear schedules, a
masked mean, the imitation term's per-step weights and box IoU (the supervised detection's score)."""

from __future__ import annotations

import numpy as np
import torch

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


def linear_schedule(start: float, end: float, steps: int | None, t: int) -> float:
    """``start`` moving linearly to ``end`` over ``steps`` (then ``end``); ``start`` when ``steps`` is None."""
    if steps is None:
        return start
    return start + (end - start) * min(t / steps, 1.0)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1)


def imitation_weights(privileged: torch.Tensor, weight: float, radius: float) -> torch.Tensor:
    """Per-step weights of the imitation term (``agents.teacher.mover_weight``): 1, plus ``weight`` where a
    moving obstacle's centre is within ``radius`` m of the tracker's (privileged [..., 16], see env/truth.py).
    The evasions that a teacher makes near movers are a few per cent of the steps, so a plain mean lets
    the plain tracking of all other steps decide the fit."""
    mover = privileged[..., MOVER_STATE]
    near = (mover[..., 4] > 0.5) & (torch.hypot(mover[..., 0], mover[..., 1]) * REL_SCALE < radius)
    return 1.0 + weight * near.to(privileged.dtype)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of boxes [..., 4] (x_l, y_l, x_r, y_r); 0 for an empty union (as ``rewards.iou``)."""
    w = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    h = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = w * h
    area = lambda x: (x[..., 2] - x[..., 0]).clamp(min=0) * (x[..., 3] - x[..., 1]).clamp(min=0)  # noqa: E731
    union = area(a) + area(b) - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(union))
