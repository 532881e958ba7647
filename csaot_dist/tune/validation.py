"""Validation episodes of ``csaot tune``: their own seed space, never a training reset or a test episode.

Three seed spaces never meet: training resets are small integers (runtime/sampler.py, all far below
2**40), test episodes (``evaluate.episode_seed``) have bit 62 set, and validation episodes have bit 61
set and bit 62 clear, 61 bits from ``SeedSequence([VAL_SALT, seed, index])``. So a tuned config is
chosen on episodes that no reported number comes from (tests/test_tune.py checks all three).
Validation episodes are randomised like test episodes (``EpisodeRandomization.evaluation()``) and
played deterministically, in the trial's own process (a trial is one serial-mode training run).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from csaot_dist.config import Config, EpisodeRandomization
from csaot_dist.env.maps import MapSpec
from csaot_dist.evaluate.episodes import VAL_SALT, VAL_SEED_BASE, validation_seed
from csaot_dist.evaluate.tables import EpisodeResult

__all__ = ["VAL_SALT", "VAL_SEED_BASE", "ValidationResult", "Validator", "validation_seed"]


@dataclass
class ValidationResult:
    episodes: list[EpisodeResult]
    per_map: dict[str, float] = field(default_factory=dict)  # map -> mean EL

    @property
    def val_el(self) -> float:
        return float(np.mean([e.length for e in self.episodes]))

    @property
    def val_cr(self) -> float:
        return float(np.mean([e.cumulative_reward for e in self.episodes]))

    @property
    def val_success(self) -> float:
        return float(np.mean([e.success for e in self.episodes]))

    def metrics(self) -> dict[str, float]:
        """What a trial reports to Tune and logs as ``tune/...`` in its MLflow run."""
        out = {"val_el": self.val_el, "val_cr": self.val_cr, "val_success": self.val_success}
        out.update({f"val_el/{name}": el for name, el in self.per_map.items()})
        return out


class Validator:
    """Deterministic episodes of the current weights on the validation maps; the envs and the policy are
    built once per trial and reused at every report (the same seeds every time: common random numbers,
    so two reports, or two trials, differ by their weights alone)."""

    def __init__(
        self, cfg: Config, maps: Sequence[MapSpec], episodes: int, seed: int, randomize: EpisodeRandomization
    ) -> None:
        from csaot_dist.agents import build_policy
        from csaot_dist.evaluate.evaluate import with_randomization
        from csaot_dist.runtime.method_env import MethodEnv

        self.cfg = with_randomization(cfg, randomize)  # and no route-start curriculum: the map's own start
        self.seeds = [validation_seed(seed, i) for i in range(episodes)]
        self.policy = build_policy(self.cfg.agents, self.cfg.env, seed=self.cfg.runtime.seed)
        self.envs: dict[str, Any] = {}
        try:
            for spec in maps:
                self.envs[spec.name] = MethodEnv(self.cfg, spec)
        except Exception:
            self.close()
            raise

    def run(self, weights: dict[str, dict[str, Any]]) -> ValidationResult:
        from csaot_dist.evaluate.episodes import run_episode

        for role in self.policy.roles:
            self.policy.load_role_weights(role, weights[role])
        self.policy.eval()
        result = ValidationResult([])
        for name, env in self.envs.items():
            eps = [run_episode(self.policy, env, s) for s in self.seeds]
            result.episodes += eps
            result.per_map[name] = float(np.mean([e.length for e in eps]))
        return result

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
