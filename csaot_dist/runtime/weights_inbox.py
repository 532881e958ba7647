"""A sampler's weights inbox (Acme's variable client, push side): learners' weights arrive on the
transport's receive thread, are checked against the policy's own tensors, and are applied between
steps, never during a forward pass; the version of every role's weights in use is what each step of a
fragment records (``policy_version``), so policy lag is measured."""

from __future__ import annotations

import threading
from typing import Any

import torch


class WeightsInbox:
    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.roles: tuple[str, ...] = tuple(policy.roles)
        # -1: the worker's own random init; any learner version replaces it.
        self.versions = {r: -1 for r in self.roles}
        self.epsilon = {r: 0.0 for r in self.roles}
        self.received = 0
        self._pending: dict[str, tuple[int, dict[str, torch.Tensor], float]] = {}
        self._lock = threading.Lock()  # put runs on the transport's receive thread
        self._shapes: dict[str, dict[str, tuple]] = {}

    def check(self, role: str, tensors: dict[str, torch.Tensor]) -> None:
        """Raise ValueError unless ``tensors`` have exactly this role's names, shapes and dtypes."""
        if role not in self.versions:
            raise KeyError(f"weights for unknown role {role!r}; this worker runs {self.roles}")
        mine = self._shapes.setdefault(
            role, {k: (tuple(t.shape), t.dtype) for k, t in self.policy.role_weights(role).items()}
        )
        theirs = {k: (tuple(t.shape), t.dtype) for k, t in tensors.items()}
        if theirs != mine:
            missing, extra = sorted(set(mine) - set(theirs)), sorted(set(theirs) - set(mine))
            wrong = sorted(k for k in set(mine) & set(theirs) if mine[k] != theirs[k])
            raise ValueError(
                f"weights for {role!r} do not fit: missing {missing[:3]}, unexpected {extra[:3]}, "
                f"wrong shape/dtype {wrong[:3]}"
            )

    def put(self, role: str, version: int, tensors: dict[str, torch.Tensor], epsilon: float) -> None:
        """Queue weights (from any thread); applied by the next ``apply``. Older never replace newer."""
        if role not in self.versions:
            raise KeyError(f"weights for unknown role {role!r}")
        with self._lock:
            newest = max(self.versions[role], self._pending.get(role, (-1, None, 0.0))[0])
            if version > newest:
                self._pending[role] = (version, tensors, epsilon)

    @property
    def pending(self) -> bool:
        """Whether weights are queued (a racy read: a miss is picked up at the next step)."""
        return bool(self._pending)

    def pending_roles(self) -> set[str]:
        with self._lock:
            return set(self._pending)

    def apply(self) -> bool:
        """Load what is queued into the policy; True if anything was."""
        if not self.pending:
            return False
        with self._lock:
            pending, self._pending = self._pending, {}
        for role, (version, tensors, eps) in pending.items():
            self.policy.load_role_weights(role, tensors)
            self.versions[role] = version
            self.epsilon[role] = eps
            self.received += 1
        return True
