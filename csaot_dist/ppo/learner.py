"""PPO for one role (decentralised training: every role has its own learner, model and optimizer).

Recurrent PPO in the style of CleanRL's ``ppo_atari_lstm``: a batch is a list of fragments; each
epoch shuffles them and splits them into minibatches of WHOLE fragments, each replayed as a
sequence from the LSTM state the worker stored before its first step (``h0``, ``c0``), with the
state reset wherever ``start`` marks an episode's first step.

The ratio is ``π_θ(a) / π_old(a)``, ``π_old`` the acting weights' own policy (``fragment.logprob_pi``),
so the clip is centred where the parameters were; the ε-greedy behaviour ``μ = (1 − ε)π_old + ε·U``
(``fragment.logprob``) is corrected by a truncated importance weight ``ρ = min(1, π_old/μ)`` on the
advantage (as V-trace truncates). Clipping ``π_θ/μ`` instead, as before, centred the trust region
away from the old parameters whenever ε > 0. The stored values (from the worker's critic) are the
GAE baseline and the reference of the optional value clip.

Returns are normalised (``ppo.normalize_returns``): the critic predicts ``(G − m) / s`` with running
mean ``m`` and std ``s`` of the returns; the stored values are mapped back to return units before
GAE. The first layer's task rewards are per step (a bandit), so its GAE uses
``ppo.first_layer_gamma`` (0 by default). An update stops its epochs early once a minibatch's
approx-KL passes ``ppo.target_kl``.

A supervised first-layer agent (``agents.first_layer=supervised``, ``csaot-gt``) is not trained by
PPO: its Beta mean regresses the ground truth of the frame it saw (``losses.supervised_loss``). The
losses are in ``ppo/losses.py``; this module is the update loop, the schedules and the state.

Schedules count env steps of this learner's data (``steps_seen``): the entropy bonus may move linearly
from ``ppo.entropy_coef`` to ``ppo.entropy_coef_final``, the learning rate from ``ppo.learning_rate`` to
``ppo.lr_final`` (``ppo.lr_decay_steps``; with ``ppo.lr_decay_clock`` the share of the run's wall-clock
budget used counts too, whichever is further along, told by the runtime), and with ``agents.teacher`` (``*-gt``) the
navigation loss adds ``coef · Σ((mean − teacher) / bound)²``, the squared gap between its Beta mean and
the scripted teacher's action on the same state (``fragment.teacher``), its weight falling linearly to 0:
imitation first, PPO fine-tuning after. With ``agents.teacher.aggregate`` the learner also keeps DAgger's
aggregated set of labelled fragments and takes imitation-only steps on it after each update (ppo/dagger.py).

Defaults versus the paper preset (``configs/paper/*.yaml``): the defaults use lr 3e-4 (the usual Adam
rate for PPO with a CNN + LSTM; 3e-3 often destabilises such models), ε = 0 (with ε = 0.99 almost every
early action is uniform, so π_θ/μ is far from 1 and mostly clipped — early updates then learn little,
and the Beta policy and entropy bonus explore anyway) and γ = 0.99 (bounded value targets). The
preset keeps the paper's lr 0.003, γ = 1, ε = 0.99 with decay 0.9.
"""

from __future__ import annotations

