"""Evaluation jobs: ``csaot eval`` (a run on a set of maps), ``csaot baselines`` (the reference rows),
``csaot generalize`` (train on one map, test on all, CSAOT against SingleAgent) and episode recordings."""

from csaot_dist.evaluate.baseline_runs import evaluate_baselines
from csaot_dist.evaluate.episodes import EvalError, run_episode
from csaot_dist.evaluate.evaluate import EvalResult, evaluate_run
from csaot_dist.evaluate.generalize import (
    GeneralizationConfig,
    GeneralizeResult,
    generalize,
    load_generalization_config,
)
from csaot_dist.evaluate.tables import EpisodeResult, MapSummary, Table

__all__ = [
    "EpisodeResult",
    "EvalError",
    "EvalResult",
    "GeneralizationConfig",
    "GeneralizeResult",
    "MapSummary",
    "Table",
    "evaluate_baselines",
    "evaluate_run",
    "generalize",
    "load_generalization_config",
    "run_episode",
]
