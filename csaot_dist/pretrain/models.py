"""What pre-training fits: the encoder with its supervised heads (and their losses), or with a decoder
(the label-free reconstruction objective)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from csaot_dist.agents.encoders import ConvEncoder, _to_float
from csaot_dist.config import EnvConfig
from csaot_dist.pretrain.config import PretrainConfig
from csaot_dist.pretrain.data import BOX, CENTRE, DISTANCE, MOVER_BOX, MOVER_VISIBLE, ROAD, VISIBLE

LIDAR_RANGE = float(EnvConfig.model_fields["lidar_range"].default)  # the data's distance label is divided by it


class PretrainModel(nn.Module):
    """The agents' ``ConvEncoder`` with linear heads; ``movers``: also the moving obstacles' box and
    visibility (``mover_weight`` > 0), so that the features carry what crosses the road; ``road``: also
    the road's bend ahead (``road_weight`` > 0), what a driver reads to slow down before a corner."""

    def __init__(self, frame_size: tuple[int, int], feature_dim: int, movers: bool = False, road: bool = False):
        super().__init__()
        self.encoder = ConvEncoder(frame_size, feature_dim)
        heads = {
            "box": nn.Linear(feature_dim, 4),
            "centre": nn.Linear(feature_dim, 2),
            "visible": nn.Linear(feature_dim, 1),
            "distance": nn.Linear(feature_dim, 1),
        }
        if movers:
            heads.update(mover_box=nn.Linear(feature_dim, 4), mover_visible=nn.Linear(feature_dim, 1))
        if road:
            heads["road"] = nn.Linear(feature_dim, 4)
        self.heads = nn.ModuleDict(heads)

    def forward(self, frames: torch.Tensor) -> dict[str, torch.Tensor]:
        f = self.encoder(frames)
        return {k: h(f) for k, h in self.heads.items()}


class Decoder(nn.Module):
    """Features -> frame [N, 3, H, W] in [0, 1]: a linear map onto an 8×8 grid, then three ×2
    transposed convolutions, resized to the frame (the reconstruction objective's only use)."""

    def __init__(self, frame_size: tuple[int, int], feature_dim: int):
        super().__init__()
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.fc = nn.Linear(feature_dim, 32 * 8 * 8)
        self.net = nn.Sequential(
            nn.ReLU(),
            nn.ConvTranspose2d(32, 32, 4, 2, 1),
            nn.ReLU(),
            nn.ConvTranspose2d(32, 16, 4, 2, 1),
            nn.ReLU(),
            nn.ConvTranspose2d(16, 3, 4, 2, 1),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        out = self.net(self.fc(features).view(-1, 32, 8, 8))
        if tuple(out.shape[-2:]) != self.frame_size:
            out = F.interpolate(out, size=self.frame_size, mode="bilinear", align_corners=False)
        return torch.sigmoid(out)


class ReconstructionModel(nn.Module):
    """The agents' ``ConvEncoder`` and a ``Decoder``: an autoencoder of frames (no labels)."""

    def __init__(self, frame_size: tuple[int, int], feature_dim: int):
        super().__init__()
        self.encoder = ConvEncoder(frame_size, feature_dim)
        self.decoder = Decoder(frame_size, feature_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(frames))


def reconstruction_loss(
    model: ReconstructionModel, frames: torch.Tensor, mean_frame: torch.Tensor, saliency_weight: float
) -> torch.Tensor:
    """Squared error per pixel, weighted 1 + w·|x − mean frame| (summed over channels): label-free
    emphasis on whatever differs from the usual background."""
    x = _to_float(frames)
    weight = 1.0 + saliency_weight * (x - mean_frame).abs().sum(dim=1, keepdim=True)
    return (weight * (model(frames) - x) ** 2).mean()


def losses(out: dict[str, torch.Tensor], y: torch.Tensor) -> dict[str, torch.Tensor]:
    vis = y[:, VISIBLE]
    m = vis > 0.5
    zero = out["box"].new_zeros(())
    parts = {
        "box": F.smooth_l1_loss(out["box"][m], y[m, BOX], beta=0.02) if m.any() else zero,
        "centre": F.smooth_l1_loss(out["centre"][m], y[m, CENTRE], beta=0.02) if m.any() else zero,
        "visible": F.binary_cross_entropy_with_logits(out["visible"][:, 0], vis),
        "distance": F.l1_loss(out["distance"][:, 0], y[:, DISTANCE]),
    }
    if "mover_box" in out:
        mv = y[:, MOVER_VISIBLE]
        mm = mv > 0.5
        parts["mover_box"] = F.smooth_l1_loss(out["mover_box"][mm], y[mm, MOVER_BOX], beta=0.02) if mm.any() else zero
        parts["mover_visible"] = F.binary_cross_entropy_with_logits(out["mover_visible"][:, 0], mv)
    if "road" in out:
        parts["road"] = F.mse_loss(out["road"], y[:, ROAD])
    return parts


def total_loss(cfg: PretrainConfig, parts: dict[str, torch.Tensor]) -> torch.Tensor:
    loss = cfg.box_weight * (parts["box"] + parts["centre"]) + parts["visible"] + parts["distance"]
    if "mover_box" in parts:
        loss = loss + cfg.mover_weight * (cfg.box_weight * parts["mover_box"] + parts["mover_visible"])
    if "road" in parts:
        loss = loss + cfg.road_weight * parts["road"]
    return loss
