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

A job stopped part-way (a session's end, a lost node) is finished by re-running the same command: a
cell whose training config an earlier job in the experiment trained to the end, and whose eval run
tested the same maps and episodes, is taken as it is (``reuse``; evaluate/cells.py), so its runs stay
nested under the parent that made them. With ``reuse_scope: store`` (the default) a finished run with the
cell's config in any other experiment counts too (a seed that ``scripts/study.py`` trained, say): it is
tested, not trained again, and stays in its own experiment.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from csaot_dist.config import flatten
from csaot_dist.evaluate.cells import (
    CELL_TAG,
    CONFIG_TAG,
    EVAL_TAG,
    config_digest,
    eval_digest,
    eval_settings,
    finished_eval,
    finished_training,
    retire_stale,
)
from csaot_dist.evaluate.evaluate import evaluate_run, init_ray, resolve_maps
from csaot_dist.evaluate.generalize_config import (  # noqa: F401  (re-exported: the job's config API)
    METHOD_LABEL,
    METHOD_PAIRS,
    METHOD_PRESET,
    PAPER_RESULTS,
    CellBudget,
    EvalSettings,
    GeneralizationConfig,
    Method,
    ProceduralMaps,
    cell_config,
    load_generalization_config,
    method_overrides,
    procedural_specs,
    scaled_budget,
)
from csaot_dist.evaluate.tables import EpisodeResult, Table, csv_text, markdown_table, pm, summarize
from csaot_dist.tracking import Tracker, resolve_uri

log = logging.getLogger(__name__)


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
    reused: int = 0  # finished training and eval runs of earlier jobs taken instead of being run again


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
    from mlflow import MlflowClient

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
        client = MlflowClient(resolve_uri(uri))
        for i, ((method, train_map, seed), cfg) in enumerate(configs.items()):
            name = f"{method}/{train_names[g.train_maps.index(train_map)]}/seed{seed}"
            digest = config_digest(cfg)
            tested = eval_digest(eval_settings(g.eval.model_dump(mode="json"), cfg), test_specs)
            # One lookup: the job's own experiment, or the whole store with the job's own runs first.
            scope = None if g.reuse_scope == "store" else g.experiment
            done = finished_training(client, digest, scope, cfg, prefer=g.experiment) if g.reuse else None
            if done is not None:  # trained before (an earlier, stopped job): only what is missing runs
                train_id, checkpoints = done.info.run_id, None  # its checkpoints: the run's artifacts
                log.info(
                    "generalize cell %d/%d: %s, reusing finished training run %s", i + 1, len(configs), name, train_id
                )
            else:
                log.info("generalize cell %d/%d: %s", i + 1, len(configs), name)
                retire_stale(client, digest, cfg.runtime.log_interval_s)
                trained = train(
                    cfg,
                    show_progress=show_progress,
                    parent_run_id=parent.run_id,
                    tags={CELL_TAG: name, CONFIG_TAG: digest},
                )
                train_id, checkpoints = trained.run_id, trained.checkpoints
            old = finished_eval(client, done, tested) if done is not None else None
            if old is not None:
                eval_id, episodes = old
            else:
                ev = evaluate_run(
                    train_id,
                    maps=test_specs,
                    episodes=g.eval.episodes,
                    seed=g.eval.seed,
                    checkpoint=checkpoints,
                    uri=uri,
                    show_progress=show_progress,
                    randomize=g.eval.randomize,
                    tags={"generalize.parent": parent.run_id, EVAL_TAG: tested},
                    action_point=cfg.agents.action_point,
                    weights=cfg.agents.weights,
                )
                eval_id, episodes = ev.run_id, ev.episodes
            result.cells.append(Cell(method, name.split("/")[1], seed, train_id, eval_id, episodes))
            result.reused += int(done is not None) + int(old is not None)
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
