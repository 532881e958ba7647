"""The worker-side policy: every role agent of a method, acting together on one observation.

CSAOT is a two-layer hierarchy: detection, movement and obstacle act on the observation; navigation
then acts on the observation plus those three agents' estimates of the SAME step (their mean
actions and a visible estimate, ``navigation_extra``), and its action drives the vehicle.
SingleAgent has the navigation agent alone (no extra input). A supervised first-layer agent
(``agents.first_layer=supervised``) acts with its estimate itself (no exploration: it does not learn
from its actions' rewards).

Sampling uses a numpy ``Generator`` (the worker's, or the policy's own seeded one), so a rollout is
reproducible from its seed. ε-greedy exploration and its exact behaviour log-probs are defined in
``csaot_dist.agents.distributions``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

import numpy as np
import torch
from torch import nn

from csaot_dist.agents.distributions import behaviour_log_prob, beta_mode, log_prob_rows, sample_rows
from csaot_dist.agents.encoders import Backbone, load_backbone
from csaot_dist.agents.fused import FusedRoles, fusable
from csaot_dist.agents.role_agent import RoleAgent, StepOutput, box_visible, navigation_extra, obs_vector, roles_for
from csaot_dist.config import AgentsConfig, EnvConfig
from csaot_dist.env.spaces import FIRST_LAYER, ROLES
from csaot_dist.env.truth import MOVER_STATE

if TYPE_CHECKING:
    from collections.abc import Mapping

    from csaot_dist.agents.encoders import PretrainedEncoder, ResNetEncoder

State = dict[str, tuple[np.ndarray, np.ndarray]]  # role -> (h, c), float32 [lstm_hidden]


@dataclass
class ActOutput:
    actions: dict[str, np.ndarray] = field(default_factory=dict)  # float32, in the role's action Box
    logprob: dict[str, float] = field(default_factory=dict)  # log μ(action): the behaviour policy
    logprob_pi: dict[str, float] = field(default_factory=dict)  # log π(action) of the acting weights, no ε
    value: dict[str, float] = field(default_factory=dict)
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # float32 [extra_dim(role)]
    state: State = field(default_factory=dict)  # after this step
    features: np.ndarray | None = None  # float32 [F]: the shared frozen backbone's features (``shared_features``)


def build_role_agent(
    role: str, agents_cfg: AgentsConfig, env_cfg: EnvConfig, seed: int = 0, backbone: Backbone | None = None
) -> RoleAgent:
    """A role agent whose initial weights depend only on (seed, role); the global RNG is left alone."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed * len(ROLES) + ROLES.index(role))
        return RoleAgent(role, agents_cfg, env_cfg, backbone)


