"""Action distributions over a role's Box: a Beta per dimension, and the ε-greedy behaviour mixture.

Policy π: each action dimension j is ``low_j + (high_j − low_j) · x_j`` with ``x_j ~ Beta(α_j, β_j)``.
A Beta lives on the Box itself, so log-densities are exact (no squashing Jacobian to estimate),
the entropy has a closed form, and with α, β ≥ 1 (``concentration`` below) it is unimodal with a
finite density everywhere in the Box. All log-densities here are in ENV units: the affine map
contributes ``−Σ_j log(high_j − low_j)``.

Behaviour μ (ε-greedy for a continuous policy): ``μ = (1 − ε)·π + ε·Uniform(Box)``. The worker
draws a coin with probability ε; heads, a uniform action in the Box; tails, an action from π. The
stored log-density is the exact mixture ``log μ(a) = logaddexp(log(1 − ε) + log π(a),
log ε − Σ_j log(high_j − low_j))``, whichever branch produced ``a``, so PPO's ratio
``π_θ(a) / μ(a)`` is a correct importance weight (then clipped as usual). ε = 0 gives μ = π.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.nn import functional as F

# Normalised actions are clamped this far inside (0, 1) before taking logs: float32 rounding can put
# a sample (or a uniform draw) exactly on the boundary, where log x = −inf.
_EDGE = 1e-6


def concentration(raw: torch.Tensor) -> torch.Tensor:
    """Map unconstrained outputs to Beta concentrations ≥ 1 (unimodal, finite density)."""
    return 1.0 + F.softplus(raw)


class BoxBeta:
    """Independent Beta(α_j, β_j) per dimension, affinely mapped onto ``[low, high]``.

    ``alpha`` and ``beta`` are ``[..., A]``; ``low`` and ``high`` are ``[A]`` tensors.
    """

    def __init__(
        self,
        alpha: torch.Tensor,
        beta: torch.Tensor,
        low: torch.Tensor,
        high: torch.Tensor,
        log_scale: torch.Tensor | None = None,
    ):
        self.alpha, self.beta, self.low, self.high = alpha, beta, low, high
        # Σ_j log(high_j − low_j): the affine map's log-Jacobian (callers may pass it precomputed).
        self.log_scale = torch.log(high - low).sum() if log_scale is None else log_scale

    def normalise(self, action: torch.Tensor) -> torch.Tensor:
        return ((action - self.low) / (self.high - self.low)).clamp(_EDGE, 1.0 - _EDGE)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """Log-density of env-unit ``action`` [..., A], summed over dimensions -> [...]."""
        x = self.normalise(action)
        a, b = self.alpha, self.beta
        log_beta_fn = torch.lgamma(a) + torch.lgamma(b) - torch.lgamma(a + b)
        per_dim = (a - 1.0) * torch.log(x) + (b - 1.0) * torch.log1p(-x) - log_beta_fn
        return per_dim.sum(-1) - self.log_scale

    def entropy(self) -> torch.Tensor:
        """Exact differential entropy in env units -> [...]."""
        a, b = self.alpha, self.beta
        log_beta_fn = torch.lgamma(a) + torch.lgamma(b) - torch.lgamma(a + b)
        per_dim = (
            log_beta_fn
            - (a - 1.0) * torch.digamma(a)
            - (b - 1.0) * torch.digamma(b)
            + (a + b - 2.0) * torch.digamma(a + b)
        )
        return per_dim.sum(-1) + self.log_scale

    def kl(self, other: BoxBeta) -> torch.Tensor:
        """KL(self ‖ other) over the same box, summed over dimensions -> [...] (the affine map cancels)."""
        a1, b1, a2, b2 = self.alpha, self.beta, other.alpha, other.beta
        lbeta = lambda a, b: torch.lgamma(a) + torch.lgamma(b) - torch.lgamma(a + b)  # noqa: E731
        per_dim = (
            lbeta(a2, b2)
            - lbeta(a1, b1)
            + (a1 - a2) * torch.digamma(a1)
            + (b1 - b2) * torch.digamma(b1)
            + (a2 - a1 + b2 - b1) * torch.digamma(a1 + b1)
        )
        return per_dim.sum(-1)


def beta_mode(alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Mode of Beta(α, β) on [0, 1] for α, β ≥ 1: (α−1)/(α+β−2), the most likely value (agents.action_point);
    the flat Beta(1, 1) has none and gets its centre. Near flat the mode moves fast with α and β."""
    denom = alpha + beta - 2.0
    return np.where(denom > 1e-6, (alpha - 1.0) / np.maximum(denom, 1e-6), 0.5)


