"""How good a pre-trained encoder is on held-out episodes: its heads' predictions and their metrics, and a
linear probe on its frozen features (for the label-free encoder, which has no heads)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from csaot_dist.env.rewards import iou
from csaot_dist.pretrain.data import BOX, CENTRE, DISTANCE, MOVER_BOX, MOVER_VISIBLE, ROAD, VISIBLE
from csaot_dist.pretrain.models import LIDAR_RANGE, PretrainModel


@torch.no_grad()
def encode(encoder: nn.Module, frames: torch.Tensor, batch: int = 512) -> np.ndarray:
    encoder.eval()
    return torch.cat([encoder(frames[i : i + batch]) for i in range(0, len(frames), batch)]).numpy()


def _ridge(x: np.ndarray, y: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    """Weights (and a last row of intercepts, not shrunk) of a ridge regression of ``y`` on ``x``."""
    a = np.hstack([x, np.ones((len(x), 1), x.dtype)]).astype(np.float64)
    shrink = alpha * np.eye(a.shape[1])
    shrink[-1, -1] = 0.0
    return np.linalg.solve(a.T @ a + shrink, a.T @ y)


def linear_probe(
    train_features: np.ndarray, train_y: np.ndarray, held_features: np.ndarray, held_y: np.ndarray
) -> dict[str, np.ndarray]:
    """Predictions on the held-out frames of ridge regressions fitted on frozen features: box and centre
    on visible training frames, visibility (±1 targets, logit-like output) and distance on all. How
    much of each label a linear read-out finds in the features: labels measure them, never train them."""
    vis = train_y[:, VISIBLE] > 0.5
    ones = np.ones((len(held_features), 1), held_features.dtype)
    h = np.hstack([held_features, ones]).astype(np.float64)
    out = {
        "distance": h @ _ridge(train_features, train_y[:, [DISTANCE]]),
        "visible": h @ _ridge(train_features, train_y[:, [VISIBLE]] * 2.0 - 1.0),
    }
    if vis.any():
        out["box"] = h @ _ridge(train_features[vis], train_y[vis][:, BOX])
        out["centre"] = h @ _ridge(train_features[vis], train_y[vis][:, CENTRE])
    else:
        out["box"], out["centre"] = np.zeros((len(h), 4)), np.zeros((len(h), 2))
    return out


@torch.no_grad()
def predict(model: PretrainModel, frames: torch.Tensor, batch: int = 512) -> dict[str, np.ndarray]:
    model.eval()
    outs = [model(frames[i : i + batch]) for i in range(0, len(frames), batch)]
    return {k: torch.cat([o[k] for o in outs]).numpy() for k in outs[0]}


def _mean_iou(boxes: np.ndarray, targets: np.ndarray) -> float:
    """Mean IoU of predicted boxes [N, 4] (or one box [4] for every target) against targets [N, 4]."""
    boxes = np.broadcast_to(boxes, targets.shape)
    return float(np.mean([iou(b, t) for b, t in zip(boxes, targets, strict=True)]))


def metrics(
    pred: dict[str, np.ndarray], y: np.ndarray, lidar_range: float = LIDAR_RANGE, mean_box: np.ndarray | None = None
) -> dict[str, float]:
    """Held-out metrics: box IoU and centre L1 (Manhattan) on visible frames, visibility accuracy,
    distance MAE in metres; ``baseline_iou`` is the IoU of always predicting ``mean_box``."""
    vis = y[:, VISIBLE] > 0.5
    box = np.clip(pred["box"], 0.0, 1.0)
    out = {
        "visible_accuracy": float(np.mean((pred["visible"][:, 0] > 0) == vis)),
        "distance_mae_m": float(np.mean(np.abs(np.clip(pred["distance"][:, 0], 0, 1) - y[:, DISTANCE])) * lidar_range),
        "frames": float(len(y)),
        "visible_frames": float(vis.sum()),
    }
    if "mover_visible" in pred:
        mv, said = y[:, MOVER_VISIBLE] > 0.5, pred["mover_visible"][:, 0] > 0
        out["mover_visible_accuracy"] = float(np.mean(said == mv))
        if mv.any() and (~mv).any():  # the movers show in a few % of frames: accuracy alone says little
            out["mover_balanced_accuracy"] = float(0.5 * (np.mean(said[mv]) + np.mean(~said[~mv])))
            mbox = np.clip(pred["mover_box"], 0.0, 1.0)
            out["mover_iou"] = _mean_iou(mbox[mv], y[mv, MOVER_BOX])
    if "road" in pred:  # how much of the road's bend the head explains (R² of each label, averaged)
        r = y[:, ROAD]
        out["road_r2"] = float(
            np.mean(1.0 - ((pred["road"] - r) ** 2).sum(0) / np.maximum(((r - r.mean(0)) ** 2).sum(0), 1e-12))
        )
    if vis.any():
        out["iou"] = _mean_iou(box[vis], y[vis, BOX])
        out["centre_l1"] = float(np.mean(np.abs(np.clip(pred["centre"][vis], 0, 1) - y[vis, CENTRE]).sum(axis=1)))
        if mean_box is not None:
            out["baseline_iou"] = _mean_iou(mean_box, y[vis, BOX])
    return out
