"""ResNet-50 backbone with torchvision's exact ``state_dict`` keys, so no torchvision is needed.

torchvision is not a dependency (its PyPI wheels do not always import next to the local torch);
this module reproduces ``torchvision.models.resnet50`` (v1.5: stride on the 3×3 conv of each
bottleneck) up to global average pooling. A torchvision ResNet-50 checkpoint loads into it
strictly once its classifier (``fc.weight``, ``fc.bias``) is dropped — see ``load_resnet50``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

FEATURES = 2048
_LAYERS = (3, 4, 6, 3)
_CLASSIFIER_KEYS = ("fc.weight", "fc.bias")


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = (
            nn.Sequential(nn.Conv2d(inplanes, out, 1, stride=stride, bias=False), nn.BatchNorm2d(out))
            if stride != 1 or inplanes != out
            else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + identity)


class ResNet50(nn.Module):
    """ImageNet-normalised float frames [N, 3, H, W] in [0, 1] -> pooled features [N, 2048]."""

    # Set in __init__ by register_buffer / setattr (annotated here for the type checker only).
    mean: torch.Tensor
    std: torch.Tensor
    layer1: nn.Sequential
    layer2: nn.Sequential
    layer3: nn.Sequential
    layer4: nn.Sequential

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = 64
        for i, (blocks, planes) in enumerate(zip(_LAYERS, (64, 128, 256, 512)), start=1):
            layer = []
            for b in range(blocks):
                layer.append(Bottleneck(inplanes, planes, stride=2 if (b == 0 and i > 1) else 1))
                inplanes = planes * Bottleneck.expansion
            setattr(self, f"layer{i}", nn.Sequential(*layer))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - self.mean) / self.std
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)


def load_resnet50(path: str | Path) -> ResNet50:
    """A frozen ResNet50 (eval mode, no grads) with weights from a local ``state_dict`` file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"encoder.weights_path {p} does not exist (ResNet50 weights are never downloaded)")
    state = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"{p}: expected a ResNet50 state_dict (a dict of tensors), got {type(state).__name__}")
    state = {k: v for k, v in state.items() if k not in _CLASSIFIER_KEYS}
    model = ResNet50()
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{p} is not a torchvision-style ResNet50 state_dict: {e}") from e
    model.eval()
    for param in model.parameters():
        param.requires_grad_(False)
    return model
