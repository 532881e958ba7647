"""One role agent (paper, "Framework architecture"): encoder → MLP → LSTM → policy head + value head.

``e_o = MLP(encoded frame, speed, acceleration, steering[, extra])``, ``h_i, e_i = LSTM(h_{i−1}, e_o)``,
``a_i ~ Beta-on-Box(MoP(e_i))``, ``V(e_i)`` linear. The navigation agent of CSAOT also sees the
first layer's ESTIMATES of the same step (``extra``, 8 numbers, see ``navigation_extra``): each
first-layer agent's mean action (its exploration is for its own learning, not noise for navigation
to decode) and a target-visible estimate.

Critic (``agents.critic``): ``separate`` (default) is an MLP of its own on the actor's features and
memory with the gradient stopped, so value regression does not train the actor's trunk; with
``privileged`` it also reads the simulator's state (``csaot_dist.env.truth.privileged_vector``,
asymmetric actor-critic, ``*-gt`` methods only). Otherwise the paper's shared trunk with a linear
value head. A first-layer agent with ``agents.first_layer=supervised`` has no critic; detection then
also has a visibility head (a logit, trained on the frame's true visibility).

Ablations: ``use_lstm=False`` replaces the LSTM with identity (the state stays zeros);
``use_mop=False`` — and always the SingleAgent baseline — uses one plain MLP head, built exactly
like a single expert.

Two entry points share every layer: ``step`` (one observation per env, the worker) and
``evaluate`` (whole fragments as sequences, the learner), which reset the LSTM state where
``start`` is set and otherwise carry it, so ``evaluate`` reproduces the rollout's log-probs.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from torch import nn

from csaot_dist.agents.distributions import BoxBeta, concentration
from csaot_dist.agents.encoders import Backbone, build_encoder
from csaot_dist.agents.mop import MixtureOfPolicies
from csaot_dist.agents.roles import (  # noqa: F401  (re-exported: the roles' interface)  # noqa: F401  (re-exported)
    NAVIGATION_EXTRA_DIM,
    EvalOutput,
    LSTMState,
    StepOutput,
    base_method,
    box_visible,
    extra_dim,
    navigation_extra,
    obs_vector,
    roles_for,
)
from csaot_dist.config import AgentsConfig, EnvConfig
from csaot_dist.env.spaces import FIRST_LAYER, NAV_BOUND, action_space
from csaot_dist.env.truth import MOVER_DIM, PRIVILEGED_BASE_DIM, PRIVILEGED_DIM


def _linear(i: int, o: int, gain: float) -> nn.Linear:
    layer = nn.Linear(i, o)
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


class RoleAgent(nn.Module):
    # Buffers registered in __init__ (annotated here for the type checker only).
    low: torch.Tensor
    high: torch.Tensor
    log_scale: torch.Tensor
    vec_scale: torch.Tensor

    def __init__(self, role: str, agents_cfg: AgentsConfig, env_cfg: EnvConfig, backbone: Backbone | None = None):
        super().__init__()
        self.role, self.method = role, agents_cfg.method
        # agents.mover_input (a diagnostic): navigation's extra also carries the privileged nearest-mover state.
        self.mover_input = agents_cfg.mover_input and role == "navigation"
        self.reads_estimates = extra_dim(role, self.method) > 0  # CSAOT navigation: the first layer's estimates
        # agents.lidar_input: navigation's extra also carries the LIDAR scan (obs["lidar"]), after the above,
        # and with env.lidar_rate its change since the last step (obs["lidar_rate"]) after that.
        self.lidar_input = agents_cfg.lidar_input and role == "navigation"
        self.lidar_rate = self.lidar_input and env_cfg.lidar_rate
        self.extra_dim = (
            extra_dim(role, self.method)
            + (MOVER_DIM if self.mover_input else 0)
            + env_cfg.lidar_rays * (int(self.lidar_input) + int(self.lidar_rate))
        )
        # Where the scan sits in the extra input (the imitation term's obstacle weights read it), or None.
        scan_at = extra_dim(role, self.method) + (MOVER_DIM if self.mover_input else 0)
        self.lidar_slice = slice(scan_at, scan_at + env_cfg.lidar_rays) if self.lidar_input else None
        space = action_space(role, env_cfg.lidar_range)
        self.action_dim = int(space.shape[0])
        margin = agents_cfg.navigation_margin if role == "navigation" else 0.0  # the env clips what lies beyond
        self.action_low = (space.low - margin).astype(np.float32)
        self.action_high = (space.high + margin).astype(np.float32)
        self.register_buffer("low", torch.from_numpy(self.action_low.copy()), persistent=False)
        self.register_buffer("high", torch.from_numpy(self.action_high.copy()), persistent=False)
        self.register_buffer("log_scale", torch.log(self.high - self.low).sum(), persistent=False)
        # Speed, acceleration and steering scaled to about [-1, 1].
        scale = np.array([1.0 / env_cfg.max_speed, 1.0 / NAV_BOUND, 1.0 / NAV_BOUND], np.float32)
        self.register_buffer("vec_scale", torch.from_numpy(scale), persistent=False)
        #: trained by regression on the frame's ground truth instead of PPO (agents.first_layer=supervised)
        self.supervised = agents_cfg.first_layer == "supervised" and role in FIRST_LAYER

        self.encoder = build_encoder(agents_cfg.encoder, cast(tuple[int, int], tuple(env_cfg.frame_size)), backbone)
        h = agents_cfg.mlp_hidden
        self.mlp = nn.Sequential(
            _linear(agents_cfg.encoder.feature_dim + 3 + self.extra_dim, h, 2**0.5),
            nn.Tanh(),
            _linear(h, h, 2**0.5),
            nn.Tanh(),
        )
        self.state_dim = agents_cfg.lstm_hidden
        # An LSTMCell, stepped in a loop in both paths: at batch size 1 it costs a fraction of nn.LSTM.
        self.lstm = nn.LSTMCell(h, agents_cfg.lstm_hidden) if agents_cfg.use_lstm else None
        if self.lstm is not None:
            for name, p in self.lstm.named_parameters():
                if "weight" in name:
                    nn.init.orthogonal_(p, 1.0)
                else:
                    nn.init.zeros_(p)
        core = agents_cfg.lstm_hidden if agents_cfg.use_lstm else h
        self.core_dim, self.input_dim = core, agents_cfg.encoder.feature_dim + 3 + self.extra_dim

        self.use_mop = agents_cfg.use_mop and base_method(self.method) == "csaot"
        out = 2 * self.action_dim  # α and β per action dimension
        if self.use_mop:
            self.mop: MixtureOfPolicies | None = MixtureOfPolicies(core, out, agents_cfg.mop, activation=concentration)
            self.head: nn.Module | None = None
        else:
            self.mop = None
            self.head = nn.Sequential(
                _linear(core, agents_cfg.mop.hidden, 2**0.5), nn.Tanh(), _linear(agents_cfg.mop.hidden, out, 0.01)
            )
        self.visibility_head = _linear(core, 1, 0.01) if (self.supervised and role == "detection") else None
        # agents.mover_aux: the memory's output predicts the nearest mover's privileged state (training only).
        self.mover_head = _linear(core, MOVER_DIM, 1.0) if (agents_cfg.mover_aux > 0 and role == "navigation") else None
        # The critic: none for a supervised agent, a separate MLP (gradient stopped at its inputs), or
        # the paper's linear head on the shared trunk.
        crit = agents_cfg.critic
        # The leading part of privileged_vector it reads: the moving obstacles only with critic.movers.
        self.privileged_dim = (PRIVILEGED_DIM if crit.movers else PRIVILEGED_BASE_DIM) if crit.privileged else 0
        self.separate_critic = crit.separate and not self.supervised
        self.value_head: nn.Module | None
        if self.supervised:
            self.value_head = None
        elif self.separate_critic:
            width = agents_cfg.encoder.feature_dim + 3 + self.extra_dim + core + self.privileged_dim
            self.value_head = nn.Sequential(
                _linear(width, crit.hidden, 2**0.5),
                nn.Tanh(),
                _linear(crit.hidden, crit.hidden, 2**0.5),
                nn.Tanh(),
                _linear(crit.hidden, 1, 1.0),
            )
        else:
            self.value_head = _linear(core, 1, 1.0)

    # ------------------------------------------------------------------------------------ pieces
    def initial_state(self, batch: int = 1) -> LSTMState:
        z = torch.zeros(batch, self.state_dim, device=self.low.device)
        return z, z.clone()

    def distribution(self, alpha: torch.Tensor, beta: torch.Tensor) -> BoxBeta:
        return BoxBeta(alpha, beta, self.low, self.high, self.log_scale)

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames [N, H, W, 3] -> the encoder's backbone features (computed once per frame and
        reused for every role and epoch when the backbone is shared and frozen)."""
        return self.encoder.backbone_features(frames)

    def _embed(
        self,
        frames: torch.Tensor,
        vec: torch.Tensor,
        extra: torch.Tensor,
        backbone_features: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """[N, H, W, 3] uint8, [N, 3], [N, E] -> (MLP output [N, mlp_hidden], its input [N, D])."""
        feats = self.encoder.backbone_features(frames) if backbone_features is None else backbone_features
        x = torch.cat([self.encoder.project(feats), vec * self.vec_scale, extra], dim=-1)
        return self.mlp(x), x

    def _recur(self, x: torch.Tensor, state: LSTMState, start: torch.Tensor | None) -> tuple[torch.Tensor, LSTMState]:
        """One memory step for a batch: [B, h]; the state is zeroed where ``start`` [B] (bool) is set."""
        if self.lstm is None:
            return x, state
        if start is not None:
            keep = (~start).to(x.dtype).unsqueeze(-1)
            state = (state[0] * keep, state[1] * keep)
        h, c = self.lstm(x, state)
        return h, (h, c)

    fused_replay = (
        True  # False: step the cell through t (the reference the fused path is tested and benchmarked against)
    )

    def _replay_stepped(self, x: torch.Tensor, start: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
        state, zs = (h0, c0), []
        for t in range(x.shape[1]):
            z, state = self._recur(x[:, t], state, start[:, t])
            zs.append(z)
        return torch.stack(zs, dim=1)

    def _replay(self, x: torch.Tensor, start: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
        """The memory over whole sequences: x [B, T, h], start [B, T] -> [B, T, core]. The same function
        as stepping ``_recur`` through t (the state zeroed in a row where it starts an episode), computed
        as ONE fused multi-step LSTM call: each row is cut into its segments between episode starts, the
        segments are laid out as rows of their own (padded at the end, which an LSTM's earlier outputs never
        see), a segment that begins an episode starts from zeros and a row's first segment otherwise from
        the stored state, and the outputs are gathered back into place."""
        if self.lstm is None:
            return x
        if not self.fused_replay:
            return self._replay_stepped(x, start, h0, c0)
        B, T, H = x.shape
        cell = self.lstm
        weights = [cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh]  # nn.LSTM's layer-0 layout
        begins = start.clone()
        begins[:, 0] = True  # every row's first step begins a segment (from h0 unless it starts an episode)
        flat = begins.flatten()
        first = torch.nonzero(flat).flatten()  # [S] flat index of each segment's first step
        seg = flat.long().cumsum(0) - 1  # [B*T] the segment of every step (segments never span rows)
        pos = torch.arange(B * T, device=x.device) - first[seg]  # the step's place in its segment
        length = int(pos.max()) + 1
        laid = x.new_zeros(first.numel(), length, H).index_put((seg, pos), x.flatten(0, 1))
        carry = ((first % T) == 0) & ~start.flatten()[first]  # a row's first segment that continues an episode
        row, carry = first // T, carry.unsqueeze(-1)
        h = torch.where(carry, h0[row], h0.new_zeros(()))
        c = torch.where(carry, c0[row], c0.new_zeros(()))
        # torch.lstm(input, (h, c), params, has_biases, num_layers, dropout, train, bidirectional, batch_first)
        z, _, _ = torch.lstm(laid, (h.unsqueeze(0), c.unsqueeze(0)), weights, True, 1, 0.0, self.training, False, True)
        return z[seg, pos].view(B, T, -1)

    def _value(self, z: torch.Tensor, inputs: torch.Tensor, privileged: torch.Tensor | None) -> torch.Tensor:
        """[N, core], [N, D], [N, P] | None -> [N] (zeros for a supervised agent, which has no critic)."""
        if self.value_head is None:
            return z.new_zeros(z.shape[0])
        if not self.separate_critic:
            return self.value_head(z).squeeze(-1)
        parts = [inputs.detach(), z.detach()]
        if self.privileged_dim:
            if privileged is None:  # acting without the simulator's state (evaluation): values unused
                privileged = z.new_zeros(z.shape[0], self.privileged_dim)
            parts.append(privileged[..., : self.privileged_dim])
        return self.value_head(torch.cat(parts, dim=-1)).squeeze(-1)

    def _heads(
        self, z: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
        """[N, core] -> α [N, A], β [N, A], experts [N, K] | None, load-balancing loss, visibility [N] | None."""
        if self.mop is not None:
            mix = self.mop(z, generator=generator)
            params, experts, lb = mix.params, mix.experts, mix.load_balance_loss
        else:
            assert self.head is not None
            params, experts, lb = concentration(self.head(z)), None, z.new_zeros(())
        alpha, beta = params.chunk(2, dim=-1)
        vis = None if self.visibility_head is None else self.visibility_head(z).squeeze(-1)
        return alpha, beta, experts, lb, vis

    # ------------------------------------------------------------------------------- entry points
    def step(
        self,
        frame: torch.Tensor,
        vec: torch.Tensor,
        extra: torch.Tensor,
        state: LSTMState,
        start: bool,
        backbone_features: torch.Tensor | None = None,
        privileged: torch.Tensor | None = None,
    ) -> StepOutput:
        """One observation per env: frame [B, H, W, 3] uint8, vec [B, 3], extra [B, E], state [B, L] each;
        ``start`` zeroes the state of the whole batch (``Policy.act_batch`` zeroes rows itself);
        ``privileged`` [B, P] feeds a privileged critic only."""
        x, inputs = self._embed(frame, vec, extra, backbone_features)
        z, state = self._recur(x, self.initial_state(x.shape[0]) if start else state, None)
        alpha, beta, experts, _, vis = self._heads(z)
        return StepOutput(alpha, beta, self._value(z, inputs, privileged), state, experts, vis)

    def evaluate(
        self,
        frames: torch.Tensor,
        vec: torch.Tensor,
        extra: torch.Tensor,
        actions: torch.Tensor,
        start: torch.Tensor,
        h0: torch.Tensor,
        c0: torch.Tensor,
        generator: torch.Generator | None = None,
        privileged: torch.Tensor | None = None,
        backbone_features: torch.Tensor | None = None,
    ) -> EvalOutput:
        """Whole sequences: frames [B, T, H, W, 3], vec [B, T, 3], extra [B, T, E], actions [B, T, A],
        start [B, T] bool, h0/c0 [B, L] (the state before step 0, as the rollout stored it),
        privileged [B, T, P] (privileged critic), backbone_features [B, T, F] (precomputed, frozen)."""
        B, T = actions.shape[:2]
        feats = None if backbone_features is None else backbone_features.flatten(0, 1)
        x, inputs = self._embed(frames.flatten(0, 1), vec.flatten(0, 1), extra.flatten(0, 1), feats)
        x = x.view(B, T, -1)
        z = self._replay(x, start, h0, c0).flatten(0, 1)
        alpha, beta, experts, lb, vis = self._heads(z, generator)
        value = self._value(z, inputs, None if privileged is None else privileged.flatten(0, 1))
        dist = self.distribution(alpha, beta)
        return EvalOutput(
            logprob=dist.log_prob(actions.flatten(0, 1)).view(B, T),
            entropy=dist.entropy().view(B, T),
            value=value.view(B, T),
            load_balance_loss=lb,
            experts=None if experts is None else experts.view(B, T, -1),
            mean=(self.low + (self.high - self.low) * alpha / (alpha + beta)).view(B, T, -1),
            visibility=None if vis is None else vis.view(B, T),
            alpha=alpha.view(B, T, -1),
            beta=beta.view(B, T, -1),
            core=z.view(B, T, -1),
            inputs=inputs.view(B, T, -1),
        )

    # ------------------------------------------------------------------------------------ weights
    def _shipped(self, key: str) -> bool:
        # A frozen backbone is loaded from its local file everywhere; it never travels or checkpoints.
        return not (self.encoder.shared_backbone and key.startswith("encoder.backbone."))

    def role_weights(self) -> dict[str, torch.Tensor]:
        """The trainable state: CPU, contiguous copies (safe to serialise with safetensors)."""
        return {
            k: v.detach().to("cpu", copy=True).contiguous() for k, v in self.state_dict().items() if self._shipped(k)
        }

    def load_role_weights(self, tensors: dict[str, torch.Tensor]) -> None:
        """Load ``role_weights`` output strictly: same keys, shapes and dtypes, or a ValueError naming them."""
        expected = self.check_role_weights(tensors)
        with torch.no_grad():
            for k, v in expected.items():
                v.copy_(tensors[k])

    def check_role_weights(self, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """This agent's shipped tensors, once ``tensors`` is shown to fit them (keys, shapes, dtypes); else a
        ValueError naming what does not."""
        expected = {k: v for k, v in self.state_dict().items() if self._shipped(k)}
        missing = sorted(set(expected) - set(tensors))
        unexpected = sorted(set(tensors) - set(expected))
        wrong = [
            f"{k}: got {tuple(tensors[k].shape)} {tensors[k].dtype}, expected {tuple(v.shape)} {v.dtype}"
            for k, v in expected.items()
            if k in tensors and (tensors[k].shape != v.shape or tensors[k].dtype != v.dtype)
        ]
        if missing or unexpected or wrong:
            raise ValueError(
                f"weights do not fit the {self.role} agent: missing {missing}, unexpected {unexpected}, "
                f"mismatched {wrong}"
            )
        return expected
