"""``csaot generalize``: the paper's protocol — train on one map, test on all — for CSAOT and SingleAgent.

For every method × training map × seed ("cell") the job trains through the normal runtime
(``driver.train``, so ``--address`` and ``runtime.mode`` mean what they mean for ``csaot train``),
then evaluates the cell's final checkpoints on the test maps plus seeded procedurally generated
unseen maps. MLflow layout: one parent run (``csaot.kind=generalize``) → a child training run per
cell (tag ``mlflow.parentRunId``) → that run's nested eval run. The parent holds the train-map ×
test-map tables of EL and CR per method (mean ± std over seeds and episodes, pooled) as CSV and
Markdown, a heat map of each, the CSAOT − SingleAgent difference tables (and CSAOT-gt − SingleAgent-gt), the per-cell CSV, the
generated map specs, the paper-format table (each map trained and tested on itself, beside the
paper's Tables 2–3) and the learning curves (training EL against env steps, mean ± std over seeds).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import yaml
from pydantic import Field, PrivateAttr, ValidationError, field_validator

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
from csaot_dist.evaluate.evaluate import evaluate_run, init_ray, resolve_maps
from csaot_dist.evaluate.tables import EpisodeResult, Table, csv_text, markdown_table, pm, summarize
from csaot_dist.methods import METHODS
from csaot_dist.tracking import Tracker, resolve_uri

log = logging.getLogger(__name__)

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
    budget: CellBudget = Field(default_factory=lambda: CellBudget(env_steps=50_000))
    eval: EvalSettings = Field(default_factory=EvalSettings)
    procedural: ProceduralMaps = Field(default_factory=ProceduralMaps)
    _source_dir: Path = PrivateAttr(default_factory=Path.cwd)  # base_config is relative to the YAML file

    @field_validator("overrides")
    @classmethod
    def _not_the_method(cls, v: list[str]) -> list[str]:
        bad = [o for o in v if o.split("=", 1)[0].strip() == "agents.method"]
        if bad:
            raise ValueError(f"{bad[0]!r}: a cell's method comes from `methods`, not from the overrides")
        return v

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
    if g.base_config is None:
        data: dict[str, Any] = {}
    else:
        base = Path(g.base_config)
        base = base if base.is_absolute() else g._source_dir / base
        data = load_config(base).model_dump(mode="json")
    for key, value in flatten(METHOD_PRESET[method]).items():
        set_dotted(data, key, value, f"method {method!r}")
    data = apply_overrides(data, g.overrides)
    data.setdefault("env", {})["map"] = train_map
    rt = data.setdefault("runtime", {})
    rt.update({"train_maps": [train_map], "seed": seed, "budget": scaled_budget(g.budget, budget_scale)})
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


# ------------------------------------------------------------------------------------------- job
@dataclass
class Cell:
    method: str
    train_map: str
    seed: int
    train_run_id: str
    eval_run_id: str
    episodes: list[EpisodeResult]


@dataclass
class GeneralizeResult:
    run_id: str
    cells: list[Cell]
    tables: dict[str, Table] = field(default_factory=dict)  # "el_csaot", "cr_single", "el_diff", ...
    artifacts: list[str] = field(default_factory=list)


def build_tables(
    cells: Sequence[Cell], methods: Sequence[str], train_maps: Sequence[str], test_maps: Sequence[str]
) -> dict[str, Table]:
    """EL and CR tables per method (train × test, pooled over seeds and episodes) and, with both
    methods, CSAOT − SingleAgent."""
    tables: dict[str, Table] = {}
    for key, label, get in (("el", "EL", lambda e: e.length), ("cr", "CR", lambda e: e.cumulative_reward)):
        for m in methods:
            t = Table.empty(
                f"{label} of {METHOD_LABEL[m]} (mean ± std over seeds and episodes)", "train map", train_maps, test_maps
            )
            for train in train_maps:
                for test in test_maps:
                    vals = [
                        get(e)
                        for c in cells
                        if c.method == m and c.train_map == train
                        for e in c.episodes
                        if e.map == test
                    ]
                    if vals:
                        t.set(train, test, float(np.mean(vals)), float(np.std(vals)))
            tables[f"{key}_{m}"] = t
        for a, b, suffix in METHOD_PAIRS:
            if a in methods and b in methods:
                tables[f"{key}_diff{suffix}"] = tables[f"{key}_{a}"].minus(
                    tables[f"{key}_{b}"], f"{label}: {METHOD_LABEL[a]} − {METHOD_LABEL[b]}"
                )
    return tables


def paper_table(cells: Sequence[Cell], methods: Sequence[str], train_maps: Sequence[str]) -> str:
    """The paper's format: per map and method, EL and CR (mean ± std over seeds and episodes) of the
    cells trained AND tested on that map, beside the paper's numbers and the share of full-length
    episodes."""
    rows = []
    for name in train_maps:
        for m in methods:
            eps = [e for c in cells if c.method == m and c.train_map == name for e in c.episodes if e.map == name]
            if not eps:
                continue
            s = summarize(name, eps)
            paper = PAPER_RESULTS.get((m, name))
            seeds = len({c.seed for c in cells if c.method == m and c.train_map == name})
            rows.append(
                [
                    name,
                    METHOD_LABEL[m],
                    f"{pm(s.el_mean, s.el_std, 1)} / {s.max_length}",
                    pm(s.cr_mean, s.cr_std),
                    f"{s.success_rate:.0%}",
                    f"{s.collision_rate:.0%}",
                    str(seeds),
                    "–" if paper is None else pm(*paper[0], 0),
                    "–" if paper is None else pm(*paper[1]),
                ]
            )
    return markdown_table(
        ["Map", "Method", "EL (ours)", "CR (ours)", "full-length", "collision", "seeds", "EL (paper)", "CR (paper)"],
        rows,
        "Trained and tested on the same map (the paper's Tables 2–3 format)",
    )


def training_curves(cells: Sequence[Cell], uri: str | None) -> dict[tuple[str, str], list[list[tuple[float, float]]]]:
    """Each cell's training EL history on its map: {(method label, map): [per seed [(env_steps, EL)]]}."""
    from mlflow import MlflowClient

    client = MlflowClient(resolve_uri(uri))  # the store the cells were logged to, as the rest of the job resolves it
    curves: dict[tuple[str, str], list[list[tuple[float, float]]]] = {}
    for c in cells:
        hist = client.get_metric_history(c.train_run_id, f"train/{c.train_map}/episode_length")
        curves.setdefault((METHOD_LABEL[c.method], c.train_map), []).append(
            sorted((float(h.step), float(h.value)) for h in hist)
        )
    return curves


