"""``csaot tune``: hyperparameter search with Ray Tune (ASHA) on validation maps and seeds that no
reported number uses; each trial a nested MLflow run, the best trial's config written as ``best.yaml``."""

from csaot_dist.tune.config import TuneConfig, load_tune_config, tune_config_from_dict
from csaot_dist.tune.search import TrialSummary, TuneError, TuneResult, run_tune
from csaot_dist.tune.validation import VAL_SALT, VAL_SEED_BASE, validation_seed

__all__ = [
    "VAL_SALT",
    "VAL_SEED_BASE",
    "TrialSummary",
    "TuneConfig",
    "TuneError",
    "TuneResult",
    "load_tune_config",
    "run_tune",
    "tune_config_from_dict",
    "validation_seed",
]
