"""Several role agents of one shape stepped as one batched pass per layer (``Policy.act_batch``).

CSAOT's three first-layer agents read the same inputs (the shared frozen backbone's features of the
frame, speed, acceleration, steering) through networks of the same shape that differ only in their
weights and in the size of their action. At a worker's batch sizes (a few envs) a layer costs its call
overhead, not its arithmetic, so running each layer once for all roles (the roles' weights stacked
along a leading dimension, ``torch.baddbmm``) instead of once per role cuts the first layer's calls to
a third. The stacked weights are kept until a parameter changes (its version counter moves: an optimiser
step in a serial run, a weights load from the learners), so a worker restacks once per published update.
The result is ``RoleAgent.step``'s to float rounding (``tests/test_sampler.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypedDict, cast

import torch
from torch import nn
from torch.nn import functional as F

from csaot_dist.agents.mop import MixtureOfPolicies
from csaot_dist.agents.role_agent import LSTMState, RoleAgent, StepOutput

StackedLinear = tuple[torch.Tensor, torch.Tensor]  # (bias [R, 1, out], weight transposed [R, in, out])
StackedMLP = list[StackedLinear | str]  # stacked linears and "tanh", layer by layer


class _Weights(TypedDict):
    """The stacked weights of ``FusedRoles._stack``."""

    fc: StackedLinear
    mlp: StackedMLP
    lstm_b: torch.Tensor
    lstm_ih: torch.Tensor
    lstm_hh: torch.Tensor
    gate: StackedLinear
    w1: torch.Tensor
    b1: torch.Tensor
    w2: torch.Tensor
    b2: torch.Tensor
    value: StackedMLP | StackedLinear | None  # the critic: separate (an MLP), linear, or none


def _linears(module: nn.Module | None) -> list[nn.Linear]:
    return [] if module is None else [m for m in module.modules() if isinstance(m, nn.Linear)]


def _plain(module: nn.Module | None) -> bool:
    """An nn.Sequential of Linear and Tanh layers only (what ``_stacked_mlp`` runs)."""
    return isinstance(module, nn.Sequential) and all(isinstance(m, (nn.Linear, nn.Tanh)) for m in module.children())


def _signature(agent: RoleAgent) -> tuple | None:
    """What must agree between agents stepped together (None: this agent cannot be fused at all)."""
    enc, mop = agent.encoder, agent.mop
    if (
        agent.training
        or not enc.shared_backbone
        or agent.lstm is None
        or mop is None
        or mop.noisy
        or agent.extra_dim
        or not _plain(agent.mlp)
        or (agent.separate_critic and not _plain(agent.value_head))
    ):
        return None
    value = "none" if agent.value_head is None else ("separate" if agent.separate_critic else "linear")
    return (
        id(enc.backbone),
        tuple(enc.fc.weight.shape),
        tuple(tuple(m.weight.shape) for m in _linears(agent.mlp)),
        tuple(agent.lstm.weight_ih.shape),
        tuple(mop.w1.shape),
        mop.k,
        value,
        agent.privileged_dim,
        tuple(tuple(m.weight.shape) for m in _linears(agent.value_head)),
        agent.vec_scale.tolist(),
    )


def fusable(agents: Sequence[RoleAgent]) -> bool:
    """Whether ``agents`` (two or more) can be stepped together by ``FusedRoles``."""
    sigs = [_signature(a) for a in agents]
    return len(sigs) >= 2 and sigs[0] is not None and all(s == sigs[0] for s in sigs)


class FusedRoles:
    """Agents that ``fusable`` accepts, stepped together (``step``). Their weights, stacked along a leading
    role dimension, are kept until any of them changes (an optimiser step or a weights load bumps a
    tensor's version counter), so a worker stacks once per published update, not once per step."""

    def __init__(self, agents: Sequence[RoleAgent]) -> None:
        if not fusable(agents):
            raise ValueError("FusedRoles needs two or more agents of one shape (fusable)")
        self.agents = list(agents)
        self._params = [p for a in self.agents for p in a.parameters()]
        self._key: tuple[int, ...] | None = None
        self._w = cast(_Weights, {})  # stacked on the first _weights() call

    def _weights(self) -> _Weights:
        key = tuple(p._version for p in self._params)
        if key != self._key:
            self._w, self._key = self._stack(), key
        return self._w

    def _stack(self) -> _Weights:
        # fusable: every agent has a MoP and an LSTM cell, and all agree on their critic's kind
        agents, mops = self.agents, [cast(MixtureOfPolicies, a.mop) for a in self.agents]
        n, hid, ind = mops[0].w1.shape
        width = max(m.w2.shape[1] for m in mops)
        cells = [cast(nn.LSTMCell, a.lstm) for a in agents]
        with torch.no_grad():
            return {
                "fc": _stacked([a.encoder.fc for a in agents]),
                "mlp": _stacked_mlp([a.mlp for a in agents]),
                "lstm_b": torch.stack([c.bias_ih + c.bias_hh for c in cells]).unsqueeze(1),
                "lstm_ih": torch.stack([c.weight_ih for c in cells]).transpose(1, 2).contiguous(),
                "lstm_hh": torch.stack([c.weight_hh for c in cells]).transpose(1, 2).contiguous(),
                "gate": _stacked([m.gate for m in mops]),
                "w1": torch.stack([m.w1.reshape(n * hid, ind) for m in mops]).transpose(1, 2).contiguous(),
                "b1": torch.stack([m.b1.reshape(n * hid) for m in mops]).unsqueeze(1),
                # Second layers padded to the widest role's output (its extra rows zero): [R, n, h, width].
                "w2": torch.stack([F.pad(m.w2, (0, 0, 0, width - m.w2.shape[1])) for m in mops])
                .transpose(2, 3)
                .contiguous(),
                "b2": torch.stack([F.pad(m.b2, (0, width - m.b2.shape[1])) for m in mops]).unsqueeze(2),
                "value": (
                    None
                    if agents[0].value_head is None
                    else _stacked_mlp([cast(nn.Module, a.value_head) for a in agents])
                    if agents[0].separate_critic
                    else _stacked([cast(nn.Linear, a.value_head) for a in agents])
                ),
            }

    @torch.inference_mode()
    def step(
        self,
        features: torch.Tensor,
        vec: torch.Tensor,
        states: Sequence[LSTMState],
        privileged: torch.Tensor | None = None,
    ) -> list[StepOutput]:
        """``agent.step(frame, vec, <no extra>, state, False, features, privileged)`` for each agent at once:
        features [B, F] of the shared backbone, vec [B, 3], each agent's state ([B, L], [B, L])."""
        agents, w = self.agents, self._weights()
        R, B = len(agents), features.shape[0]
        proj = torch.relu(_affine(features.expand(R, B, -1), w["fc"]))
        inputs = torch.cat([proj, (vec * agents[0].vec_scale).expand(R, B, -1)], dim=-1)  # [R, B, D]
        x = _mlp(inputs, w["mlp"])

        # The LSTM cell (torch's gate order i, f, g, o), every role's in one pass.
        h0 = torch.stack([s[0] for s in states])
        c0 = torch.stack([s[1] for s in states])
        gates = torch.baddbmm(w["lstm_b"], x, w["lstm_ih"]).baddbmm_(h0, w["lstm_hh"])
        i, f, g, o = gates.chunk(4, dim=-1)
        c = torch.sigmoid(f) * c0 + torch.sigmoid(i) * torch.tanh(g)
        z = torch.sigmoid(o) * torch.tanh(c)

        # MoP, dense: every expert of every role, mixed by the gate's renormalised top-K weights.
        mop = cast(MixtureOfPolicies, agents[0].mop)  # fusable: every agent has a MoP
        logits = _affine(z, w["gate"])  # [R, B, n]
        top, experts = logits.topk(mop.k, dim=-1)
        mix = torch.zeros_like(logits).scatter_(-1, experts, torch.softmax(top, dim=-1))
        n, hid, _ = mop.w1.shape
        hidden = torch.tanh(torch.baddbmm(w["b1"], z, w["w1"])).view(R, B, n, hid)
        per_expert = mop.activation(torch.matmul(hidden.transpose(1, 2), w["w2"]) + w["b2"])  # [R, n, B, width]
        params = torch.matmul(mix.unsqueeze(2), per_expert.transpose(1, 2)).squeeze(2)  # [R, B, width]

        if w["value"] is None:
            values = z.new_zeros(R, B)
        elif not agents[0].separate_critic:
            values = _affine(z, cast(StackedLinear, w["value"])).squeeze(-1)
        else:
            parts = [inputs, z]
            if agents[0].privileged_dim:
                pd = agents[0].privileged_dim
                priv = z.new_zeros(B, pd) if privileged is None else privileged[..., :pd]
                parts.append(priv.expand(R, B, -1))
            values = _mlp(torch.cat(parts, dim=-1), cast(StackedMLP, w["value"])).squeeze(-1)

        steps = []
        for r, agent in enumerate(agents):
            alpha, beta = params[r, :, : 2 * agent.action_dim].chunk(2, dim=-1)
            vis = None if agent.visibility_head is None else agent.visibility_head(z[r]).squeeze(-1)
            steps.append(StepOutput(alpha, beta, values[r], (z[r], c[r]), experts[r], vis))
        return steps


def _stacked(layers: Sequence[nn.Linear]) -> StackedLinear:
    """Each role's linear layer as (bias [R, 1, out], weight transposed [R, in, out]) for ``_affine``."""
    return (
        torch.stack([layer.bias for layer in layers]).unsqueeze(1),
        torch.stack([layer.weight for layer in layers]).transpose(1, 2).contiguous(),
    )


def _stacked_mlp(modules: Sequence[nn.Module]) -> StackedMLP:
    """An nn.Sequential of Linear and Tanh layers (``_plain``; ``fusable`` admits no other), the same for
    every role: stacked linears and "tanh"."""
    per_role = [list(m.children()) for m in modules]
    return [
        _stacked([cast(nn.Linear, layers[i]) for layers in per_role]) if isinstance(layer, nn.Linear) else "tanh"
        for i, layer in enumerate(per_role[0])
    ]


def _affine(x: torch.Tensor, stacked: StackedLinear) -> torch.Tensor:
    """x [R, B, in] through each role's own linear layer -> [R, B, out]."""
    return torch.baddbmm(stacked[0], x, stacked[1])


def _mlp(x: torch.Tensor, layers: StackedMLP) -> torch.Tensor:
    for layer in layers:
        x = torch.tanh(x) if layer == "tanh" else _affine(x, cast(StackedLinear, layer))
    return x