def _curves_csv(curves: dict[tuple[str, str], list[list[tuple[float, float]]]]) -> str:
    rows = [
        (m, name, k, int(step), f"{el:.4f}")
        for (m, name), per_seed in curves.items()
        for k, seed in enumerate(per_seed)
        for step, el in seed
    ]
    return csv_text(("method", "train_map", "seed_index", "env_steps", "episode_length"), rows)


def _cells_csv(cells: Sequence[Cell]) -> str:
    rows = []
    for c in cells:
        for test in dict.fromkeys(e.map for e in c.episodes):
            eps = [e for e in c.episodes if e.map == test]
            el = np.array([e.length for e in eps], float)
            cr = np.array([e.cumulative_reward for e in eps], float)
            rows.append(
                (
                    c.method,
                    c.train_map,
                    c.seed,
                    test,
                    len(eps),
                    f"{el.mean():.4f}",
                    f"{el.std():.4f}",
                    f"{cr.mean():.4f}",
                    f"{cr.std():.4f}",
                    f"{np.mean([e.success for e in eps]):.4f}",
                    f"{np.mean([e.collision for e in eps]):.4f}",
                    c.train_run_id,
                    c.eval_run_id,
                )
            )
    return csv_text(
        (
            "method",
            "train_map",
            "seed",
            "test_map",
            "episodes",
            "el_mean",
            "el_std",
            "cr_mean",
            "cr_std",
            "success_rate",
            "collision_rate",
            "train_run_id",
            "eval_run_id",
        ),
        rows,
    )


