"""The losses of a role's learner (``ppo.learner.PPOLearner``): PPO's, the teacher's imitation term, and
the supervised first layer's regression on ground truth."""

from __future__ import annotations

from typing import Protocol

import torch
from torch import nn

from csaot_dist.agents import RoleAgent
from csaot_dist.agents.role_agent import EvalOutput
from csaot_dist.config import Config, TeacherConfig
from csaot_dist.env.spaces import NAV_BOUND
from csaot_dist.env.truth import MOVER_STATE
from csaot_dist.ppo.agac import Adversary, agac_terms
from csaot_dist.ppo.batch import Batch
from csaot_dist.ppo.terms import RunningMoments, box_iou, imitation_weights, masked_mean


class LearnerState(Protocol):
    """What ``ppo_loss`` reads of its learner (``PPOLearner``): the model, the config, the return
    statistics and the coefficients' current values."""

    role: str
    cfg: Config
    agent: RoleAgent
    adversary: Adversary | None
    returns: RunningMoments

    @property
    def entropy_coef(self) -> float: ...
    @property
    def agac_coef(self) -> float: ...
    @property
    def teacher_on(self) -> bool: ...
    @property
    def teacher_coef(self) -> float: ...


def ppo_loss(
    learner: LearnerState, out: EvalOutput, batch: Batch, idx: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, dict[str, float], torch.Tensor | None]:
    """The learner's loss on one minibatch (``idx``: its fragments, ``mask`` their real steps): PPO's
    clipped surrogate with the truncated importance weight, the value regression, the entropy bonus,
    the MoP load balance, and where configured the AGAC bonus, the teacher's imitation term and the
    mover auxiliary. Returns (loss, its metrics, the AGAC adversary's loss or None)."""
    ppo = learner.cfg.ppo
    value_mask = mask
    if learner.role == "navigation":
        # Steps that the teacher drove (agents.teacher.drive) are no samples of π: no policy gradient,
        # no entropy bonus; their values are still fitted and their labels imitated.
        mask = mask * (~batch.teacher_drove[idx]).to(mask.dtype)
    adv = batch.advantage[idx]
    if ppo.normalize_advantages:
        mean = masked_mean(adv, mask)
        std = masked_mean((adv - mean) ** 2, mask).sqrt()
        adv = (adv - mean) / (std + 1e-8)
    old_pi, mu = batch.logprob_pi[idx], batch.logprob[idx]
    agac: dict[str, float] = {}
    adversary_loss = None
    if learner.adversary is not None:
        # RoleAgent.evaluate always sets these
        assert out.alpha is not None and out.beta is not None and out.inputs is not None and out.core is not None
        actor = learner.agent.distribution(out.alpha.flatten(0, 1), out.beta.flatten(0, 1))
        adversary = learner.agent.distribution(*learner.adversary(out.inputs.flatten(0, 1), out.core.flatten(0, 1)))
        bonus, kl_adv = agac_terms(actor, adversary, batch.action[idx].flatten(0, 1), old_pi.flatten(0, 1))
        bonus, kl_adv = bonus.view_as(adv), kl_adv.view_as(adv)
        c = learner.agac_coef
        # After the normalisation, so that c is in advantage standard deviations per nat whatever
        # the reward scale (the paper adds it before; its rewards are in [0, 1]).
        adv = adv + c * bonus
        adversary_loss = masked_mean(kl_adv, mask)
        agac = {"agac_coef": c, "agac_bonus": masked_mean(bonus, mask).item(), "adversary_kl": adversary_loss.item()}
    rho = (old_pi - mu).exp().clamp(max=1.0)  # 1 without ε-greedy
    logratio = torch.where(mask > 0, out.logprob - old_pi, torch.zeros_like(old_pi))
    ratio = logratio.exp()
    adv = adv * rho
    policy_loss = masked_mean(torch.max(-adv * ratio, -adv * ratio.clamp(1 - ppo.clip, 1 + ppo.clip)), mask)
    # The critic regresses normalised returns; values are compared in those units.
    m, sd = (learner.returns.mean, learner.returns.std) if ppo.normalize_returns else (0.0, 1.0)
    ret, old_value = (batch.ret[idx] - m) / sd, (batch.value[idx] - m) / sd
    value_err = (out.value - ret) ** 2
    if ppo.clip_value:
        clipped = old_value + (out.value - old_value).clamp(-ppo.clip, ppo.clip)
        value_err = torch.max(value_err, (clipped - ret) ** 2)
    value_loss = 0.5 * masked_mean(value_err, value_mask)
    entropy = masked_mean(out.entropy, mask)
    entropy_coef = learner.entropy_coef
    loss = policy_loss + ppo.value_coef * value_loss - entropy_coef * entropy + out.load_balance_loss
    teacher = {}
    if learner.teacher_on:
        # Imitation of the teacher's labels on the student's own states (agents.teacher).
        # Only on the labelled steps (agents.teacher.label_every leaves the others without a label).
        labelled = value_mask * batch.teacher_labelled[idx].to(value_mask.dtype)
        imitation, agreement, near = imitation_loss(
            out,
            batch.teacher[idx],
            labelled,
            batch.privileged[idx],
            batch.extra[idx],
            learner.cfg.agents.teacher,
            learner.agent,
            learner.cfg.env.lidar_range,
            batch.teacher_gap[idx],
        )
        coef = learner.teacher_coef
        loss = loss + coef * imitation
        with torch.no_grad():
            teacher = {
                "teacher_loss": imitation.item(),
                "teacher_coef": coef,
                "teacher_steer_agreement": agreement,
                "teacher_drove": masked_mean(batch.teacher_drove[idx].float(), value_mask).item(),
                "teacher_labelled": masked_mean(labelled, value_mask).item(),
            }
            for name, indicator in near.items():  # the shares of steps the weights lean on
                teacher[f"teacher_{name}"] = masked_mean(indicator, value_mask).item()
    aux = {}
    if learner.agent.mover_head is not None:
        # agents.mover_aux: the memory predicts the nearest mover's state (env/truth.py: position and
        # velocity in the tracker's frame, scaled, and presence); on every step, the teacher's included.
        target = batch.privileged[idx][..., MOVER_STATE]
        mover_loss = masked_mean(((learner.agent.mover_head(out.core) - target) ** 2).sum(-1), value_mask)
        loss = loss + learner.cfg.agents.mover_aux * mover_loss
        aux = {"mover_aux_loss": mover_loss.item()}
    with torch.no_grad():
        parts = {
            **teacher,
            **agac,
            **aux,
            "entropy_coef": entropy_coef,
            "policy_loss": policy_loss.item(),
            "value_loss": value_loss.item(),
            "entropy": entropy.item(),
            "approx_kl": masked_mean((ratio - 1) - logratio, mask).item(),  # CleanRL's k3 estimator
            "clip_fraction": masked_mean(((ratio - 1).abs() > ppo.clip).float(), mask).item(),
            "is_weight": masked_mean(rho, mask).item(),
        }
    return loss, parts, adversary_loss


