"""Mixture of Policies (paper, "Mixture of Policies"): a gate picks the top-K of n expert heads.

``MoP(x) = Σ_{i∈S_K} w_i / Σ_{j∈S_K} w_j · p_i(x)`` where ``w = softmax(g(x))`` and each expert
``p_i`` outputs distribution parameters. Renormalising a softmax over the chosen K equals a softmax
over the chosen K logits, which is what is computed (the unchosen logits then get exactly zero
gradient, like the unchosen experts).

Expert weights are stacked tensors ``[n, ...]`` so the two execution paths share one state_dict:
``sparse`` gathers and runs only the K chosen experts per input (the paper's inference-cost claim;
used at batch size 1), ``dense`` runs all n experts in one batched contraction and zero-weights the
unchosen ones (faster for training batches). Both give the same result to float rounding.

Gates: ``softmax`` (plain top-K) and ``noisy`` (Shazeer et al. 2017, noisy top-K gating): in
training mode Gaussian noise with a learned, input-dependent scale is added to the logits before
top-K, and a load-balancing loss ``CV²(importance) + CV²(load)`` (with the smooth load estimator of
the paper) is returned. In eval mode the noisy gate is deterministic (no noise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import torch
from torch import nn
from torch.nn import functional as F

from csaot_dist.config import MoPConfig


@dataclass
class MoPOutput:
    params: torch.Tensor  # [B, out]: Σ_k weight_k · activation(expert_k(x))
    experts: torch.Tensor  # [B, K] int64: chosen expert indices, by descending gate weight
    weights: torch.Tensor  # [B, K]: renormalised gate weights of the chosen experts (sum to 1)
    load_balance_loss: torch.Tensor  # scalar; 0 for the softmax gate


def _cv_squared(x: torch.Tensor) -> torch.Tensor:
    """Squared coefficient of variation over experts (0 when perfectly balanced)."""
    if x.numel() <= 1:
        return x.new_zeros(())
    return x.float().var() / (x.float().mean() ** 2 + 1e-10)


class MixtureOfPolicies(nn.Module):
    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        cfg: MoPConfig,
        activation: Callable[[torch.Tensor], torch.Tensor] | None = None,
        out_init_std: float = 0.01,
    ):
        super().__init__()
        n, h = cfg.n_experts, cfg.hidden
        self.n_experts, self.k, self.noisy = n, cfg.k, cfg.gate == "noisy"
        self.load_balance_coef = cfg.load_balance_coef
        self.activation = activation if activation is not None else nn.Identity()
        self.gate = nn.Linear(in_dim, n)
        nn.init.normal_(self.gate.weight, std=0.01)
        nn.init.zeros_(self.gate.bias)
        self.noise = nn.Linear(in_dim, n) if self.noisy else None
        if self.noise is not None:
            nn.init.zeros_(self.noise.weight)
            nn.init.zeros_(self.noise.bias)
        # Each expert: Linear(in, h) → tanh → Linear(h, out), weights stacked over experts as [n, out, in].
        self.w1 = nn.Parameter(torch.empty(n, h, in_dim))
        self.b1 = nn.Parameter(torch.zeros(n, h))
        self.w2 = nn.Parameter(torch.empty(n, out_dim, h))
        self.b2 = nn.Parameter(torch.zeros(n, out_dim))
        for i in range(n):  # CleanRL's orthogonal init, as for nn.Linear layers
            nn.init.orthogonal_(self.w1.data[i], gain=2**0.5)
            nn.init.orthogonal_(self.w2.data[i], gain=out_init_std)

    # ------------------------------------------------------------------------------------ gating
    def route(
        self, x: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Top-K routing: (expert indices [B, K], renormalised weights [B, K], load-balancing loss)."""
        clean = self.gate(x)
        if not (self.noisy and self.training):
            top, idx = clean.topk(self.k, dim=-1)
            return idx, torch.softmax(top, dim=-1), clean.new_zeros(())
        assert self.noise is not None
        noise_std = F.softplus(self.noise(x)) + 1e-2
        noisy = clean + torch.randn(clean.shape, generator=generator, device=x.device, dtype=x.dtype) * noise_std
        m = min(self.k + 1, self.n_experts)
        top, idx = noisy.topk(m, dim=-1)
        weights = torch.softmax(top[:, : self.k], dim=-1)
        idx = idx[:, : self.k]
        importance = torch.zeros_like(clean).scatter(1, idx, weights).sum(0)
        loss = _cv_squared(importance)
        if self.k < self.n_experts:
            # Smooth load estimator: P(expert i stays in the top-K when only its own noise is resampled).
            thr_in = top[:, self.k : self.k + 1]  # (K+1)-th value: the bar for an expert that is in
            thr_out = top[:, self.k - 1 : self.k]  # K-th value: the bar for an expert that is out
            is_in = noisy > thr_in
            normal = torch.distributions.Normal(0.0, 1.0)
            p = torch.where(is_in, normal.cdf((clean - thr_in) / noise_std), normal.cdf((clean - thr_out) / noise_std))
            loss = loss + _cv_squared(p.sum(0))
        return idx, weights, self.load_balance_coef * loss

    # ----------------------------------------------------------------------------------- experts
    def _expert(self, e: int, x: torch.Tensor) -> torch.Tensor:
        return self.activation(F.linear(torch.tanh(F.linear(x, self.w1[e], self.b1[e])), self.w2[e], self.b2[e]))

    def _sparse(self, x: torch.Tensor, idx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Run, per input, only its K chosen experts (a Python loop: meant for batch size 1)."""
        rows: list[torch.Tensor] = []
        for b, chosen in enumerate(idx.tolist()):
            xb, wb = x[b : b + 1], weights[b : b + 1]
            # K >= 1 terms, so the sum is a tensor (never the start value 0)
            rows.append(cast(torch.Tensor, sum(wb[:, s : s + 1] * self._expert(e, xb) for s, e in enumerate(chosen))))
        return torch.cat(rows)

    def _dense(self, x: torch.Tensor) -> torch.Tensor:
        """Run every expert (activation applied): [B, in] -> [B, n, out]. The first layers of all experts
        are one linear map (their weights stacked), the second one batched matmul over experts: two
        kernels where einsum's Python-side parsing cost more than its arithmetic at these sizes."""
        n, h, i = self.w1.shape
        hid = torch.tanh(F.linear(x, self.w1.reshape(n * h, i), self.b1.reshape(n * h))).view(-1, n, h)
        out = torch.baddbmm(self.b2.unsqueeze(1), hid.transpose(0, 1), self.w2.transpose(1, 2))  # [n, B, out]
        return self.activation(out.transpose(0, 1))

    def forward(
        self, x: torch.Tensor, dense: bool | None = None, generator: torch.Generator | None = None
    ) -> MoPOutput:
        """``dense=None`` picks sparse at batch size 1 and dense otherwise."""
        idx, weights, lb_loss = self.route(x, generator)
        if dense is None:
            dense = x.shape[0] > 1
        if dense:
            full = torch.zeros(x.shape[0], self.n_experts, device=x.device, dtype=weights.dtype).scatter(
                1, idx, weights
            )
            params = torch.bmm(full.unsqueeze(1), self._dense(x)).squeeze(1)
        else:
            params = self._sparse(x, idx, weights)
        return MoPOutput(params=params, experts=idx, weights=weights, load_balance_loss=lb_loss)