import functools
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from csaot_dist.agents import RoleAgent, build_role_agent, roles_for
from csaot_dist.config import Config
from csaot_dist.env.spaces import FIRST_LAYER
from csaot_dist.fragment import Fragment, FragmentError
from csaot_dist.ppo import checkpoint
from csaot_dist.ppo.agac import Adversary
from csaot_dist.ppo.batch import Batch, build_batch, stack_padded
from csaot_dist.ppo.checkpoint import CHECKPOINT_SCHEMA, CheckpointError  # noqa: F401  (re-exported)
from csaot_dist.ppo.dagger import ImitationSet
from csaot_dist.ppo.gae import gae
from csaot_dist.ppo.losses import imitation_loss, ppo_loss, supervised_loss
from csaot_dist.ppo.terms import RunningMoments, linear_schedule


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class PPOLearner:
    def __init__(self, role: str, cfg: Config, seed: int = 0):
        if role not in roles_for(cfg.agents.method):
            raise KeyError(
                f"role {role!r} has no learner in method {cfg.agents.method!r}; roles: {roles_for(cfg.agents.method)}"
            )
        self.role, self.cfg = role, cfg
        self.device = resolve_device(cfg.ppo.device)
        self.agent: RoleAgent = build_role_agent(role, cfg.agents, cfg.env, seed).to(self.device)
        self._params = [p for p in self.agent.parameters() if p.requires_grad]
        # fused: one kernel over the many small tensors, 0.36x foreach's step on CPU (the same update to float
        # rounding; ``csaot bench learner``).
        self.optimizer = torch.optim.Adam(self._params, lr=cfg.ppo.learning_rate, eps=1e-5, fused=True)
        self.adversary: Adversary | None = None  # AGAC (ppo.agac_coef), navigation only, learner-only
        if cfg.ppo.agac_coef > 0 and role == "navigation" and not self.agent.supervised:
            a = self.agent
            self.adversary = Adversary(a.input_dim, a.core_dim, a.action_dim, cfg.ppo.agac_hidden).to(self.device)
            self.adversary_optimizer = torch.optim.Adam(
                self.adversary.parameters(),
                lr=cfg.ppo.learning_rate * cfg.ppo.agac_adversary_lr_scale,
                eps=1e-5,
                fused=True,
            )
        self.dagger: ImitationSet | None = None  # agents.teacher.aggregate, navigation only
        if self.teacher_on and cfg.agents.teacher.aggregate > 0:
            self.dagger = ImitationSet(cfg.agents.teacher.aggregate, self.device)
        # ppo.weight_average: the Polyak average of the shipped weights, on the learner's device; never acts in training.
        self.average: dict[str, torch.Tensor] | None = None
        if cfg.ppo.weight_average is not None:
            self.average = {k: v.to(self.device) for k, v in self.agent.role_weights().items()}
        self.version = 0
        self.epsilon = float(cfg.ppo.epsilon_greedy)
        self.gamma = cfg.ppo.first_layer_gamma if role in FIRST_LAYER else cfg.ppo.gamma
        self.returns = RunningMoments()
        self.steps_seen = 0  # env steps of data consumed (ε decay interval)
        # ppo.lr_decay_clock: the share of the run's wall-clock budget used, told by the runtime (the learner keeps
        # no clock); lr_progress is how far the anneal has gone, never back, kept in the checkpoint.
        self.clock_progress = 0.0
        self.lr_progress = 0.0
        self._rng = np.random.default_rng(seed)  # minibatch shuffling
        self._gen = torch.Generator(device=self.device).manual_seed(seed)  # noisy-gate noise

    # ------------------------------------------------------------------------------------ update
    def update(self, fragments: list[Fragment]) -> dict[str, float]:
        """One update (epochs × minibatches of whole fragments); returns its metrics. The fragments are
        this role's and validated (``runtime.learner.RoleTrainer.add`` checks every one on its way in)."""
        if not fragments:
            raise ValueError("update needs at least one fragment")
        if wrong := sorted({f.role for f in fragments} - {self.role}):
            raise ValueError(f"the {self.role} learner was given fragments of role(s) {', '.join(wrong)}")
        agent, ppo = self.agent, self.cfg.ppo
        batch = self._batch(fragments)
        lag = float(np.mean(np.concatenate([self.version - f.policy_version for f in fragments])))

        if ppo.lr_decay_steps is not None or ppo.lr_decay_clock:
            self._set_learning_rate(self._annealed_rate())
        agent.train()
        sums: dict[str, list[float]] = defaultdict(list)
        routed = torch.zeros(agent.mop.n_experts if agent.mop is not None else 0, device=self.device)
        n_mb = min(ppo.minibatches, len(fragments))
        stopped_early = 0.0
        epochs = ppo.supervised_epochs if (agent.supervised and ppo.supervised_epochs) else ppo.epochs
        for _ in range(epochs):
            for mb in np.array_split(self._rng.permutation(len(fragments)), n_mb):
                idx = torch.as_tensor(mb, device=self.device)
                mask = batch.mask[idx].float()
                out = agent.evaluate(
                    batch.frame[idx],
                    batch.vec[idx],
                    batch.extra[idx],
                    batch.action[idx],
                    batch.start[idx],
                    batch.h0[idx],
                    batch.c0[idx],
                    generator=self._gen,
                    privileged=batch.privileged[idx] if agent.privileged_dim else None,
                    backbone_features=None if batch.features is None else batch.features[idx],
                )
                adversary_loss = None
                if agent.supervised:
                    loss, parts = supervised_loss(self.role, out, batch.truth[idx], mask, self.cfg.env.lidar_range)
                    loss = ppo.supervised_coef * loss + out.load_balance_loss
                    kl = 0.0
                else:
                    loss, parts, adversary_loss = ppo_loss(self, out, batch, idx, mask)
                    kl = parts["approx_kl"]
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = nn.utils.clip_grad_norm_(self._params, ppo.max_grad_norm)
                self.optimizer.step()
                if adversary_loss is not None:  # its own optimizer: never part of the actor's norm clip
                    self.adversary_optimizer.zero_grad(set_to_none=True)
                    adversary_loss.backward()
                    self.adversary_optimizer.step()

                with torch.no_grad():
                    for k, v in parts.items():
                        sums[k].append(v)
                    sums["grad_norm"].append(grad_norm.item())
                    if agent.mop is not None:
                        if agent.mop.noisy:
                            sums["load_balance_loss"].append(out.load_balance_loss.item())
                        chosen = out.experts[batch.mask[idx]]  # type: ignore[index]
                        routed += torch.bincount(chosen.flatten(), minlength=routed.numel()).float()
                # While imitating, the policy is meant to move to the teacher's labels: PPO's KL stop would
                # end most updates after a minibatch (it fired in 80-95 % of them in the first probe).
                imitating = self.teacher_on and self.teacher_coef > 0
                if ppo.target_kl is not None and kl > ppo.target_kl and not imitating:
                    stopped_early = 1.0
                    break
            if stopped_early:
                break
        if self.dagger is not None:
            self.dagger.add(batch)
            if self.teacher_coef > 0:
                for k, v in self._aggregate_steps().items():
                    sums[k].append(v)
        agent.eval()
        if self.average is not None:
            self._update_average()

        metrics = {k: float(np.mean(v)) for k, v in sums.items()}
        for i, share in enumerate((routed / routed.sum().clamp(min=1)).tolist()):
            metrics[f"expert_utilisation/{i}"] = share
        if not agent.supervised:
            valid = batch.mask
            returns, values = batch.ret[valid], batch.value[valid]
            var = returns.var(unbiased=False).item() if returns.numel() > 1 else 0.0
            metrics["explained_variance"] = (
                float("nan") if var == 0 else 1.0 - (returns - values).var(unbiased=False).item() / var
            )
            metrics["return_mean"], metrics["return_std"] = self.returns.mean, self.returns.std
            metrics["kl_early_stop"] = stopped_early
        metrics["mean_policy_lag"] = lag
        if ppo.lr_kl_target is not None and not agent.supervised:
            self._size_learning_rate(metrics["approx_kl"])
        metrics["learning_rate"] = self.learning_rate
        self.version += 1
        steps = int(batch.mask.sum().item())
        self._decay_epsilon(steps)
        metrics["epsilon"] = self.epsilon
        return metrics

    @property
    def entropy_coef(self) -> float:
        ppo = self.cfg.ppo
        return linear_schedule(ppo.entropy_coef, ppo.entropy_coef_final, ppo.entropy_decay_steps, self.steps_seen)

    @property
    def agac_coef(self) -> float:
        ppo = self.cfg.ppo
        return linear_schedule(ppo.agac_coef, 0.0, ppo.agac_decay_steps, self.steps_seen)

    @functools.cached_property
    def feature_dim(self) -> int:
        """Width of the frozen backbone's features (what fragments with ``features`` must carry); 0 if trained."""
        if not self.agent.encoder.shared_backbone:
            return 0
        h, w = self.cfg.env.frame_size
        with torch.no_grad():
            return int(self.agent.features(torch.zeros(1, h, w, 3, dtype=torch.uint8, device=self.device)).shape[-1])

    @property
    def teacher_on(self) -> bool:
        return self.cfg.agents.teacher.enabled and self.role == "navigation"

    @property
    def teacher_coef(self) -> float:
        t = self.cfg.agents.teacher
        return linear_schedule(t.coef, 0.0, t.decay_steps, max(0, self.steps_seen - t.decay_start))

    @property
    def learning_rate(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    def _size_learning_rate(self, kl: float) -> None:
        """KL-adaptive rate (``ppo.lr_kl_target``): the next update's step size from this one's measured KL."""
        ppo, lr = self.cfg.ppo, self.learning_rate
        target = ppo.lr_kl_target
        assert target is not None  # called only when ppo.lr_kl_target is set
        if kl > 2.0 * target:
            lr /= 1.5
        elif kl < 0.5 * target:
            lr *= 1.5
        lo, hi = ppo.lr_bounds
        self._set_learning_rate(min(max(lr, lo), hi))

    def _annealed_rate(self) -> float:
        """The linear anneal (CleanRL's anneal_lr) at the furthest of the steps' and the clock's progress; from
        steps_seen alone it is ``linear_schedule`` over lr_decay_steps, so a resumed run continues it exactly."""
        ppo = self.cfg.ppo
        by_steps = self.steps_seen / ppo.lr_decay_steps if ppo.lr_decay_steps is not None else 0.0
        by_clock = self.clock_progress if ppo.lr_decay_clock else 0.0
        self.lr_progress = max(self.lr_progress, by_steps, by_clock)
        return linear_schedule(ppo.learning_rate, ppo.lr_final, 1, self.lr_progress)  # progress: a share already

    def _set_learning_rate(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def _update_average(self) -> None:
        d, current = self.cfg.ppo.weight_average, self.agent.state_dict()
        assert self.average is not None and d is not None
        with torch.no_grad():
            for k, avg in self.average.items():
                if avg.is_floating_point():
                    avg.lerp_(current[k], 1.0 - d)
                else:  # counters (a BatchNorm's batches seen) are not averaged
                    avg.copy_(current[k])

    def _decay_epsilon(self, steps: int) -> None:
        ppo = self.cfg.ppo
        before = self.steps_seen // ppo.epsilon_decay_steps if ppo.epsilon_decay_steps else 0
        self.steps_seen += steps
        n = (self.steps_seen // ppo.epsilon_decay_steps - before) if ppo.epsilon_decay_steps else 1
        self.epsilon = max(ppo.epsilon_min, self.epsilon * ppo.epsilon_decay**n)

    def _aggregate_steps(self) -> dict[str, float]:
        """agents.teacher.aggregate: imitation-only steps on minibatches of the aggregated set (ppo/dagger.py),
        at the imitation term's current weight; returns the mean loss and steering agreement over them."""
        t, agent, dagger = self.cfg.agents.teacher, self.agent, self.dagger
        assert dagger is not None
        losses, agreements = [], []
        for _ in range(t.aggregate_minibatches):
            mb = dagger.sample(t.aggregate_fragments, self._rng)
            mask = mb["mask"].float() * mb["teacher_labelled"].float()
            out = agent.evaluate(
                mb["frame"],
                mb["vec"],
                mb["extra"],
                mb["action"],
                mb["start"],
                mb["h0"],
                mb["c0"],
                generator=self._gen,
                privileged=mb["privileged"] if agent.privileged_dim else None,
                backbone_features=mb.get("features"),
            )
            imitation, agreement, _ = imitation_loss(
                out,
                mb["teacher"],
                mask,
                mb["privileged"],
                mb["extra"],
                t,
                agent,
                self.cfg.env.lidar_range,
                mb["teacher_gap"],
            )
            self.optimizer.zero_grad(set_to_none=True)
            (self.teacher_coef * imitation).backward()
            nn.utils.clip_grad_norm_(self._params, self.cfg.ppo.max_grad_norm)
            self.optimizer.step()
            losses.append(imitation.item())
            agreements.append(agreement)
        return {
            "dagger_loss": float(np.mean(losses)),
            "dagger_steer_agreement": float(np.mean(agreements)),
            "dagger_size": float(dagger.size),
        }

    def _batch(self, fragments: list[Fragment]) -> Batch:
        ppo, T = self.cfg.ppo, max(f.length for f in fragments)

        # Stored values are normalised by the statistics of their time; map them back to return units.
        m, sd = (self.returns.mean, self.returns.std) if ppo.normalize_returns else (0.0, 1.0)
        values = [f.value * np.float32(sd) + np.float32(m) for f in fragments]
        adv, ret = zip(
            *(
                gae(f.reward, v, f.done, float(f.bootstrap_value[0]) * sd + m, self.gamma, ppo.gae_lambda)
                for f, v in zip(fragments, values, strict=True)
            )
        )
        if ppo.normalize_returns and not self.agent.supervised:
            self.returns.update(np.concatenate(ret))

        stack = functools.partial(stack_padded, length=T, device=self.device)
        features = None
        if any(f.features.shape[1] for f in fragments):
            # The worker's frozen encoder already saw the frames (runtime.ship_features): its features stand for them.
            if not self.agent.encoder.shared_backbone:
                raise FragmentError(
                    f"{self.role}: fragments carry encoder features, but this learner's encoder is "
                    "trained and needs the frames (runtime.ship_features applies to frozen encoders)"
                )
            if not all(f.features.shape[1] for f in fragments):
                raise FragmentError(f"{self.role}: a batch mixes fragments with frames and with features")
            features = stack([f.features for f in fragments])
            frame = torch.zeros((*features.shape[:2], 0, 0, 3), dtype=torch.uint8, device=self.device)
        else:
            frame = stack([f.frame for f in fragments])
            if self.agent.encoder.shared_backbone:  # frozen: once per frame, not once per epoch
                with torch.no_grad():
                    features = self.agent.features(frame.flatten(0, 1)).view(*frame.shape[:2], -1)
        return build_batch(fragments, T, self.device, frame, features, values, list(adv), list(ret))

    # ----------------------------------------------------------------------------- weights, state
    def weights(self, average: bool = False) -> dict[str, torch.Tensor]:
        """What workers load with ``Policy.load_role_weights(role, ...)``: the current weights, or with
        ``average`` their Polyak average (``ppo.weight_average``; evaluation and serving only)."""
        if not average:
            return self.agent.role_weights()
        if self.average is None:
            raise checkpoint.CheckpointError(
                f"the {self.role} learner kept no weight average (the run was trained without ppo.weight_average)"
            )
        return {k: v.to("cpu", copy=True).contiguous() for k, v in self.average.items()}

    def state_dict(self) -> dict[str, Any]:
        return checkpoint.learner_state(self)

    def load_state_dict(self, state: dict[str, Any], *, for_training: bool = True) -> None:
        checkpoint.restore(self, state, for_training=for_training)

    def save(self, path: str | Path) -> None:
        """Write a checkpoint atomically (``checkpoint.write_atomically``)."""
        checkpoint.write_atomically(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | Path, cfg: Config, *, for_training: bool = True) -> PPOLearner:
        """A learner from a checkpoint; ``for_training=False`` (evaluation) also takes a slim one."""
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
        learner = cls(state["role"], cfg)
        learner.load_state_dict(state, for_training=for_training)
        return learner
