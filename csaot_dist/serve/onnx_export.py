"""A trained tracker's decision step as ONNX, so that it runs where PyTorch is not installed.

``TrackerStep`` is ``Policy.act_batch(..., deterministic=True)`` written as one torch function of named
tensors (every role in order, the first layer's estimates fed to navigation, the LSTM state in and out);
``export`` writes it with ``torch.onnx.export`` and checks ONNX Runtime against PyTorch on the example.
Inputs and outputs have the names and shapes of the MLflow model's (``tracker_model``): ``frame``,
``speed``, ``acceleration``, ``steering`` (``lidar``, ``lidar_rate`` where read), ``start``, and
``h_{role}``/``c_{role}``; out: each role's action and its state after the step (named
``h_{role}_next`` in the ONNX file, whose names must be unique; ``OnnxTracker`` returns them as ``h_{role}``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from csaot_dist.agents.distributions import beta_mode_torch
from csaot_dist.serve.tracker_model import OBS_KEYS, TrackerError, TrackerModel

NEXT = "_next"  # the suffix of the state outputs' ONNX names


class TrackerStep(nn.Module):
    def __init__(self, model: TrackerModel) -> None:
        super().__init__()
        policy = model.policy
        self.roles = model.roles
        self.agents = nn.ModuleDict({r: policy.agents[r] for r in self.roles})
        self.action_point = policy.action_point
        self.extra_keys = model.extra_keys
        self.lidar_range = float(model.cfg.env.lidar_range)
        for r in self.roles:
            agent = policy.agents[r]
            if agent.mover_input:
                raise TrackerError(
                    f"the {r} agent reads the privileged mover state (agents.mover_input, a diagnostic): no export"
                )
            self.register_buffer(f"low_{r}", torch.as_tensor(np.asarray(agent.action_low, np.float32)))
            self.register_buffer(f"high_{r}", torch.as_tensor(np.asarray(agent.action_high, np.float32)))

    def input_names(self) -> list[str]:
        return ["frame", *OBS_KEYS, *self.extra_keys, "start", *(f"{k}_{r}" for r in self.roles for k in ("h", "c"))]

    def output_names(self) -> list[str]:
        # ONNX names are unique across inputs and outputs: the next state is h_{role}_next (OnnxTracker
        # hands it back as h_{role}, as the MLflow model does).
        return [*self.roles, *(f"{k}_{r}{NEXT}" for r in self.roles for k in ("h", "c"))]

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = dict(zip(self.input_names(), tensors, strict=True))
        frame = x["frame"]
        vec = torch.cat([x[k] for k in OBS_KEYS], dim=-1)
        start = x["start"].reshape(-1, 1)
        features: dict[int, torch.Tensor] = {}  # a frozen backbone shared by roles runs once
        estimates: dict[str, torch.Tensor] = {}
        visible = torch.ones(frame.shape[0], 1, dtype=torch.float32)
        actions, states = [], []
        for r in self.roles:
            agent: Any = self.agents[r]
            parts = []
            if agent.reads_estimates:
                parts += [
                    estimates["detection"],
                    estimates["movement"],
                    estimates["obstacle"] / self.lidar_range,
                    visible,
                ]
            if agent.lidar_input:
                parts.append(x["lidar"])
            if agent.lidar_rate:
                parts.append(x["lidar_rate"])
            extra = torch.cat(parts, dim=-1) if parts else frame.new_zeros((frame.shape[0], 0), dtype=torch.float32)
            feats = None
            if agent.encoder.shared_backbone:
                key = id(agent.encoder.backbone)
                if key not in features:
                    features[key] = agent.encoder.backbone_features(frame)
                feats = features[key]
            h = torch.where(start, torch.zeros_like(x[f"h_{r}"]), x[f"h_{r}"])
            c = torch.where(start, torch.zeros_like(x[f"c_{r}"]), x[f"c_{r}"])
            step = agent.step(frame, vec, extra, (h, c), False, feats, None)
            low, high = getattr(self, f"low_{r}"), getattr(self, f"high_{r}")
            mean = low + (high - low) * step.alpha / (step.alpha + step.beta)
            mean = torch.minimum(torch.maximum(mean, low), high)
            estimates[r] = mean
            if r == "detection":
                if step.visibility is not None:
                    visible = torch.sigmoid(step.visibility).reshape(-1, 1)
                else:
                    visible = ((mean[:, 2] > mean[:, 0]) & (mean[:, 3] > mean[:, 1])).float().reshape(-1, 1)
            if self.action_point == "mode" and not agent.supervised:
                mode = low + (high - low) * beta_mode_torch(step.alpha, step.beta)
                actions.append(torch.minimum(torch.maximum(mode, low), high))
            else:
                actions.append(mean)
            states += [step.state[0], step.state[1]]
        return (*actions, *states)


def export(model: TrackerModel, path: str | Path, example: dict[str, np.ndarray]) -> Path:
    """Write the model's step to ``path`` (batch size free) and check it against PyTorch on ``example``."""
    step = TrackerStep(model).eval()
    names = step.input_names()
    # Traced at two rows: a MoP head takes its dense path (every expert, gathered by the gate) for more than
    # one row, its per-row Python loop for one, and a trace would fix that loop's experts for good.
    traced = {n: np.concatenate([example[n], example[n]]) for n in names} if len(example["frame"]) == 1 else example
    args = tuple(torch.from_numpy(np.ascontiguousarray(traced[n])) for n in names)
    path = Path(path)
    with torch.no_grad():
        torch.onnx.export(
            step,
            args,
            str(path),
            input_names=names,
            output_names=step.output_names(),
            dynamic_axes={n: {0: "batch"} for n in [*names, *step.output_names()]},
            dynamo=False,  # the TorchScript exporter: the step's Python control flow is fixed by the config
            opset_version=17,
        )
    # Checked on the example and on three random rows (frames, controls, states; no episode start), which a
    # trace fixed to the example's branches would get wrong.
    rng = np.random.default_rng(0)
    noisy = {
        n: (
            rng.integers(0, 256, (3, *v.shape[1:]), dtype=np.uint8)
            if v.dtype == np.uint8
            else np.zeros(3, np.bool_)
            if v.dtype == np.bool_
            else rng.uniform(-1.0, 1.0, (3, *v.shape[1:])).astype(np.float32)
        )
        for n, v in example.items()
    }
    onnx = OnnxTracker(path)
    for inputs in (example, noisy):
        got, want = onnx.step(inputs), model.step(inputs)
        for k, v in want.items():
            if not np.allclose(got[k], v, atol=1e-5):
                raise TrackerError(f"the exported {k} differs from PyTorch's by {np.abs(got[k] - v).max():.2e}")
    return path


class OnnxTracker:
    """An exported tracker run with ONNX Runtime (no PyTorch needed): ``step`` takes and returns what the
    MLflow model's ``predict`` does."""

    def __init__(self, path: str | Path) -> None:
        import onnxruntime as ort

        self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.names = [n.removesuffix(NEXT) for n in self.outputs]  # the MLflow model's output names

    def step(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        missing = [n for n in self.inputs if n not in inputs]
        if missing:
            raise TrackerError(f"the input has no {', '.join(map(repr, missing))}")
        feed = {n: np.ascontiguousarray(inputs[n]) for n in self.inputs}
        return dict(zip(self.names, self.session.run(None, feed), strict=True))


def run_onnx(path: str | Path, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One step of an exported tracker with ONNX Runtime."""
    return OnnxTracker(path).step(inputs)
