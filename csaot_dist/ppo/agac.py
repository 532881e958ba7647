"""AGAC, adversarially guided actor-critic (Flet-Berliac et al., ICLR 2021), for a Beta policy.

The paper proposes it as CSAOT's directed exploration. An adversary ``π_adv`` learns to predict the
actor (it minimises ``KL(π_θ ‖ π_adv)`` on the visited states), and the actor's advantage gains
``c · (log π_old(a|s) − log π_adv(a|s))``: actions the adversary does not expect are worth more, so
the actor keeps moving away from what it did before instead of settling on one route. ``c`` falls
linearly to 0 (``ppo.agac_decay_steps``), leaving plain PPO.

Departures from the paper's recipe, for cost: the adversary is a small MLP on the actor's own
features and memory output with the gradient stopped (not a third full network); the bonus enters
the advantage only (the paper also adds ``c · KL`` to the critic's target), and after the advantage's
normalisation, so that ``c`` does not depend on the reward scale (returns here reach −50; the
paper's rewards lie in [0, 1]). Learner-only: the adversary never travels to the workers.

At the actor's own rate the adversary catches the actor within a few updates (its KL 0.005-0.008 on
SimpleLoop, docs/results.md), leaving no bonus; ``ppo.agac_adversary_lr_scale`` below 1 trains it more
slowly, as the paper does, so that it lags the actor and the gap is what the bonus rewards.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

from csaot_dist.agents.distributions import BoxBeta, concentration


class Adversary(nn.Module):
    """Beta parameters [..., A] from an agent's (detached) MLP input and memory output."""

    def __init__(self, input_dim: int, core_dim: int, action_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(input_dim + core_dim, hidden),
            nn.Tanh(),
            nn.Linear(hidden, hidden),
            nn.Tanh(),
            nn.Linear(hidden, 2 * action_dim),
        )
        last = cast(nn.Linear, self.net[-1])
        nn.init.orthogonal_(last.weight, 0.01)
        nn.init.zeros_(last.bias)

    def forward(self, inputs: torch.Tensor, core: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        params = concentration(self.net(torch.cat([inputs.detach(), core.detach()], dim=-1)))
        alpha, beta = params.chunk(2, dim=-1)
        return alpha, beta


def agac_terms(
    actor: BoxBeta, adversary: BoxBeta, action: torch.Tensor, logprob_old: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(the advantage bonus per step before ``c``: log π_old(a) − log π_adv(a), no gradient;
    the adversary's loss per step: KL(π_θ ‖ π_adv) with the actor's side detached)."""
    with torch.no_grad():
        bonus = logprob_old - adversary.log_prob(action)
    target = BoxBeta(actor.alpha.detach(), actor.beta.detach(), actor.low, actor.high, actor.log_scale)
    return bonus, target.kl(adversary)
