"""DAgger's aggregated data set (``agents.teacher.aggregate``): the navigation learner keeps the last N
teacher-labelled fragments and, after each PPO update, takes imitation-only steps on minibatches drawn
from all of them. DAgger trains on the union of every round's labelled states; the online imitation
term alone sees each batch for ``ppo.epochs`` passes and forgets it, and its fit stalled (Complex:
steering within 0.1 of the teacher on ~0.66-0.70 of the steps from ~120k env steps on).

Kept per fragment: what ``RoleAgent.evaluate`` replays (the frozen encoder's features, or the frames
when the encoder is trained; the vector observation; the first layer's estimates as the worker read
them; episode starts; the LSTM state stored before the first step) and the teacher's labels. The
stored state and estimates are those of the acting weights (R2D2's stored-state replay); the labels
do not depend on them. The set lives in the learner's memory only: a resumed run starts it empty.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from csaot_dist.ppo.batch import Batch

FIELDS = (
    "frame",
    "features",
    "vec",
    "extra",
    "action",
    "start",
    "mask",
    "h0",
    "c0",
    "teacher",
    "teacher_labelled",
    "teacher_gap",
    "privileged",
)
PER_FRAGMENT = ("h0", "c0")  # the others are per step: [n, T, ...]


class ImitationSet:
    """A ring of the last ``capacity`` fragments of a learner's batches, on the learner's device."""

    def __init__(self, capacity: int, device: torch.device):
        if capacity < 1:
            raise ValueError(f"an imitation set needs capacity >= 1, got {capacity}")
        self.capacity, self.device = capacity, device
        self._data: dict[str, torch.Tensor] = {}
        self._next = 0  # the slot the next fragment is written to
        self.size = 0

    def add(self, batch: Batch) -> None:
        """Append a batch's fragments (its rows), overwriting the oldest once full."""
        rows = {k: getattr(batch, k) for k in FIELDS if getattr(batch, k) is not None}
        n, T = batch.mask.shape
        if not self._data:
            self._data = {
                k: torch.zeros((self.capacity, *v.shape[1:]), dtype=v.dtype, device=self.device)
                for k, v in rows.items()
            }
        length = self._data["mask"].shape[1]
        if set(rows) != set(self._data) or T > length:
            raise ValueError(
                f"a batch of {sorted(rows)} over {T} steps does not fit an imitation set of "
                f"{sorted(self._data)} over {length} steps"
            )
        if n > self.capacity:  # only the newest fit (and a slot written twice in one call has no defined winner)
            rows, n = {k: v[-self.capacity :] for k, v in rows.items()}, self.capacity
        slots = torch.arange(self._next, self._next + n, device=self.device) % self.capacity
        for k, v in rows.items():
            if k not in PER_FRAGMENT and T < length:  # padded as the learner pads: starts set, the rest zeros
                pad = torch.full((n, length - T, *v.shape[2:]), k == "start", dtype=v.dtype, device=v.device)
                v = torch.cat([v, pad], dim=1)
            self._data[k][slots] = v.to(self.device)
        self._next = (self._next + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """``n`` fragments drawn uniformly (without replacement when the set holds that many)."""
        if self.size == 0:
            raise ValueError("sampling an empty imitation set")
        idx = rng.choice(self.size, size=n, replace=self.size < n)
        index = torch.as_tensor(idx, device=self.device)
        return {k: v[index] for k, v in self._data.items()}
