"""A trained tracker as an MLflow ``pyfunc`` model (logged from code, ``model_code.py``; its weights are
safetensors artifacts; nothing is cloudpickled).

``predict`` takes a batch of observations with their recurrent state and returns the navigation action,
the first layer's estimates and the next state, so a caller runs any number of episodes in lockstep:

    model = mlflow.pyfunc.load_model("models:/tracker/1")
    state = model.unwrap_python_model().initial_state(batch=1)
    out = model.predict({"frame": frames, "speed": s, "acceleration": a, "steering": st, "start": starts, **state})
    action, state = out["navigation"], {k: out[k] for k in state}

Inputs (B rows): ``frame`` uint8 [B, H, W, 3]; ``speed``, ``acceleration``, ``steering`` float32 [B, 1];
``lidar`` (and ``lidar_rate``) float32 [B, rays] where an agent reads the scan; ``start`` bool [B] (True on an
episode's first step: the state is reset); ``h_{role}``, ``c_{role}`` float32 [B, L] per role. Outputs:
each role's deterministic action (its Beta's mean or mode, ``agents.action_point``; ``navigation`` is what
drives the car), and ``h_{role}``, ``c_{role}`` after the step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

ARTIFACT_CONFIG = "config"  # config.yaml
ARTIFACT_ENCODER = "encoder"  # the frozen encoder's weights file, where the config names one
WEIGHTS_PREFIX = "weights_"  # weights_{role}: safetensors of that role's trainable weights

OBS_KEYS = ("speed", "acceleration", "steering")


class TrackerError(ValueError):
    """A model or an input that cannot be used; the message says what is wrong."""


def _mlflow_base() -> type:
    from mlflow.pyfunc import PythonModel

    return PythonModel


class TrackerModel(_mlflow_base()):  # type: ignore[misc]
    def load_context(self, context: Any) -> None:
        self.load(context.artifacts)

    def load(self, artifacts: dict[str, str]) -> None:
        """Build the policy from ``artifacts`` (name -> local path: the config, the encoder file, the roles' weights)."""
        import torch
        from safetensors.torch import load_file

        from csaot_dist.agents import build_policy
        from csaot_dist.agents.role_agent import roles_for
        from csaot_dist.config import load_config

        cfg = load_config(artifacts[ARTIFACT_CONFIG])
        if ARTIFACT_ENCODER in artifacts:  # the frozen encoder travels with the model, not at its old path
            cfg.agents.encoder.weights_path = artifacts[ARTIFACT_ENCODER]
        torch.set_num_threads(1)
        self.cfg = cfg
        self.roles = tuple(roles_for(cfg.agents.method))
        self.policy = build_policy(cfg.agents, cfg.env)
        for role in self.roles:
            self.policy.load_role_weights(role, load_file(artifacts[f"{WEIGHTS_PREFIX}{role}"]))
        self.policy.eval()
        zero = self.policy.initial_state()
        self.state_dims = {r: int(zero[r][0].shape[0]) for r in self.roles}
        # The observation's optional parts some agent reads (agents.lidar_input, env.lidar_rate).
        agents = [self.policy.agents[r] for r in self.roles]
        self.extra_keys = tuple(
            key for key, flag in (("lidar", "lidar_input"), ("lidar_rate", "lidar_rate"))
            if any(getattr(a, flag, False) for a in agents)
        )  # fmt: skip

    def initial_state(self, batch: int) -> dict[str, np.ndarray]:
        """Zero LSTM states for ``batch`` rows (any state works with ``start`` True)."""
        return {f"{k}_{r}": np.zeros((batch, self.state_dims[r]), np.float32) for r in self.roles for k in ("h", "c")}

    # No type hints here: MLflow would read them as its input schema; the logged signature is the schema.
    def predict(self, context, model_input, params=None):  # type: ignore[no-untyped-def]
        return self.step(model_input)

    def step(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One decision step for every row of ``inputs`` (see the module doc)."""
        if not isinstance(inputs, dict):
            raise TrackerError(f"the tracker takes a dict of named arrays, got {type(inputs).__name__}")
        h, w = self.cfg.env.frame_size
        frame = self._array(inputs, "frame", np.uint8)
        if frame.ndim != 4 or frame.shape[1:] != (h, w, 3):
            raise TrackerError(f"frame: expected uint8 [B, {h}, {w}, 3] (this model's frame size), got {frame.shape}")
        B = frame.shape[0]
        obs_rows: list[dict[str, np.ndarray]] = [{"frame": frame[i]} for i in range(B)]
        for key in OBS_KEYS + self.extra_keys:
            a = self._array(inputs, key, np.float32)
            if a.ndim != 2 or a.shape[0] != B or (key in OBS_KEYS and a.shape[1] != 1):
                want = f"[{B}, 1]" if key in OBS_KEYS else f"[{B}, rays]"
                raise TrackerError(f"{key}: expected float32 {want}, got {a.shape}")
            for i in range(B):
                obs_rows[i][key] = a[i]
        start = self._array(inputs, "start", np.bool_).reshape(-1)
        if start.shape != (B,):
            raise TrackerError(f"start: expected bool [{B}], got {start.shape}")
        hc = {r: (self._state(inputs, "h", r, B), self._state(inputs, "c", r, B)) for r in self.roles}
        states = [{r: (h[i], c[i]) for r, (h, c) in hc.items()} for i in range(B)]
        outs = self.policy.act_batch(obs_rows, states, [bool(s) for s in start], deterministic=True)
        result: dict[str, np.ndarray] = {
            r: np.stack([o.actions[r] for o in outs]).astype(np.float32) for r in self.roles
        }
        for r in self.roles:
            result[f"h_{r}"] = np.stack([o.state[r][0] for o in outs]).astype(np.float32)
            result[f"c_{r}"] = np.stack([o.state[r][1] for o in outs]).astype(np.float32)
        return result

    def _state(self, inputs: dict[str, np.ndarray], kind: str, role: str, B: int) -> np.ndarray:
        a = self._array(inputs, f"{kind}_{role}", np.float32)
        if a.shape != (B, self.state_dims[role]):
            raise TrackerError(f"{kind}_{role}: expected float32 [{B}, {self.state_dims[role]}], got {a.shape}")
        return a

    @staticmethod
    def _array(inputs: dict[str, np.ndarray], key: str, dtype: Any) -> np.ndarray:
        if key not in inputs:
            raise TrackerError(
                f"the input has no {key!r} (it needs: frame, speed, acceleration, steering, start, h_/c_ per role)"
            )
        try:
            return np.asarray(inputs[key]).astype(dtype, copy=False)
        except (TypeError, ValueError) as e:
            raise TrackerError(f"{key}: {e}") from None


def model_code_path() -> str:
    """What ``mlflow.pyfunc.log_model(python_model=...)`` logs as the model's code (``model_code.py``)."""
    return str(Path(__file__).resolve().with_name("model_code.py"))