def beta_mode_torch(alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """``beta_mode`` for tensors (the exported tracker step)."""
    denom = alpha + beta - 2.0
    return torch.where(denom > 1e-6, (alpha - 1.0) / denom.clamp_min(1e-6), torch.full_like(denom, 0.5))


def _lgamma(v: np.ndarray) -> np.ndarray:
    return np.array([math.lgamma(t) for t in v.ravel().tolist()], np.float64).reshape(v.shape)


def log_prob_rows(
    alpha: np.ndarray, beta: np.ndarray, low: np.ndarray, high: np.ndarray, action: np.ndarray
) -> np.ndarray:
    """``BoxBeta.log_prob`` for every row of [B, A] numpy arrays -> float64 [B], in plain numpy: at act
    time one pass per role costs a fraction of a dozen tiny torch ops. The learner recomputes it with
    ``BoxBeta`` (equal to float rounding)."""
    a, b = alpha.astype(np.float64), beta.astype(np.float64)
    lo, hi = low.astype(np.float64), high.astype(np.float64)
    x = np.clip((action.astype(np.float64) - lo) / (hi - lo), _EDGE, 1.0 - _EDGE)
    per_dim = (
        (a - 1.0) * np.log(x) + (b - 1.0) * np.log1p(-x) - (_lgamma(a) + _lgamma(b) - _lgamma(a + b)) - np.log(hi - lo)
    )
    return per_dim.sum(-1)


def sample_rows(
    alpha: np.ndarray, beta: np.ndarray, low: np.ndarray, high: np.ndarray, epsilon: float, rng: np.random.Generator
) -> np.ndarray:
    """``sample_behaviour`` for every row of [B, A] arrays, drawing from ``rng`` in the same order (so
    the same actions): with ε = 0 one vectorised Beta draw (row-major, as the rows one after another)."""
    if epsilon > 0.0:
        return np.stack([sample_behaviour(alpha[i], beta[i], low, high, epsilon, rng) for i in range(len(alpha))])
    x = rng.beta(alpha.astype(np.float64), beta.astype(np.float64))
    return np.minimum(np.maximum((low + (high - low) * x).astype(np.float32), low), high)


def uniform_log_prob(low: np.ndarray, high: np.ndarray) -> float:
    """Log-density of Uniform(Box) in env units."""
    return -float(np.sum(np.log(high.astype(np.float64) - low.astype(np.float64))))


def behaviour_log_prob(policy_log_prob: float, epsilon: float, low: np.ndarray, high: np.ndarray) -> float:
    """``log μ(a)`` for ``μ = (1 − ε)·π + ε·Uniform(Box)``, given ``log π(a)`` (exact, in float64)."""
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    if epsilon == 0.0:
        return float(policy_log_prob)
    if epsilon == 1.0:
        return uniform_log_prob(low, high)
    return float(np.logaddexp(math.log1p(-epsilon) + policy_log_prob, math.log(epsilon) + uniform_log_prob(low, high)))


def sample_behaviour(
    alpha: np.ndarray, beta: np.ndarray, low: np.ndarray, high: np.ndarray, epsilon: float, rng: np.random.Generator
) -> np.ndarray:
    """Draw one env-unit action from μ = (1 − ε)·Beta-policy + ε·Uniform(Box), as float32 in the Box."""
    if epsilon > 0.0 and rng.random() < epsilon:
        x = rng.random(alpha.shape)
    else:
        x = rng.beta(alpha.astype(np.float64), beta.astype(np.float64))
    action = (low + (high - low) * x).astype(np.float32)
    return np.minimum(np.maximum(action, low), high)  # float32 rounding may step just outside
