"""Frame encoders: uint8 frames [N, H, W, 3] -> feature vectors [N, feature_dim].

Both split into ``backbone_features`` (pixels -> features) and ``project`` (-> feature_dim) so a
frozen backbone shared by a worker's agents runs once per step (``shared_backbone``).

- ``ConvEncoder`` (default): a compact Nature-CNN (8×8/4, 4×4/2, 3×3/1, no padding) with 16/32/32
  channels (Nature uses 32/64/64; halved to keep four agents inside the per-step CPU budget, see
  docs/benchmarks.md); any frame of at least 36×36 px; trained end to end. Each role agent owns
  its copy because each role has its own learner (decentralised training).
- ``ResNetEncoder`` (paper): a frozen ResNet-50 from a local weights file plus a trainable linear
  projection. The backbone is shared between agents and excluded from weights that are shipped.
- ``PretrainedEncoder``: a ``ConvEncoder`` pre-trained by ``csaot pretrain`` (a safetensors file,
  ``load_pretrained_encoder``) plus a trainable linear projection: on the simulator's ground truth
  (kind ``pretrained``, the -gt methods) or on frames alone (kind ``autoencoder``, objective
  ``reconstruction``: the paper-faithful stand-in for its ImageNet ResNet-50). Frozen (``freeze``,
  default) it is shared and excluded like the ResNet; fine-tuned, every role trains and ships its own copy.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import torch
from torch import nn

from csaot_dist.agents.resnet import FEATURES as RESNET_FEATURES
from csaot_dist.agents.resnet import ResNet50, load_resnet50
from csaot_dist.config import EncoderConfig

_CHANNELS = (16, 32, 32)
MIN_FRAME = 36  # smallest side the three unpadded convolutions accept
PRETRAINED_SCHEMA = "csaot-pretrained-encoder/1"  # metadata "schema" of a `csaot pretrain` weights file


def _to_float(frames: torch.Tensor) -> torch.Tensor:
    """uint8 [N, H, W, 3] -> float [N, 3, H, W] in [0, 1]."""
    return frames.permute(0, 3, 1, 2).float().div_(255.0)


class ConvEncoder(nn.Module):
    shared_backbone = False

    def __init__(self, frame_size: tuple[int, int], feature_dim: int):
        super().__init__()
        if min(frame_size) < MIN_FRAME:
            raise ValueError(
                f"env.frame_size {tuple(frame_size)}: the cnn encoder needs at least {MIN_FRAME}x{MIN_FRAME} px"
            )
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        c1, c2, c3 = _CHANNELS
        self.conv = nn.Sequential(
            nn.Conv2d(3, c1, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(c2, c3, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, 3, *frame_size)).shape[1]
        self.fc = nn.Linear(flat, feature_dim)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.orthogonal_(m.weight, gain=2**0.5)
                assert m.bias is not None  # every layer above is built with a bias
                nn.init.zeros_(m.bias)

    def backbone_features(self, frames: torch.Tensor) -> torch.Tensor:
        return self.conv(_to_float(frames))

    def project(self, features: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.fc(features))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.project(self.backbone_features(frames))


class ResNetEncoder(nn.Module):
    shared_backbone = True

    def __init__(self, backbone: ResNet50, feature_dim: int):
        super().__init__()
        self.backbone = backbone
        self.fc = nn.Linear(RESNET_FEATURES, feature_dim)
        nn.init.orthogonal_(self.fc.weight, gain=2**0.5)
        nn.init.zeros_(self.fc.bias)

    def train(self, mode: bool = True) -> ResNetEncoder:
        super().train(mode)
        self.backbone.eval()  # frozen: BatchNorm keeps the loaded statistics
        return self

    def backbone_features(self, frames: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.backbone(_to_float(frames))

    def project(self, features: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.fc(features))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.project(self.backbone_features(frames))


class PretrainedEncoder(nn.Module):
    """``backbone``: a pre-trained ``ConvEncoder`` (conv + fc + ReLU -> its features); ``fc``: a
    trainable projection to ``feature_dim``. ``freeze``: the backbone gets no gradients and is shared
    (``shared_backbone``, computed once per frame for all roles; its features travel instead of the frames, ``runtime.ship_features``); else it is trained."""

    def __init__(self, backbone: ConvEncoder, feature_dim: int, freeze: bool = True):
        super().__init__()
        self.shared_backbone = freeze
        self.backbone = backbone
        for p in backbone.parameters():
            p.requires_grad_(not freeze)
        self.fc = nn.Linear(backbone.fc.out_features, feature_dim)
        nn.init.orthogonal_(self.fc.weight, gain=2**0.5)
        nn.init.zeros_(self.fc.bias)

    def backbone_features(self, frames: torch.Tensor) -> torch.Tensor:
        if self.shared_backbone:
            with torch.no_grad():
                return self.backbone(frames)
        return self.backbone(frames)

    def project(self, features: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.fc(features))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.project(self.backbone_features(frames))


FrameEncoder = ConvEncoder | ResNetEncoder | PretrainedEncoder
Backbone = ResNet50 | ConvEncoder


def pretrained_metadata(path: str | Path) -> dict[str, str]:
    """The string metadata of a `csaot pretrain` weights file (schema, frame_size, held-out metrics, ...)."""
    from safetensors import safe_open

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(
            f"encoder.weights_path {p} does not exist (make one with `csaot pretrain`; weights are never downloaded)"
        )
    try:
        with safe_open(str(p), framework="pt") as f:
            return dict(f.metadata() or {})
    except Exception as e:  # safetensors raises its own error types for a file that is not one
        raise ValueError(f"encoder.weights_path {p} is not a safetensors file: {e}") from None


def pretrain_objective(meta: dict[str, str]) -> str:
    """``supervised`` (simulator labels) or ``reconstruction`` (frames only) of a `csaot pretrain` file's
    metadata; files from before the objective existed are supervised."""
    return meta.get("objective", "supervised")


def load_pretrained_encoder(
    path: str | Path, frame_size: tuple[int, int] | None = None, label_free: bool = False
) -> ConvEncoder:
    """The pre-trained ``ConvEncoder`` of a `csaot pretrain` file (eval mode, gradients on).

    Refuses, naming the file and the field, a file of another schema, when ``frame_size`` is given
    one pre-trained on frames of another size than ``env.frame_size``, and with ``label_free`` (encoder
    kind ``autoencoder``) one that was trained on ground-truth labels."""
    from safetensors.torch import load_file

    p = Path(path)
    meta = pretrained_metadata(p)
    if meta.get("schema") != PRETRAINED_SCHEMA:
        raise ValueError(
            f"encoder.weights_path {p}: metadata schema {meta.get('schema')!r} is not "
            f"{PRETRAINED_SCHEMA!r} (not a `csaot pretrain` weights file, or another version of it)"
        )
    if label_free and pretrain_objective(meta) != "reconstruction":
        raise ValueError(
            f"encoder.weights_path {p} was pre-trained on simulator labels (objective "
            f"{pretrain_objective(meta)!r}), which encoder.kind=autoencoder refuses: make a label-free one "
            "with `csaot pretrain --set objective=reconstruction`, or use encoder.kind=pretrained with a "
            "-gt method"
        )
    try:
        size = tuple(int(v) for v in json.loads(meta["frame_size"]))
        feature_dim = int(meta["feature_dim"])
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(
            f"encoder.weights_path {p}: metadata frame_size/feature_dim missing or malformed ({e!r})"
        ) from None
    if len(size) != 2:
        raise ValueError(f"encoder.weights_path {p}: metadata frame_size {meta['frame_size']!r} is not [height, width]")
    if frame_size is not None and size != tuple(frame_size):
        raise ValueError(
            f"encoder.weights_path {p} was pre-trained at frame_size {list(size)}, but env.frame_size is "
            f"{list(frame_size)}; run `csaot pretrain --set frame_size=[{frame_size[0]},{frame_size[1]}]` "
            "or set env.frame_size to match"
        )
    state = {k.removeprefix("encoder."): v for k, v in load_file(str(p)).items() if k.startswith("encoder.")}
    with torch.random.fork_rng(devices=[]):  # its random init is overwritten; leave the caller's RNG alone
        encoder = ConvEncoder(size, feature_dim)  # type: ignore[arg-type]
    try:
        encoder.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(
            f"encoder.weights_path {p}: its encoder.* tensors do not fit a ConvEncoder "
            f"({list(size)}, feature_dim {feature_dim}): {e}"
        ) from None
    return encoder.eval()


def load_backbone(cfg: EncoderConfig, frame_size: tuple[int, int] | None = None) -> Backbone | None:
    """The pre-trained backbone an encoder config needs (loaded once; shared when frozen), or None for the CNN."""
    if cfg.kind == "resnet50":
        assert cfg.weights_path is not None  # guaranteed by EncoderConfig's validator
        return load_resnet50(cfg.weights_path)
    if cfg.kind in ("pretrained", "autoencoder"):
        assert cfg.weights_path is not None
        encoder = load_pretrained_encoder(cfg.weights_path, frame_size, label_free=cfg.kind == "autoencoder")
        for p in encoder.parameters():
            p.requires_grad_(not cfg.freeze)
        return encoder
    return None


def build_encoder(cfg: EncoderConfig, frame_size: tuple[int, int], backbone: Backbone | None = None) -> FrameEncoder:
    if cfg.kind == "cnn":
        return ConvEncoder(frame_size, cfg.feature_dim)
    if backbone is None:
        backbone = load_backbone(cfg, frame_size)
    assert backbone is not None
    if cfg.kind in ("pretrained", "autoencoder"):
        if not isinstance(backbone, ConvEncoder):
            raise TypeError(
                f"encoder.kind={cfg.kind} needs a pre-trained ConvEncoder backbone, got {type(backbone).__name__}"
            )
        if backbone.frame_size != tuple(frame_size):
            raise ValueError(
                f"encoder.weights_path {cfg.weights_path} was pre-trained at frame_size "
                f"{list(backbone.frame_size)}, but env.frame_size is {list(frame_size)}; run `csaot pretrain "
                f"--set frame_size=[{frame_size[0]},{frame_size[1]}]` or set env.frame_size to match"
            )
        # Frozen: one backbone shared by the worker's agents. Fine-tuned: every role its own copy.
        return PretrainedEncoder(backbone if cfg.freeze else copy.deepcopy(backbone), cfg.feature_dim, cfg.freeze)
    assert isinstance(backbone, ResNet50)
    return ResNetEncoder(backbone, cfg.feature_dim)
