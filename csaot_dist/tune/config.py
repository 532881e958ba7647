"""``TuneConfig``: what ``csaot tune`` searches, how it schedules trials and what it validates on.

A tune YAML names a base training config (relative to the YAML's folder), a search space of dotted
config keys -> distributions, the ASHA scheduler (budgets in env steps, the same for every method so
SingleAgent and CSAOT get the same tuning budget from the same file) and the validation episodes.
Like every config here, an unknown or mistyped key fails at load time with its dotted name.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import Field, PrivateAttr, field_validator, model_validator

from csaot_dist.config import (
    Config,
    ConfigError,
    EpisodeRandomization,
    Section,
    apply_overrides,
    config_from_dict,
    load_config,
    read_yaml_mapping,
    set_dotted,
    validate_model,
)

# Keys a trial's values must not touch: the tune job sets them (one process per trial, one budget for
# all, the job's MLflow store), and a sampled one would silently break the comparison.
RESERVED_KEYS = ("runtime.mode", "runtime.budget", "tracking")


# -------------------------------------------------------------------------------- distributions
class _Range(Section):
    """A continuous range [low, high) of a search space."""

    low: float
    high: float

    @model_validator(mode="after")
    def _ordered(self) -> _Range:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be < high ({self.high})")
        return self

    def corners(self) -> list[Any]:
        return [self.low, self.high]


class LogUniform(_Range):
    kind: Literal["loguniform"]
    low: float = Field(gt=0)
    high: float = Field(gt=0)


class Uniform(_Range):
    kind: Literal["uniform"]


class Choice(Section):
    kind: Literal["choice"]
    values: list[Any] = Field(min_length=1, description="Picked uniformly; any YAML values (numbers, lists, strings).")

    def corners(self) -> list[Any]:
        return list(self.values)


class RandInt(Section):
    kind: Literal["randint"]
    low: int
    high: int = Field(description="Inclusive (unlike tune.randint, whose upper bound is exclusive).")

    @model_validator(mode="after")
    def _ordered(self) -> RandInt:
        if not self.low <= self.high:
            raise ValueError(f"low ({self.low}) must be <= high ({self.high})")
        return self

    def corners(self) -> list[Any]:
        return [self.low, self.high]


Distribution = Annotated[Union[LogUniform, Uniform, Choice, RandInt], Field(discriminator="kind")]


# ------------------------------------------------------------------------------------- sections
class AshaSettings(Section):
    """Asynchronous successive halving (ASHA): every ``grace_period_steps · reduction_factor^k`` env
    steps, a trial below the top 1/reduction_factor of those that reached that rung stops."""

    kind: Literal["asha"] = "asha"
    max_env_steps: int = Field(ge=1, description="Training budget of one trial in env steps (replaces runtime.budget).")
    grace_period_steps: int = Field(ge=1, description="No trial stops before this many env steps.")
    reduction_factor: float = Field(3.0, gt=1, description="Keep the top 1/reduction_factor at each rung.")

    @model_validator(mode="after")
    def _grace_within_budget(self) -> AshaSettings:
        if self.grace_period_steps > self.max_env_steps:
            raise ValueError(
                f"grace_period_steps ({self.grace_period_steps}) must be <= max_env_steps ({self.max_env_steps})"
            )
        return self


class ValidationSettings(Section):
    maps: list[str] | None = Field(
        None, min_length=1, description="Validation maps: names or map YAML paths (default: the base config's env.map)."
    )
    episodes: int = Field(5, ge=1, description="Deterministic episodes per validation map at every report.")
    seed: int = Field(
        0,
        ge=0,
        description="Seed of the validation episodes (tune.validation.validation_seed: a seed space no "
        "training reset and no test episode uses).",
    )
    randomize: EpisodeRandomization = Field(
        default_factory=EpisodeRandomization.evaluation,
        description="Per-episode variation, as in test episodes (default: csaot eval's setting).",
    )


class TuneTracking(Section):
    uri: str | None = Field(
        None, description="MLflow tracking URI; default MLFLOW_TRACKING_URI or sqlite:///mlflow.db."
    )
    experiment: str = Field(
        "tune",
        description="MLflow experiment of the tune job and its trials (not a results "
        "experiment: every run carries tune.split=validation).",
    )
    run_name: str | None = Field(None, description="Name of the parent run (default: tune-<base config stem>).")


class TuneConfig(Section):
    base: str = Field(description="Training config YAML every trial starts from; relative to this file's folder.")
    overrides: list[str] = Field(default_factory=list, description="--set style key=value applied to the base first.")
    space: dict[str, Distribution] = Field(min_length=1, description="Dotted config key -> distribution.")
    scheduler: AshaSettings
    num_samples: int = Field(8, ge=1, description="Trials sampled from the space.")
    report_every_steps: int = Field(ge=1, description="Env steps between validation reports of a trial.")
    metric: Literal["val_el", "val_cr", "val_success"] = Field(
        "val_el",
        description="Maximised: validation mean episode length (val_el), cumulative reward (val_cr) or "
        "share of full-length episodes (val_success), over all validation maps and episodes.",
    )
    validation: ValidationSettings = Field(default_factory=ValidationSettings)
    seed: int = Field(0, ge=0, description="Seed of the search (the same seed samples the same trials).")
    cpus_per_trial: float = Field(1.0, gt=0, description="Ray CPUs per trial (a trial is one serial-mode process).")
    max_concurrent_trials: int | None = Field(
        None, ge=1, description="At most this many trials at once (None: as many as the CPUs allow)."
    )
    num_cpus: int | None = Field(None, ge=1, description="CPUs of the local Ray instance (default: all cores).")
    storage_path: str | None = Field(None, description="Ray Tune's results folder (default: ./tune_results).")
    tracking: TuneTracking = Field(default_factory=TuneTracking)
    _source_dir: Path = PrivateAttr(default_factory=Path.cwd)  # base is relative to the YAML file

    @field_validator("space")
    @classmethod
    def _keys_shape(cls, v: dict[str, Any]) -> dict[str, Any]:
        for key in v:
            if not key or not all(key.split(".")):
                raise ValueError(f"{key!r}: a dotted config key like ppo.learning_rate")
            reserved = next((r for r in RESERVED_KEYS if key == r or key.startswith(r + ".")), None)
            if reserved:
                raise ValueError(
                    f"{key}: {reserved} is set by the tune job (serial trials, scheduler.max_env_steps, "
                    "the job's tracking store), not searched"
                )
        return v

    @model_validator(mode="after")
    def _reports_fit_the_budget(self) -> TuneConfig:
        if self.report_every_steps > self.scheduler.max_env_steps:
            raise ValueError(
                f"report_every_steps ({self.report_every_steps}) must be <= scheduler.max_env_steps "
                f"({self.scheduler.max_env_steps})"
            )
        if self.report_every_steps > self.scheduler.grace_period_steps:
            raise ValueError(
                f"report_every_steps ({self.report_every_steps}) must be <= scheduler.grace_period_steps "
                f"({self.scheduler.grace_period_steps}): ASHA decides at reports"
            )
        return self

    # ----------------------------------------------------------------------------- derived
    @property
    def base_path(self) -> Path:
        p = Path(self.base).expanduser()
        return p if p.is_absolute() else (self._source_dir / p).resolve()

    @property
    def budget_env_steps(self) -> int:
        """The most env steps the whole search may train (ASHA stops most trials long before)."""
        return self.num_samples * self.scheduler.max_env_steps

    def base_config(self) -> Config:
        """The base training config with ``overrides``; a bad key fails by name."""
        return load_config(self.base_path, self.overrides)

    def check_space(self, base: Config) -> None:
        """Every key of the space is a config key and every corner of its distribution a valid value."""
        data = base.model_dump(mode="json")
        for key, dist in self.space.items():
            for value in dist.corners():
                try:
                    with_values(data, {key: value}, f"space.{key}")
                except ConfigError as e:
                    raise ConfigError(
                        f"space.{key}: value {value!r} does not fit the base config {self.base_path}:\n{e}"
                    ) from None


# -------------------------------------------------------------------------------------- helpers
def with_values(data: dict[str, Any], values: dict[str, Any], source: str) -> Config:
    """A validated config: ``data`` (a dumped config) with the dotted ``values`` set."""
    data = copy.deepcopy(data)
    for key, value in values.items():
        set_dotted(data, key, value)
    return config_from_dict(data, source)


def plain(value: Any) -> Any:
    """A sampled value as a plain YAML-able Python value (Tune hands out numpy scalars)."""
    if hasattr(value, "item") and not isinstance(value, (list, dict, str)):
        value = value.item()
    if isinstance(value, float) and math.isfinite(value):
        value = float(f"{value:.6g}")  # 6 significant digits: a --set line a person can read and retype
    if isinstance(value, tuple):
        return [plain(v) for v in value]
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value


def tune_config_from_dict(data: dict[str, Any] | None, source: str = "<dict>") -> TuneConfig:
    return validate_model(TuneConfig, data, "tune config", source)


def load_tune_config(path: str | Path, overrides: list[str] | None = None) -> TuneConfig:
    """A tune YAML plus ``key=value`` overrides of it (``--set num_samples=4``; a ``--set base=...`` is
    relative to the working directory, the YAML's own ``base`` to the YAML's folder)."""
    data = read_yaml_mapping(path, "tune config")
    folder = Path(path).resolve().parent
    base_before = data.get("base")
    if overrides:
        data = apply_overrides(data, overrides)
    tc = tune_config_from_dict(data, str(path) + (" + --set" if overrides else ""))
    tc._source_dir = folder if tc.base == base_before else Path.cwd()
    return tc