def generalize(
    g: GeneralizationConfig,
    *,
    budget_scale: float = 1.0,
    address: str | None = None,
    uri: str | None = None,
    show_progress: bool = True,
) -> GeneralizeResult:
    import ray

    from csaot_dist.evaluate.plots import heatmap, seed_curves
    from csaot_dist.runtime.driver import train
    from csaot_dist.tracking.figures import plt

    # Everything that can fail on input fails before the first cell trains.
    configs = {
        (m, tm, s): cell_config(g, m, tm, s, budget_scale, uri)
        for m in g.methods
        for tm in g.train_maps
        for s in g.seeds
    }
    train_names = [s.name for s in resolve_maps(g.train_maps)]
    generated = procedural_specs(g.procedural)
    test_specs = resolve_maps([*g.test_maps, *generated])
    test_names = [s.name for s in test_specs]

    # One store for the parent, every cell and every evaluation (a base config may name it).
    uri = uri or next(iter(configs.values())).tracking.uri
    parent = Tracker(
        uri,
        g.experiment,
        run_name=g.run_name,
        tags={"csaot.kind": "generalize", "methods": ",".join(METHOD_LABEL[m] for m in g.methods)},
    )
    result = GeneralizeResult(parent.run_id, [])
    status = "FAILED"
    started_ray = False
    try:
        parent.log_params({**flatten(g.model_dump(mode="json")), "budget_scale": budget_scale})
        for spec in generated:  # loadable with `--maps` / load_map after downloading
            parent.log_text(spec.to_yaml(), f"maps/{spec.name}.yaml")
        # One Ray instance for every cell's training and evaluation.
        started_ray = init_ray(address, num_cpus=os.cpu_count() or 1)
        for i, ((method, train_map, seed), cfg) in enumerate(configs.items()):
            log.info("generalize cell %d/%d: %s on %s, seed %d", i + 1, len(configs), method, train_map, seed)
            trained = train(cfg, show_progress=show_progress, parent_run_id=parent.run_id)
            ev = evaluate_run(
                trained.run_id,
                maps=test_specs,
                episodes=g.eval.episodes,
                seed=g.eval.seed,
                checkpoint=trained.checkpoints,
                uri=uri,
                show_progress=show_progress,
                randomize=g.eval.randomize,
                tags={"generalize.parent": parent.run_id},
            )
            result.cells.append(
                Cell(method, train_names[g.train_maps.index(train_map)], seed, trained.run_id, ev.run_id, ev.episodes)
            )
            parent.log_metrics({"generalize/cells_done": i + 1}, step=i + 1)
            parent.flush()

        result.tables = build_tables(result.cells, g.methods, train_names, test_names)
        parent.log_text(_cells_csv(result.cells), "tables/cells.csv")
        result.artifacts.append("tables/cells.csv")
        summary = [f"# Generalization: train on one map, test on all ({', '.join(test_names)})", ""]
        for key, table in result.tables.items():
            parent.log_text(table.to_csv(), f"tables/{key}.csv")
            parent.log_text(table.to_markdown(), f"tables/{key}.md")
            fig = heatmap(table, center="_diff" in key)
            parent.log_figure(fig, f"figures/{key}.png")
            plt.close(fig)
            result.artifacts += [f"tables/{key}.csv", f"tables/{key}.md", f"figures/{key}.png"]
            summary.append(table.to_markdown())
        paper = paper_table(result.cells, g.methods, train_names)
        parent.log_text(paper, "tables/paper_format.md")
        summary.insert(2, paper)
        curves = training_curves(result.cells, uri)
        parent.log_text(_curves_csv(curves), "tables/learning_curves.csv")
        max_el = {s.name: s.max_episode_length for s in test_specs}
        fig = seed_curves(curves, max_el)
        parent.log_figure(fig, "figures/learning_curves.png")
        plt.close(fig)
        result.artifacts += ["tables/paper_format.md", "tables/learning_curves.csv", "figures/learning_curves.png"]
        parent.log_text("\n".join(summary), "summary.md")
        result.artifacts.append("summary.md")
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        if started_ray:
            ray.shutdown()
        parent.finish(status)
    return result
