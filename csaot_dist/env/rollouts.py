"""The action sequences a receding-horizon planner (``env.corner_follower``) searches, and the tracker's
bicycle model rolled out for all of them at once (vectorised over sequences and rollout samples)."""

from __future__ import annotations

import numpy as np

from csaot_dist.env.vehicles import WHEELBASE


class SequenceRollouts:
    """Every sequence of one of the ``first`` (acceleration, left steering) pairs followed by ``later``
    pairs for the other ``horizon - 1`` decision steps (one pair held for all of them with ``hold_later``,
    else any pair at each), and their rollouts at ``substeps`` samples per ``period`` seconds, the speed
    held within ``max_speed``."""

    def __init__(
        self,
        first: np.ndarray,
        later: np.ndarray,
        *,
        horizon: int,
        hold_later: bool,
        period: float,
        substeps: int,
        max_speed: float,
    ) -> None:
        self.period, self.substeps, self.max_speed = period, substeps, max_speed
        seqs = first[:, None, :]
        blocks = [horizon - 1] if hold_later else [1] * (horizon - 1)
        for length in blocks:
            if length < 1:
                continue
            n, m = len(seqs), len(later)
            block = np.repeat(np.tile(later, (n, 1))[:, None, :], length, axis=1)
            seqs = np.concatenate([np.repeat(seqs, m, axis=0), block], axis=1)
        self.accel = seqs[:, :, 0]  # (N, H), paper sign irrelevant: steering here is + = left
        self.steer_left = seqs[:, :, 1]
        self.k = np.tan(self.steer_left) / WHEELBASE
        # Per rollout sample (substeps per decision step): the speed change and the curvature it applies.
        self._accel_dt = np.repeat(self.accel, substeps, axis=1) * (period / substeps)
        self._k_samples = np.repeat(self.k, substeps, axis=1)

    def __len__(self) -> int:
        return len(self.accel)

    def __call__(self, x: float, y: float, yaw: float, speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, S) tracker positions and headings at every rollout sample of every action sequence.

        Each sample is one semi-implicit bicycle step (the speed, then the chord at the mid heading), the
        speed held within the env's limit. The steps are running sums along the samples: np.add.accumulate
        adds left to right, so each value is a sample-by-sample loop's to the bit, from a dozen calls on the
        whole array instead of a dozen per sample."""
        N, dt = len(self.accel), self.period / self.substeps
        PV = np.add.accumulate(np.concatenate([np.full((N, 1), speed), self._accel_dt], axis=1), axis=1)[:, 1:]
        if np.abs(PV).max() > self.max_speed:  # a rollout reaches the speed limit: clamp sample by sample
            PV = self._clamped_speeds(speed)
        W = PV * self._k_samples
        yaws = np.add.accumulate(np.concatenate([np.full((N, 1), yaw), W * dt], axis=1), axis=1)
        # float32 trigonometry: SIMD in numpy, a quarter of float64's cost; 1e-7 relative on a 0.2 s chord.
        mid = (yaws[:, :-1] + 0.5 * W * dt).astype(np.float32)
        X = np.add.accumulate(np.concatenate([np.full((N, 1), x), PV * np.cos(mid) * dt], axis=1), axis=1)[:, 1:]
        Y = np.add.accumulate(np.concatenate([np.full((N, 1), y), PV * np.sin(mid) * dt], axis=1), axis=1)[:, 1:]
        return X, Y, yaws[:, 1:]

    def _clamped_speeds(self, speed: float) -> np.ndarray:
        """(N, S) speeds at the samples with the env's speed limit applied at each (the rare case in which
        a rollout reaches it; otherwise the running sum is the same)."""
        out: np.ndarray = np.empty(self._accel_dt.shape)  # (N, S); numpy's stubs lose the shape's length
        pv = np.full(len(self._accel_dt), float(speed))
        for j in range(out.shape[1]):
            # np.minimum/np.maximum, not np.clip: the same values at a fifth of the call overhead.
            pv = np.minimum(np.maximum(pv + self._accel_dt[:, j], -self.max_speed), self.max_speed)
            out[:, j] = pv
        return out