def imitation_loss(
    out: EvalOutput,
    teacher: torch.Tensor,
    mask: torch.Tensor,
    privileged: torch.Tensor,
    extra: torch.Tensor,
    t: TeacherConfig,
    agent: RoleAgent,
    lidar_range: float,
    gap: torch.Tensor | None = None,
) -> tuple[torch.Tensor, float, dict[str, torch.Tensor]]:
    """The imitation term (``agents.teacher.loss``; by default ``Σ((mean − teacher) / bound)²``) of an
    ``evaluate`` output as a masked mean (weighted towards the steps near a mover or an obstacle with
    ``agents.teacher.mover_weight``, ``obstacle_weight`` and ``evasion_weight``, whose ``gap`` is
    ``fragment.teacher_gap``: the term's scale stays, its weight moves), the share
    of steps whose steering is within 0.1 of the teacher's, and the weights' indicators (``terms.imitation_weights``;
    empty for a plain mean). ``t`` is ``agents.teacher``; ``agent`` gives the policy's distribution (the ``nll``
    loss) and where the LIDAR scan sits in ``extra``, the role's extra input."""
    mean = out.mean
    if t.loss == "mse":
        err = (((mean - teacher) / NAV_BOUND) ** 2).sum(-1)
    elif t.loss == "l1":
        err = ((mean - teacher).abs() / NAV_BOUND).sum(-1)
    else:  # nll: the label's log-density under the policy's Beta, in env units
        assert out.alpha is not None and out.beta is not None  # RoleAgent.evaluate always sets them
        err = -agent.distribution(out.alpha, out.beta).log_prob(teacher)
    weights, near = torch.ones_like(mask), dict[str, torch.Tensor]()
    if t.mover_weight > 0 or t.obstacle_weight > 0 or t.evasion_weight != 0:
        scan = extra[..., agent.lidar_slice] if agent.lidar_slice is not None else None
        weights, near = imitation_weights(privileged, t, scan, lidar_range, gap)
    imitation = masked_mean(err, mask * weights)
    with torch.no_grad():
        agreement = masked_mean(((mean[..., 1] - teacher[..., 1]).abs() < 0.1).float(), mask).item()
    return imitation, agreement, near


def supervised_loss(
    role: str, out: EvalOutput, truth: torch.Tensor, mask: torch.Tensor, lidar_range: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """A supervised first-layer agent's loss (``agents.first_layer=supervised``): its Beta mean regresses
    the ground truth of the frame it saw (``fragment.truth``): detection an L1 box loss on visible frames
    plus a visibility BCE, movement the L1 (Manhattan) distance of its centre, obstacle the L1 distance /
    range — the objectives of their task rewards, by gradient."""
    visible = truth[..., 4]
    seen = mask * visible
    parts: dict[str, float] = {}
    if role == "detection":
        box_err = (out.mean - truth[..., :4]).abs().sum(-1)
        loss = masked_mean(box_err, seen)
        assert out.visibility is not None
        bce = nn.functional.binary_cross_entropy_with_logits(out.visibility, visible, reduction="none")
        loss = loss + masked_mean(bce, mask)
        with torch.no_grad():
            parts["box_l1"] = masked_mean(box_err, seen).item()
            parts["visibility_bce"] = masked_mean(bce, mask).item()
            parts["visibility_accuracy"] = masked_mean(((out.visibility > 0).float() == visible).float(), mask).item()
            parts["iou"] = masked_mean(box_iou(out.mean, truth[..., :4]), seen).item()
    elif role == "movement":
        centre = (truth[..., :2] + truth[..., 2:4]) / 2
        err = (out.mean - centre).abs().sum(-1)
        loss = masked_mean(err, seen)
        parts["centre_manhattan"] = loss.item()
    else:
        err = (out.mean[..., 0] - truth[..., 5]).abs() / lidar_range
        loss = masked_mean(err, mask)
        parts["distance_mae_m"] = loss.item() * lidar_range
    parts["supervised_loss"] = loss.item()
    return loss, parts
