"""One env's window of steps, written into every role's ``Fragment`` (Acme's adder): the sampler adds a
step at a time and emits the window when it holds ``runtime.fragment_length`` steps."""

from __future__ import annotations

from typing import Any

import numpy as np

from csaot_dist.env.truth import PRIVILEGED_DIM, TRUTH_DIM
from csaot_dist.fragment import SHARED, TEACHER_DIM, Fragment

PER_ROLE = ("extra", "action", "logprob", "logprob_pi", "value", "reward", "policy_version")


class WindowAdder:
    """What every role's fragment of the window holds alike (``fragment.SHARED``: the observations, flags
    and labels) is kept once; what differs between the roles (``PER_ROLE``) per role."""

    def __init__(self, roles: tuple[str, ...], ship_features: bool) -> None:
        self.roles, self.ship_features = roles, ship_features
        self.shared: dict[str, list] = {}
        self.per_role: dict[str, dict[str, list]] = {}
        self.h0: dict[str, np.ndarray] = {}
        self.c0: dict[str, np.ndarray] = {}

    def begin(self, states: dict[str, tuple[Any, Any]]) -> None:
        """A new window whose first step starts from each role's LSTM state ``states[role]`` (h, c)."""
        self.per_role = {r: {k: [] for k in PER_ROLE} for r in self.roles}
        self.shared = {k: [] for k in SHARED}
        for r in self.roles:
            h, c = states[r]
            self.h0[r], self.c0[r] = np.asarray(h, np.float32).copy(), np.asarray(c, np.float32).copy()

    def add(self, shared: dict[str, Any], per_role: dict[str, dict[str, Any]]) -> None:
        """One step: ``shared`` holds ``SHARED``'s entries (``frame`` or ``features``, as shipped), ``per_role``
        each role's ``PER_ROLE`` entries."""
        for k, v in shared.items():
            self.shared[k].append(v)
        for r, values in per_role.items():
            b = self.per_role[r]
            for k, v in values.items():
                b[k].append(v)

    def emit(self, worker_id: str, seq: dict[str, int], bootstrap: dict[str, float]) -> list[Fragment]:
        """Every role's fragment of the window, numbered ``seq[role]`` (then incremented), with the value of
        the observation after the window as its bootstrap; the shared arrays are built once for all."""
        ob = self.shared
        n = len(ob["truth"])
        shared: dict[str, Any] = {
            "frame": (
                np.zeros((n, 0, 0, 3), np.uint8)
                if self.ship_features
                else np.stack(ob["frame"]).astype(np.uint8, copy=False)
            ),
            "features": (
                np.asarray(ob["features"], np.float32) if self.ship_features else np.zeros((n, 0), np.float32)
            ),
            "vec": np.asarray(ob["vec"], np.float32),
            "truth": np.asarray(ob["truth"], np.float32).reshape(-1, TRUTH_DIM),
            "privileged": np.asarray(ob["privileged"], np.float32).reshape(-1, PRIVILEGED_DIM),
            "done": np.asarray(ob["done"], np.bool_),
            "terminated": np.asarray(ob["terminated"], np.bool_),
            "start": np.asarray(ob["start"], np.bool_),
            "episode_id": np.asarray(ob["episode_id"], np.int64),
            "teacher": np.asarray(ob["teacher"], np.float32).reshape(-1, TEACHER_DIM),
            "teacher_drove": np.asarray(ob["teacher_drove"], np.bool_),
            "teacher_labelled": np.asarray(ob["teacher_labelled"], np.bool_),
            "teacher_gap": np.asarray(ob["teacher_gap"], np.float32),
        }
        frags = []
        for r in self.roles:
            b = self.per_role[r]
            frags.append(
                Fragment(
                    role=r,
                    worker_id=worker_id,
                    seq=seq[r],
                    **shared,
                    extra=np.asarray(b["extra"], np.float32).reshape(len(b["extra"]), -1),
                    action=np.asarray(b["action"], np.float32),
                    logprob=np.asarray(b["logprob"], np.float32),
                    logprob_pi=np.asarray(b["logprob_pi"], np.float32),
                    value=np.asarray(b["value"], np.float32),
                    reward=np.asarray(b["reward"], np.float32),
                    h0=self.h0[r],
                    c0=self.c0[r],
                    bootstrap_value=np.asarray([bootstrap[r]], np.float32),
                    policy_version=np.asarray(b["policy_version"], np.int64),
                )
            )
            seq[r] += 1
        return frags