class Policy(nn.Module):
    def __init__(self, agents: dict[str, RoleAgent], lidar_range: float, seed: int = 0, action_point: str = "mean"):
        super().__init__()
        #: agents.action_point: a PPO role's deterministic action, its Beta's mean or its mode
        self.action_point = action_point
        self.agents = nn.ModuleDict(agents)
        self.roles: tuple[str, ...] = tuple(agents)
        self.lidar_range = lidar_range
        self._rng = np.random.default_rng(seed)
        self.eval()  # acting never adds gate noise
        #: agents.mover_input (a diagnostic): act needs ``privileged`` for an actor too, evaluation included
        self.reads_privileged = any(a.mover_input for a in agents.values())
        #: step the first layer's agents as one batched pass per layer where their shapes allow (agents/fused.py);
        #: False: one pass per role (the reference the fused pass is tested and benchmarked against)
        self.fuse_first_layer = True
        self._fused: tuple[tuple[bool, ...], tuple[str, ...], FusedRoles | None] | None = None

    def _first_layer_fusion(self) -> tuple[tuple[str, ...], FusedRoles | None]:
        """The first-layer roles that ``act_batch`` steps together and their ``FusedRoles`` (none: ``(), None``),
        decided once per train/eval mode."""
        modes = tuple(a.training for a in self.agents.values())
        if self._fused is None or self._fused[0] != modes:
            roles = tuple(r for r in self.roles if r in FIRST_LAYER)
            agents = [cast(RoleAgent, self.agents[r]) for r in roles]
            self._fused = (modes, roles, FusedRoles(agents)) if fusable(agents) else (modes, (), None)
        return self._fused[1], self._fused[2]

    def initial_state(self) -> State:
        return {
            r: (np.zeros(a.state_dim, np.float32), np.zeros(a.state_dim, np.float32))
            for r, a in cast("Mapping[str, RoleAgent]", self.agents).items()
        }

    def act(
        self,
        obs: dict[str, np.ndarray],
        state: State | None,
        start: bool,
        deterministic: bool = False,
        epsilon: dict[str, float] | None = None,
        rng: np.random.Generator | None = None,
        privileged: np.ndarray | None = None,
    ) -> ActOutput:
        """Act on one env observation. ``start``: first step of an episode (the LSTM state is reset).

        ``deterministic`` returns each Beta's mean and ignores ε (its log-prob is then log π).
        ``epsilon`` maps role -> ε of that role's learner (missing roles: 0). ``privileged`` (float32
        [PRIVILEGED_DIM]) reaches a privileged critic only, never an actor, except with the diagnostic
        ``agents.mover_input`` (``reads_privileged``).
        """
        return self.act_batch(
            [obs], [state], [start], deterministic, epsilon, rng, None if privileged is None else [privileged]
        )[0]

    @torch.inference_mode()
    def act_batch(
        self,
        obs: list[dict[str, np.ndarray]],
        states: Sequence[State | None],
        starts: list[bool],
        deterministic: bool = False,
        epsilon: dict[str, float] | None = None,
        rng: np.random.Generator | None = None,
        privileged: list[np.ndarray] | None = None,
    ) -> list[ActOutput]:
        """``act`` for several envs in one forward pass per agent (one row per env, in order).

        Per-call overhead, not FLOPs, dominates inference at these sizes, so a worker with several
        envs steps them together. Row i's result equals ``act(obs[i], states[i], starts[i])`` up to
        float rounding; actions are sampled row by row from ``rng``, so with one env the draws match.
        """
        if not (len(obs) == len(states) == len(starts)) or not obs:
            raise ValueError(
                f"act_batch needs equally many observations, states and starts (>= 1), got "
                f"{len(obs)}, {len(states)}, {len(starts)}"
            )
        for i, (st, s0) in enumerate(zip(states, starts, strict=True)):
            if st is None and not s0:
                raise ValueError(f"act needs the previous state unless start=True (row {i})")
        rng = self._rng if rng is None else rng
        B = len(obs)
        device = next(self.parameters()).device
        frame = torch.from_numpy(np.stack([np.asarray(o["frame"], dtype=np.uint8) for o in obs])).to(device)
        vec = torch.from_numpy(np.stack([obs_vector(o) for o in obs])).to(device)
        zeros = self.initial_state()
        outs = [ActOutput() for _ in range(B)]
        shared: dict[int, torch.Tensor] = {}  # a frozen backbone shared by agents runs once per step
        priv = None if privileged is None else torch.from_numpy(np.stack(privileged).astype(np.float32)).to(device)
        estimates: list[dict[str, np.ndarray]] = [{} for _ in range(B)]
        visible = [1.0] * B
        # each role's (h, c) per row entering this step
        entering = {
            role: [zeros[role] if s0 else st[role] for st, s0 in zip(states, starts, strict=True)]  # type: ignore[index]
            for role in self.roles
        }

        def stacked(role: str) -> tuple[torch.Tensor, torch.Tensor]:
            hc = entering[role]
            return (
                torch.from_numpy(np.stack([x[0] for x in hc])).to(device),
                torch.from_numpy(np.stack([x[1] for x in hc])).to(device),
            )

        prestepped: dict[str, StepOutput] = {}  # role -> its step in the fused first-layer pass
        fused, fusion = self._first_layer_fusion() if self.fuse_first_layer else ((), None)
        if fusion is not None:
            first = cast(RoleAgent, self.agents[fused[0]])
            # fused agents share one frozen backbone, so their encoder is not a ConvEncoder
            first_encoder = cast("ResNetEncoder | PretrainedEncoder", first.encoder)
            fused_features = first_encoder.backbone_features(frame)
            shared[id(first_encoder.backbone)] = fused_features
            prestepped = dict(
                zip(fused, fusion.step(fused_features, vec, [stacked(r) for r in fused], priv), strict=True)
            )
        for role in self.roles:
            agent = cast(RoleAgent, self.agents[role])
            extra = np.stack(
                [
                    navigation_extra(estimates[i], visible[i], self.lidar_range)
                    if agent.reads_estimates
                    else np.zeros(0, np.float32)
                    for i in range(B)
                ]
            )
            if agent.mover_input:  # agents.mover_input, a diagnostic: the privileged nearest-mover state
                if privileged is None:
                    raise ValueError(
                        f"the {role} agent reads the privileged mover state (agents.mover_input, a "
                        "diagnostic): act needs privileged=privileged_vector(info, ...)"
                    )
                movers = np.stack([np.asarray(p, np.float32)[MOVER_STATE] for p in privileged])
                extra = np.concatenate([extra, movers], axis=1)
            # agents.lidar_input: the tracker's LIDAR scan; env.lidar_rate: its change since the last step, after it
            for key, reads, needs in (
                ("lidar", agent.lidar_input, "the LIDAR scan (agents.lidar_input)"),
                ("lidar_rate", agent.lidar_rate, "the LIDAR scan's rate (env.lidar_rate)"),
            ):
                if reads:
                    if any(key not in o for o in obs):
                        raise ValueError(
                            f"the {role} agent reads {needs}: the observation has no '{key}' "
                            f"(env.lidar_observation=true{', env.lidar_rate=true' if key == 'lidar_rate' else ''})"
                        )
                    extra = np.concatenate([extra, np.stack([np.asarray(o[key], np.float32) for o in obs])], axis=1)
            step = prestepped.get(role)
            if step is None:
                features: torch.Tensor | None = None
                if agent.encoder.shared_backbone:  # a ResNetEncoder or PretrainedEncoder (never a ConvEncoder)
                    backbone_key = id(cast("ResNetEncoder | PretrainedEncoder", agent.encoder).backbone)
                    if backbone_key not in shared:
                        shared[backbone_key] = agent.encoder.backbone_features(frame)
                    features = shared[backbone_key]
                step = agent.step(
                    frame,
                    vec,
                    torch.from_numpy(extra).to(device),
                    stacked(role),
                    False,
                    features,
                    priv if agent.privileged_dim else None,
                )
            alpha, beta = step.alpha.cpu().numpy(), step.beta.cpu().numpy()
            value = step.value.cpu().numpy()
            h_out, c_out = step.state[0].cpu().numpy(), step.state[1].cpu().numpy()
            vis = None if step.visibility is None else torch.sigmoid(step.visibility).cpu().numpy()
            low, high = agent.action_low, agent.action_high
            eps = 0.0 if (deterministic or agent.supervised) else float((epsilon or {}).get(role, 0.0))
            # Every row at once (per-row numpy calls cost more than the role's forward pass).
            means = np.clip((low + (high - low) * alpha / (alpha + beta)).astype(np.float32), low, high)
            if agent.supervised or (deterministic and self.action_point == "mean"):
                actions = means
            elif deterministic:
                actions = np.clip((low + (high - low) * beta_mode(alpha, beta)).astype(np.float32), low, high)
            else:
                actions = sample_rows(alpha, beta, low, high, eps, rng)
            log_pis = log_prob_rows(alpha, beta, low, high, actions).tolist()
            for i, out in enumerate(outs):
                mean, log_pi = means[i], log_pis[i]
                out.actions[role] = actions[i]
                out.logprob[role] = behaviour_log_prob(log_pi, eps, low, high)
                out.logprob_pi[role] = float(log_pi)
                out.value[role] = float(value[i])
                out.extra[role] = extra[i]
                out.state[role] = (h_out[i].copy(), c_out[i].copy())
                estimates[i][role] = mean
                if role == "detection":
                    visible[i] = float(vis[i]) if vis is not None else box_visible(mean)
        if self.shared_features and shared:
            (feats,) = shared.values()
            for out, row in zip(outs, feats.cpu().numpy(), strict=True):
                out.features = row
        return outs

    @property
    def shared_features(self) -> bool:
        """Whether every role reads one frozen backbone, whose features of a frame then stand for the frame."""
        encoders = [cast(RoleAgent, a).encoder for a in self.agents.values()]
        # once every encoder shares its backbone, none is a ConvEncoder (which has no backbone)
        return (
            all(e.shared_backbone for e in encoders)
            and len({id(cast("ResNetEncoder | PretrainedEncoder", e).backbone) for e in encoders}) == 1
        )

    def role_weights(self, role: str) -> dict[str, torch.Tensor]:
        return self._agent(role).role_weights()

    def load_role_weights(self, role: str, tensors: dict[str, torch.Tensor]) -> None:
        self._agent(role).load_role_weights(tensors)

    def _agent(self, role: str) -> RoleAgent:
        if role not in self.agents:
            raise KeyError(f"this policy has roles {self.roles}, not {role!r}")
        return cast(RoleAgent, self.agents[role])


def build_policy(agents_cfg: AgentsConfig, env_cfg: EnvConfig, seed: int = 0) -> Policy:
    """All role agents of ``agents_cfg.method``, seeded; a frozen backbone (ResNet50, pre-trained CNN) is
    loaded once and shared."""
    backbone = load_backbone(agents_cfg.encoder, cast(tuple[int, int], tuple(env_cfg.frame_size)))
    roles = roles_for(agents_cfg.method)
    agents = {r: build_role_agent(r, agents_cfg, env_cfg, seed, backbone) for r in roles}
    return Policy(agents, env_cfg.lidar_range, seed, agents_cfg.action_point)
