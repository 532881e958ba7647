"""A learner's batch: fragments padded to the longest one, as tensors [B, T, ...] on its device."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from csaot_dist.fragment import Fragment


@dataclass
class Batch:
    """Fragments padded to the longest one, as tensors [B, T, ...] on the learner's device."""

    frame: torch.Tensor
    vec: torch.Tensor
    extra: torch.Tensor
    action: torch.Tensor
    logprob: torch.Tensor  # log μ (behaviour, ε included)
    logprob_pi: torch.Tensor  # log π_old (acting weights)
    value: torch.Tensor  # in return units
    advantage: torch.Tensor
    ret: torch.Tensor
    start: torch.Tensor
    mask: torch.Tensor  # True on real steps, False on padding
    h0: torch.Tensor  # [B, L]
    c0: torch.Tensor
    truth: torch.Tensor  # [B, T, 6]
    privileged: torch.Tensor  # [B, T, P]
    teacher: torch.Tensor  # [B, T, 2] the teacher's navigation actions
    teacher_drove: torch.Tensor  # [B, T] bool: the teacher's action was executed (no sample of π)
    teacher_labelled: torch.Tensor  # [B, T] bool: ``teacher`` holds a label (agents.teacher.label_every)
    teacher_gap: torch.Tensor  # [B, T] how far the movers moved the label (agents.teacher.evasion_weight)
    features: torch.Tensor | None  # [B, T, F] frozen backbone features, computed once per update


def stack_padded(arrays: list[np.ndarray], length: int, device: torch.device, fill: Any = 0) -> torch.Tensor:
    """``arrays`` [t_i, ...] stacked into one tensor [B, length, ...], each padded at its end with ``fill``."""

    def pad(a: np.ndarray) -> np.ndarray:
        if a.shape[0] == length:  # the common case: every fragment is full length
            return a
        return np.pad(a, [(0, length - a.shape[0])] + [(0, 0)] * (a.ndim - 1), constant_values=fill)

    return torch.from_numpy(np.stack([pad(a) for a in arrays])).to(device)


def build_batch(
    fragments: list[Fragment],
    length: int,
    device: torch.device,
    frame: torch.Tensor,
    features: torch.Tensor | None,
    values: list[np.ndarray],
    advantages: list[np.ndarray],
    returns: list[np.ndarray],
) -> Batch:
    """The batch of ``fragments``, with the values (in return units), advantages and returns the learner
    computed for them, and the frames or the frozen encoder's features it prepared."""

    def stack(arrays: list[np.ndarray], fill: Any = 0) -> torch.Tensor:
        return stack_padded(arrays, length, device, fill)

    return Batch(
        frame=frame,
        vec=stack([f.vec for f in fragments]),
        extra=stack([f.extra for f in fragments]),
        action=stack([f.action for f in fragments]),
        logprob=stack([f.logprob for f in fragments]),
        logprob_pi=stack([f.logprob_pi for f in fragments]),
        value=stack(values),
        advantage=stack(advantages),
        ret=stack(returns),
        start=stack([f.start for f in fragments], fill=True),
        mask=stack([np.ones(f.length, bool) for f in fragments], fill=False),
        h0=torch.from_numpy(np.stack([f.h0 for f in fragments])).to(device),
        c0=torch.from_numpy(np.stack([f.c0 for f in fragments])).to(device),
        truth=stack([f.truth for f in fragments]),
        privileged=stack([f.privileged for f in fragments]),
        teacher=stack([f.teacher for f in fragments]),
        teacher_drove=stack([f.teacher_drove for f in fragments], fill=False),
        teacher_labelled=stack([f.teacher_labelled for f in fragments], fill=False),
        teacher_gap=stack([f.teacher_gap for f in fragments]),
        features=features,
    )
