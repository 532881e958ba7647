"""The one config tree of csaot_dist.

Every section is a pydantic model with ``extra="forbid"``, so an unknown or mistyped key fails at
load time with a message that names it (``ppo.lerning_rate: Extra inputs are not permitted``).
YAML files give the values; ``--set a.b=c`` overrides them (parsed as YAML scalars). The sections live
in ``env.py``, ``agents.py``, ``ppo.py`` and ``runtime.py`` (runtime, transport, tracking); the root and
the loading (files, ``extends:``, overrides, error formatting) here.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, Field, ValidationError, model_validator

# Every section, importable from csaot_dist.config:
from csaot_dist.config.agents import (  # noqa: F401
    AgentsConfig,
    CriticConfig,
    EncoderConfig,
    MoPConfig,
    MoverShapingConfig,
    TeacherConfig,
)
from csaot_dist.config.base import ConfigError, Section  # noqa: F401
from csaot_dist.config.env import EnvConfig, EpisodeRandomization, RewardConfig, RouteStart  # noqa: F401
from csaot_dist.config.ppo import PPOConfig  # noqa: F401
from csaot_dist.config.runtime import BudgetConfig, ProceduralTrain, RuntimeConfig, TrackingConfig, TransportConfig  # noqa: F401


class Config(Section):
    env: EnvConfig = Field(default_factory=EnvConfig)
    agents: AgentsConfig = Field(default_factory=AgentsConfig)
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    transport: TransportConfig = Field(default_factory=TransportConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)

    @model_validator(mode="after")
    def _lidar_observed(self) -> Config:
        if self.agents.lidar_input and not self.env.lidar_observation:
            raise ValueError("agents.lidar_input=true needs env.lidar_observation=true (the scan navigation reads)")
        return self

    @model_validator(mode="after")
    def _average_kept(self) -> Config:
        if self.agents.weights == "average" and self.ppo.weight_average is None:
            raise ValueError("agents.weights=average needs ppo.weight_average (the run must keep the average)")
        return self

    @model_validator(mode="after")
    def _clock_to_anneal_by(self) -> Config:
        if self.ppo.lr_decay_clock and self.runtime.budget.wall_time_s is None:
            raise ValueError("ppo.lr_decay_clock=true needs runtime.budget.wall_time_s (the clock it anneals by)")
        return self

    def flat(self) -> dict[str, Any]:
        """The config as dotted keys, for MLflow params."""
        return flatten(self.model_dump(mode="json"))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# ------------------------------------------------------------------------------------------ loading
def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def format_validation_error(err: ValidationError, header: str, prefix: str = "") -> str:
    """One line per problem, each naming its dotted key (``ppo.learning_rate: ...``; ``prefix``, e.g.
    ``env.``, before keys given relative to a section). Every config error of the package reads so."""
    lines = [header]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        lines.append(f"  {prefix}{loc}: {e['msg']}" if loc else f"  {prefix.rstrip('.') or '<root>'}: {e['msg']}")
    return "\n".join(lines)


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b=c`` overrides; values are parsed as YAML (``3``, ``true``, ``[1, 2]``)."""
    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. ppo.learning_rate=0.001")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not all(key.split(".")):
            raise ConfigError(f"--set {item!r}: empty key segment")
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item!r}: value is not valid YAML: {e}") from e
        set_dotted(data, key, value, f"--set {item!r}")
    return data


def set_dotted(data: dict[str, Any], key: str, value: Any, what: str = "") -> None:
    """``data[a][b][c] = value`` for ``key`` ``a.b.c`` (sections made as needed); ``what`` names the key in
    the error when a part of the path is a value, not a section."""
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{what or key}: {p} is a value, not a section")
        node = nxt
    node[parts[-1]] = value


M = TypeVar("M", bound=BaseModel)


def validate_model(model: type[M], data: dict[str, Any] | None, what: str, source: str) -> M:
    """``model`` from ``data``, or a ConfigError with one line per bad key (the config trees of training,
    ``csaot pretrain`` and ``csaot tune`` all load through here)."""
    try:
        return model.model_validate(data or {})
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, f"invalid {what} ({source}):")) from None


def config_from_dict(data: dict[str, Any] | None, source: str = "<dict>") -> Config:
    return validate_model(Config, data, "config", source)


def read_yaml_mapping(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The mapping at the top of a YAML file, or a ConfigError that names the file and the problem."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} file not found: {p}")
    try:
        loaded = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{what} file {p} is not valid YAML: {e}") from e
    if loaded is not None and not isinstance(loaded, dict):
        raise ConfigError(f"{what} file {p} must hold a mapping at the top level")
    return loaded or {}


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a YAML config (or the defaults when ``path`` is None) and apply ``--set`` overrides."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        data = _read_config_file(Path(path), ())
    if overrides:
        data = apply_overrides(data, overrides)
    return config_from_dict(data, source)


def _read_config_file(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    """A config file's mapping with its ``extends:`` base merged under it: a study config states only how it
    differs from the config it builds on (a path relative to its own folder; sections merge key by key,
    any other value, lists included, replaces the base's). Each file's relative paths are its own."""
    data = _paths_relative_to(read_yaml_mapping(path), path.parent)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: extends must be the path of the YAML config it builds on, got {base!r}")
    base_path, chain = (path.parent / base).resolve(), (*chain, path.resolve())
    if base_path in chain:
        raise ConfigError(f"{path}: extends {base} closes a loop ({' -> '.join(str(p) for p in (*chain, base_path))})")
    return _merged(_read_config_file(base_path, chain), data)


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _paths_relative_to(data: dict[str, Any], folder: Path) -> dict[str, Any]:
    """A relative ``agents.encoder.weights_path`` of a YAML file, made absolute from the file's folder
    (so a shipped config works from any working directory; ``--set`` paths stay relative to the cwd)."""
    agents = data.get("agents")
    encoder = agents.get("encoder") if isinstance(agents, dict) else None
    wp = encoder.get("weights_path") if isinstance(encoder, dict) else None
    if isinstance(wp, str) and wp and not Path(wp).expanduser().is_absolute():
        data = copy.deepcopy(data)
        data["agents"]["encoder"]["weights_path"] = str((folder / wp).resolve())
    return data
