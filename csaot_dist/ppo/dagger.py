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
    from csaot_dist.ppo.learner import Batch

FIELDS = ("frame", "features", "vec", "extra", "action", "start", "mask", "h0", "c0", "teacher", "privileged")


class ImitationSet:
    """A ring of the last ``capacity`` fragments of a learner's batches, on the learner's device."""

    def __init__(self, capacity: int, device: torch.device):
        if capacity < 1:
            raise ValueError(f"an imitation set needs capacity >= 1, got {capacity}")
        self.capacity, self.device = capacity, device
        self._data: dict[str, torch.Tensor] = {}
        self._next = 0  # the slot the next fragment is written to
        self.size = 0

    def add(self, batch: "Batch") -> None:
        """Append a batch's fragments (its rows), overwriting the oldest once full."""
        rows = {k: getattr(batch, k) for k in FIELDS if getattr(batch, k) is not None}
        n, T = batch.mask.shape
        if not self._data:
            self._data = {k: torch.zeros((self.capacity, *v.shape[1:]), dtype=v.dtype, device=self.device)
                          for k, v in rows.items()}
            self._data["start"].fill_(True)
        if set(rows) != set(self._data) or T > self._data["mask"].shape[1]:
            raise ValueError(f"a batch of {sorted(rows)} over {T} steps does not fit an imitation set of "
                             f"{sorted(self._data)} over {self._data['mask'].shape[1]} steps")
        for i in range(n):
            slot = self._next
            for k, v in rows.items():
                if v.dim() >= 2 and k not in ("h0", "c0"):  # per step: [T, ...], padded to the set's length
                    self._data[k][slot].zero_()
                    if k == "start":
                        self._data[k][slot].fill_(True)
                    self._data[k][slot, :T] = v[i]
                else:
                    self._data[k][slot] = v[i]
            self._next = (slot + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """``n`` fragments drawn uniformly (without replacement when the set holds that many)."""
        if self.size == 0:
            raise ValueError("sampling an empty imitation set")
        idx = rng.choice(self.size, size=n, replace=self.size < n)
        index = torch.as_tensor(idx, device=self.device)
        return {k: v[index] for k, v in self._data.items()}
