"""The generalization job's config (``configs/generalization.yaml``: methods, train and test maps, seeds,
the per-cell budget, evaluation, unseen generated maps) and each cell's training config built from it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, cast

import yaml
from pydantic import Field, PrivateAttr, ValidationError, field_validator, model_validator

from csaot_dist.config import (
    BudgetConfig,
    Config,
    ConfigError,
    EpisodeRandomization,
    Section,
    apply_overrides,
    config_from_dict,
    flatten,
    format_validation_error,
    load_config,
    set_dotted,
)
from csaot_dist.env.maps import PAPER_MAPS, MapSpec
from csaot_dist.methods import METHODS

Method = Literal["csaot", "single", "csaot-gt", "single-gt"]
METHOD_LABEL = {n: m.label for n, m in METHODS.items()}
# The pairs compared by a difference table: each method with its baseline (methods.METHODS).
METHOD_PAIRS = tuple((n, m.baseline, m.table_suffix) for n, m in METHODS.items() if m.baseline)
METHOD_PRESET: dict[str, dict[str, Any]] = {n: dict(m.preset) for n, m in METHODS.items()}


def method_overrides(method: str) -> list[str]:
    """``METHOD_PRESET[method]`` as ``--set`` overrides (for scripts that build configs from a YAML)."""
    if method not in METHOD_PRESET:
        raise ConfigError(f"unknown method {method!r}; methods are {', '.join(METHOD_PRESET)}")
    return [
        f"{key}={str(v).lower() if isinstance(v, bool) else v}" for key, v in flatten(METHOD_PRESET[method]).items()
    ]


# The paper's Table 3 (its Table 2 repeats the CSAOT rows): (EL mean, std), (CR mean, std), train = test
# map. The paper's header swaps the AR and EL labels; the values are EL (≤ max EL) and CR (≥ −150).
PAPER_RESULTS: dict[tuple[str, str], tuple[tuple[float, float], tuple[float, float]]] = {
    ("csaot", "Complex"): ((25, 4), (-150, 0)),
    ("single", "Complex"): ((18, 5), (-150, 0)),
    ("csaot", "SharpLoop"): ((30, 3), (-150, 0)),
    ("single", "SharpLoop"): ((26, 2), (-150, 0)),
    ("csaot", "SimpleLoop"): ((23, 1), (-150, 0)),
    ("single", "SimpleLoop"): ((21, 2), (-150, 0)),
    ("csaot", "SingleTurn"): ((15, 0), (-25.46, 3.04)),
    ("single", "SingleTurn"): ((15, 0), (-31.37, 2.78)),
}


# Training budget of ONE cell (``runtime.budget`` of its config), before ``--budget`` scaling.
CellBudget = BudgetConfig


class ProceduralMaps(Section):
    count: int = Field(4, ge=0, description="Unseen maps generated for testing (0: none).")
    difficulty: float = Field(0.5, ge=0, le=1, description="The generator's difficulty knob.")
    seed: int = Field(0, ge=0, description="Seed of the first map; map k uses seed + k.")


class EvalSettings(Section):
    episodes: int = Field(10, ge=1, description="Deterministic episodes per cell and test map.")
    seed: int = Field(0, ge=0, description="Seed of the test episodes (evaluate.episode_seed: never a training seed).")
    randomize: EpisodeRandomization = Field(
        default_factory=EpisodeRandomization.evaluation,
        description="Test-episode variation (default: the test setting of csaot eval; all fields 0/false: the maps as written).",
    )


class GeneralizationConfig(Section):
    experiment: str = "generalization"
    run_name: str = "generalization"
    base_config: str | None = Field(None, description="Experiment YAML every cell starts from; relative to this file.")
    overrides: list[str] = Field(default_factory=list, description="--set style key=value applied to every cell.")
    methods: list[Method] = Field(default_factory=lambda: cast("list[Method]", ["csaot", "single"]), min_length=1)
    train_maps: list[str] = Field(default_factory=lambda: list(PAPER_MAPS), min_length=1)
    test_maps: list[str] = Field(default_factory=lambda: list(PAPER_MAPS), min_length=1)
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2], min_length=1)
    base_configs: dict[str, dict[str, str]] = Field(
        default_factory=dict,
        description="Per method and training map, the experiment YAML that cell starts from instead of base_config "
        "(relative to this file): e.g. {csaot-gt: {SharpLoop: recommended/SharpLoop.yaml}}, so that each map trains "
        "with the config made for it.",
    )
    budget: CellBudget | None = Field(
        default_factory=lambda: CellBudget(env_steps=50_000),
        description="runtime.budget of every cell (before --budget scaling); null: each cell keeps its base "
        "config's own budget (the recommended configs' minutes), scaled the same way.",
    )
    eval: EvalSettings = Field(default_factory=EvalSettings)
    procedural: ProceduralMaps = Field(default_factory=ProceduralMaps)
    reuse: bool = Field(
        True,
        description="Take a cell that an earlier job in this experiment finished (the same training config, "
        "tag generalize.config; and its eval run if it tested the same maps and episodes) instead of running it "
        "again: a job stopped part-way is finished by re-running the same command. The digest sees the config, "
        "not the code: after a change to the code that trains, set false (every cell afresh) or a new experiment.",
    )
    reuse_scope: Literal["experiment", "store"] = Field(
        "store",
        description="Where reuse looks for a finished training run with the cell's config: this job's experiment "
        "only, or (first there, then) every experiment of the store, so that a seed that scripts/study.py or "
        "another job trained with the same config is tested instead of trained again (its runs stay where they were).",
    )
    _source_dir: Path = PrivateAttr(default_factory=Path.cwd)  # base_config is relative to the YAML file

    @field_validator("overrides")
    @classmethod
    def _not_the_method(cls, v: list[str]) -> list[str]:
        bad = [o for o in v if o.split("=", 1)[0].strip() == "agents.method"]
        if bad:
            raise ValueError(f"{bad[0]!r}: a cell's method comes from `methods`, not from the overrides")
        return v

    @model_validator(mode="after")
    def _base_configs_name_cells(self) -> GeneralizationConfig:
        for method, per_map in self.base_configs.items():
            if method not in self.methods:
                raise ValueError(f"base_configs.{method}: not one of methods ({', '.join(self.methods)})")
            extra = sorted(set(per_map) - set(self.train_maps))
            if extra:
                raise ValueError(
                    f"base_configs.{method}.{extra[0]}: not one of train_maps ({', '.join(self.train_maps)})"
                )
        return self

    @field_validator("methods", "train_maps", "test_maps", "seeds")
    @classmethod
    def _unique(cls, v: list) -> list:
        dup = sorted({str(x) for x in v if v.count(x) > 1})
        if dup:
            raise ValueError(f"listed twice: {', '.join(dup)}")
        return v


def load_generalization_config(path: str | Path, overrides: Sequence[str] = ()) -> GeneralizationConfig:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"generalization config not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"generalization config {p} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"generalization config {p} must hold a mapping at the top level")
    data = apply_overrides(data, list(overrides))
    try:
        g = GeneralizationConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, f"invalid generalization config ({p}):")) from None
    g._source_dir = p.resolve().parent
    return g


def scaled_budget(budget: CellBudget, scale: float) -> dict[str, Any]:
    """``runtime.budget`` of a cell: each limit times ``scale`` (counts rounded up, at least 1)."""
    if not scale > 0 or not math.isfinite(scale):
        raise ConfigError(f"--budget must be a positive number (a multiplier of the per-cell budget), got {scale}")

    def count(n: int) -> int:
        return max(1, math.ceil(round(n * scale, 6)))  # round: 0.07 * 100 is 7.000000000000001

    out: dict[str, Any] = {}
    if budget.env_steps is not None:
        out["env_steps"] = count(budget.env_steps)
    if budget.episodes is not None:
        out["episodes"] = count(budget.episodes)
    if budget.wall_time_s is not None:
        out["wall_time_s"] = budget.wall_time_s * scale
    if not out:
        raise ConfigError("budget: give at least one of env_steps, episodes, wall_time_s")
    return out


def cell_config(
    g: GeneralizationConfig, method: str, train_map: str, seed: int, budget_scale: float, uri: str | None
) -> Config:
    """The full experiment config of one cell: base → method preset → overrides → cell values (the
    overrides come after the preset, so that an ablation can take one of a method's switches away)."""
    source = g.base_configs.get(method, {}).get(train_map, g.base_config)
    if source is None:
        data: dict[str, Any] = {}
    else:
        base = Path(source)
        base = base if base.is_absolute() else g._source_dir / base
        data = load_config(base).model_dump(mode="json")
    budget = g.budget if g.budget is not None else CellBudget.model_validate(data.get("runtime", {}).get("budget", {}))
    for key, value in flatten(METHOD_PRESET[method]).items():
        set_dotted(data, key, value, f"method {method!r}")
    data = apply_overrides(data, g.overrides)
    data.setdefault("env", {})["map"] = train_map
    rt = data.setdefault("runtime", {})
    rt.update({"train_maps": [train_map], "seed": seed, "budget": scaled_budget(budget, budget_scale)})
    tr = data.setdefault("tracking", {})
    # Checkpoint artifacts make every cell re-evaluable later with `csaot eval --run`.
    tr.update(
        {"experiment": g.experiment, "run_name": f"{method}-{Path(train_map).stem}-seed{seed}", "log_checkpoints": True}
    )
    if uri is not None:
        tr["uri"] = uri
    cfg = config_from_dict(data, f"generalization cell {method}/{train_map}/seed {seed}")
    train_seeds = set(cfg.runtime.procedural_train.seeds())
    test_seeds = set(range(g.procedural.seed, g.procedural.seed + g.procedural.count))
    if train_seeds & test_seeds:  # an "unseen" test map must never be a training map
        raise ConfigError(
            f"runtime.procedural_train seeds {min(train_seeds)}..{max(train_seeds)} overlap the unseen "
            f"test maps' seeds procedural.seed={g.procedural.seed}..{max(test_seeds)}; move one of them"
        )
    return cfg


def procedural_specs(p: ProceduralMaps) -> list[MapSpec]:
    """The unseen test maps, regenerated identically from their seeds on every run."""
    from csaot_dist.env.procedural import generate_map

    return [generate_map(seed=p.seed + k, difficulty=p.difficulty, name=f"Procedural{k}") for k in range(p.count)]
