"""The ``ppo`` section: the PPO update and its schedules."""

from __future__ import annotations

from pydantic import Field, model_validator

from csaot_dist.config.base import Section


class PPOConfig(Section):
    learning_rate: float = Field(3e-4, gt=0, description="Adam learning rate (paper preset: 0.003).")
    lr_kl_target: float | None = Field(
        None,
        gt=0,
        description="Update sizing by measured KL: after each update the learning rate is divided by 1.5 "
        "when its mean approx-KL exceeded 2x this, multiplied by 1.5 when it fell below half of it (None: fixed rate).",
    )
    lr_bounds: tuple[float, float] = Field((1e-5, 3e-3), description="The range lr_kl_target may move the rate in.")
    lr_final: float = Field(
        0.0, ge=0, description="The rate at the end of the lr_decay_steps schedule (CleanRL's anneal: 0)."
    )
    lr_decay_steps: int | None = Field(
        None,
        ge=1,
        description="Env steps of learner data over which the rate moves linearly from learning_rate to lr_final, "
        "then stays (None: constant learning_rate). The last updates' small steps leave the policy where the "
        "training brought it instead of where one last batch pushed it (CleanRL's anneal_lr).",
    )
    lr_decay_clock: bool = Field(
        False,
        description="Anneal by the run's wall clock too: the rate follows whichever of lr_decay_steps and the share "
        "of runtime.budget.wall_time_s used is further along, so a clock-capped run still reaches lr_final when the "
        "clock stops it on a machine slower than the one that set its step cap. The anneal never goes back (a "
        "resumed run, whose clock starts again, goes on from where the rate was).",
    )
    weight_average: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="Polyak average of each role's weights, kept beside them: after every update average <- d * "
        "average + (1 - d) * weights with this d (0.99: about the last 100 updates; None: none kept). Acting during "
        "training always uses the current weights (PPO is on-policy); evaluation, serving and export use the average "
        "where agents.weights=average. It smooths the last updates' noise away, as the annealed rate does.",
    )
    epochs: int = Field(4, ge=1, description="Passes over each batch (paper: 2 epochs per sample).")
    minibatches: int = Field(4, ge=1, description="Minibatches per epoch; each holds whole fragments (sequences).")
    batch_fragments: int = Field(8, ge=1, description="Fragments gathered before one update.")
    gamma: float = Field(0.99, ge=0, le=1, description="Discount of the navigation (global) reward (paper: 1.0).")
    first_layer_gamma: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Discount of the first layer's task rewards. Their reward scores this step's prediction alone "
        "(a bandit: a box predicted now changes no later reward), so 0 is exact and any larger value only adds "
        "variance; the paper uses one gamma for all.",
    )
    gae_lambda: float = Field(0.95, ge=0, le=1, description="GAE λ.")
    clip: float = Field(0.2, gt=0, description="PPO ratio clip ε.")
    target_kl: float | None = Field(
        0.05, gt=0, description="Stop an update's epochs once the approx-KL of a minibatch exceeds this (None: never)."
    )
    value_coef: float = Field(0.5, ge=0)
    agac_coef: float = Field(
        0.0,
        ge=0,
        description="AGAC directed exploration for navigation (ppo/agac.py): weight c of the advantage bonus "
        "c·(log π_old(a) − log π_adv(a)) from an adversary that imitates the actor (0: off; no privileged input).",
    )
    agac_decay_steps: int | None = Field(
        None, ge=1, description="Env steps of learner data over which agac_coef falls linearly to 0 (None: constant)."
    )
    agac_hidden: int = Field(64, ge=1, description="Width of the AGAC adversary's MLP.")
    agac_adversary_lr_scale: float = Field(
        1.0,
        gt=0,
        description="The AGAC adversary's learning rate as a fraction of learning_rate (the paper's adversary is "
        "trained more slowly than the actor: its lag behind the actor is what the bonus rewards).",
    )
    entropy_coef: float = Field(
        0.01, ge=0, description="Entropy bonus (the schedule's start when entropy_decay_steps is set)."
    )
    entropy_coef_final: float = Field(0.0, ge=0, description="Entropy bonus at the end of the schedule.")
    entropy_decay_steps: int | None = Field(
        None,
        ge=1,
        description="Env steps of learner data over which the bonus moves linearly from entropy_coef to "
        "entropy_coef_final, then stays (None: constant entropy_coef).",
    )
    max_grad_norm: float = Field(0.5, gt=0)
    normalize_advantages: bool = True
    normalize_returns: bool = Field(
        True,
        description="The critic regresses returns scaled by their running mean and std (returns reach −50; "
        "unscaled, the value loss swamps the policy loss).",
    )
    clip_value: bool = Field(False, description="Clip the value update like the policy ratio.")
    supervised_coef: float = Field(
        1.0, gt=0, description="Weight of the supervised loss (agents.first_layer=supervised)."
    )
    supervised_epochs: int | None = Field(
        None,
        ge=1,
        description="Passes over each batch for the supervised first layer (agents.first_layer=supervised; "
        "None: epochs). A regression on frozen features needs fewer than PPO, and its three learners were half "
        "of a csaot-gt run's CPU at 4.",
    )
    epsilon_greedy: float = Field(0.0, ge=0, le=1, description="Initial ε of ε-greedy exploration (paper: 0.99).")
    epsilon_decay: float = Field(
        0.9, gt=0, le=1, description="ε multiplied by this once per decay interval (paper: 0.9)."
    )
    epsilon_decay_steps: int | None = Field(
        None,
        ge=1,
        description="Env steps of learner data per ε decay (None: once per update, which with the "
        "paper's 0.9 leaves ε ~ 0 after ~44 updates).",
    )
    epsilon_min: float = Field(0.0, ge=0, le=1)
    device: str = Field("cpu", description="Torch device of the learner: cpu, cuda, or auto.")

    @model_validator(mode="after")
    def _one_rate_rule(self) -> PPOConfig:
        if self.lr_decay_steps is not None and self.lr_kl_target is not None:
            raise ValueError("ppo.lr_decay_steps and ppo.lr_kl_target both set the learning rate: choose one")
        if self.lr_decay_clock and self.lr_kl_target is not None:
            raise ValueError("ppo.lr_decay_clock and ppo.lr_kl_target both set the learning rate: choose one")
        return self
