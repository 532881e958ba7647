"""The seeded study behind ``scripts/study.py`` and ``csaot ablations``: arms (a config plus overrides) each
trained on N seeds, each trained run tested on randomised episodes and with its frames blanked (the blind
control), beside the zero-action, random and scripted baselines on the same maps and episodes.

Each (arm, seed) is one cell: a training run tagged ``study.cell`` in the arm's MLflow experiment plus its
nested eval runs. A cell that already finished (in an earlier session, say) is reused, not retrained, so a
long study is run in pieces: rerun the same command until it has every cell; so is a run with the same
training config that another study or ``csaot generalize`` finished (tag ``generalize.config``, cells.py),
whichever experiment holds it. The table's EL is the mean over seeds of each seed's mean over its test
episodes, with a percentile bootstrap 95 % interval over the seeds (``statistics.seed_means_ci``);
full-length % and CR pool the episodes. The learning curves (training EL against env steps, binned, mean over
seeds) and their area under the curve (AUC: the binned curve's mean, i.e. normalised by the budget) are
written too.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csaot_dist.config import load_config
from csaot_dist.env.maps import load_map
from csaot_dist.evaluate.baseline_runs import evaluate_baselines, solvable_procedural
from csaot_dist.evaluate.cells import CONFIG_TAG, config_digest, finished_training, retire_stale, trained_with
from csaot_dist.evaluate.evaluate import evaluate_run
from csaot_dist.evaluate.tables import (
    EpisodeResult,
    bootstrap_ci,
    episodes_from_csv,
    iqm_ci,
    markdown_table,
    probability_of_improvement,
    seed_means_ci,
)
from csaot_dist.runtime.driver import train

log = logging.getLogger("study")


def client_for(uri: str):
    from mlflow import MlflowClient

    return MlflowClient(uri)


def _children(client, run) -> list:
    return client.search_runs([run.info.experiment_id], f"tags.mlflow.parentRunId = '{run.info.run_id}'")


def _eval_episodes(client, eval_run) -> list[EpisodeResult]:
    import mlflow

    path = mlflow.artifacts.download_artifacts(
        run_id=eval_run.info.run_id, artifact_path="eval/episodes.csv", tracking_uri=client.tracking_uri
    )
    return episodes_from_csv(Path(path).read_text())


def train_wall_s(run) -> float:
    """The cell's training time: the study's own tag, else (a run reused from another job) the run's span."""
    if (tag := run.data.tags.get("study.train_wall_s")) is not None:
        return float(tag)
    if run.info.end_time is None:
        return float("nan")
    return (run.info.end_time - run.info.start_time) / 1000.0


def cell(
    uri: str, config: Path, seed: int, sets: list[str], maps: list[str], episodes: int, label: str, validation: int = 0
) -> dict:
    """Train (unless finished before) and evaluate (unless done before) one seed of one config; with
    ``validation`` > 0 also on that many validation episodes (``csaot eval --validation``)."""
    cfg = load_config(
        config, [*sets, f"runtime.seed={seed}", f"tracking.uri={uri}", f"tracking.run_name={label}-seed{seed}"]
    )
    client = client_for(uri)
    key = f"{label}/seed{seed}"
    exp = client.get_experiment_by_name(cfg.tracking.experiment)
    runs = (
        []
        if exp is None
        else client.search_runs([exp.experiment_id], f"tags.`study.cell` = '{key}' and attributes.status = 'FINISHED'")
    )
    digest = config_digest(cfg)
    # The label alone does not make a cell: the same label under other overrides (another budget) is another one.
    runs = [r for r in runs if trained_with(client, r, digest)]
    if runs:
        run = runs[0]
        log.info("%s: reusing finished training run %s", key, run.info.run_id)
    # this config and seed, trained by another job
    elif (same := finished_training(client, digest, cfg=cfg)) is not None:
        run = same
        log.info("%s: reusing finished training run %s (the same config, trained by another job)", key, run.info.run_id)
    else:
        # An earlier attempt at this cell that a stopped session left RUNNING is marked KILLED first.
        retire_stale(client, digest, cfg.runtime.log_interval_s)
        t0 = time.monotonic()
        result = train(cfg, show_progress=True, tags={CONFIG_TAG: digest})
        client.set_tag(result.run_id, "study.cell", key)
        client.set_tag(result.run_id, "study.train_wall_s", f"{time.monotonic() - t0:.1f}")
        run = client.get_run(result.run_id)
    out = {"run": run, "label": label, "seed": seed}
    wanted = [("eval", "test", False, episodes), ("blind", "test", True, episodes)]
    if validation > 0:
        wanted.append(("validation", "validation", False, validation))
    for key, split, blind, n in wanted:
        done = [
            c
            for c in _children(client, run)
            if c.data.tags.get("csaot.kind") == "eval"
            and c.data.tags.get("eval.split", "test") == split
            and c.data.tags.get("blind") == str(blind).lower()
            and c.info.status == "FINISHED"
            and c.data.params.get("eval.episodes") == str(n)
            and c.data.tags.get("eval.maps") == ",".join(maps)
            and c.data.params.get("eval.action_point", "mean") == cfg.agents.action_point
        ]
        if done:
            out[key] = _eval_episodes(client, done[0])
        else:
            res = evaluate_run(
                run.info.run_id,
                maps=maps,
                episodes=n,
                uri=uri,
                blind=blind,
                show_progress=False,
                action_point=cfg.agents.action_point,
                split=split,
            )
            out[key] = res.episodes
    return out


def learning_curve(client, run, map_name: str, budget: int, bins: int = 20) -> np.ndarray:
    hist = client.get_metric_history(run.info.run_id, f"train/{map_name}/episode_length")
    steps = np.array([m.step for m in hist], float)
    vals = np.array([m.value for m in hist], float)
    edges = np.linspace(0, budget, bins + 1)
    curve = np.full(bins, np.nan)
    for i in range(bins):
        sel = (steps > edges[i]) & (steps <= edges[i + 1])
        if sel.any():
            curve[i] = vals[sel].mean()
    # An empty bin (no episode ended in it) carries the previous bin's value.
    for i in range(1, bins):
        if np.isnan(curve[i]):
            curve[i] = curve[i - 1]
    return curve


def curve_span(budget: int | None, runs: list) -> int:
    """The env steps a config's learning curves cover: its env-step budget, or, where the clock alone decides
    (no ``runtime.budget.env_steps``), the fewest that any of its seeds' runs reached (``perf/env_steps``),
    so that every seed's curve spans the whole range."""
    if budget:
        return int(budget)
    reached = [int(r.data.metrics.get("perf/env_steps", 0)) for r in runs]
    if not reached or min(reached) <= 0:
        raise SystemExit("a run without an env-step budget logged no perf/env_steps: give --auc-budget")
    return min(reached)


REACHED = 0.98  # a run counts as having reached a span at this share of it (steps come in whole fragments)


def short_of(cells: list[dict], span: int) -> dict[int, int]:
    """{seed: env steps reached} of the cells whose run stopped before ``REACHED`` × ``span`` (``perf/env_steps``)."""
    out = {}
    for c in cells:
        steps = int(c["run"].data.metrics.get("perf/env_steps", 0))
        if steps < REACHED * span:
            out[c["seed"]] = steps
    return out


def _stopped(short: dict[int, int]) -> str:
    return "seed " + ", ".join(f"{s} stopped at {n}" for s, n in sorted(short.items()))


def row(label: str, per_seed: list[list[EpisodeResult]], map_name: str, extra: str = "") -> list[str]:
    eps = [e for s in per_seed for e in s if e.map == map_name]
    if len(per_seed) == 1:  # a baseline (no training seeds): the interval is over its episodes
        mean = float(np.mean([e.length for e in eps]))
        lo, hi = bootstrap_ci([e.length for e in eps])
    else:
        mean, lo, hi = seed_means_ci([[e.length for e in s if e.map == map_name] for s in per_seed])
    full = np.mean([e.success for e in eps])
    coll = np.mean([e.collision for e in eps])
    cr = np.array([e.cumulative_reward for e in eps])
    ious = [e.iou for e in eps if e.iou is not None and np.isfinite(e.iou)]
    q, qlo, qhi = iqm_ci([[e.length for e in s if e.map == map_name] for s in per_seed])
    return [
        label,
        map_name,
        str(len(per_seed)),
        str(len(eps)),
        f"{mean:.1f} [{lo:.1f}, {hi:.1f}] / {eps[0].max_length}",
        f"{q:.1f}" if len(per_seed) == 1 else f"{q:.1f} [{qlo:.1f}, {qhi:.1f}]",
        f"{full:.0%}",
        f"{coll:.0%}",
        f"{cr.mean():.1f} ± {cr.std():.1f}",
        f"{np.mean(ious):.2f}" if ious else "–",
        extra,
    ]


def validation_tables(
    cells: dict[str, list[dict]], maps_of: dict[str, list[str]], name_of: dict[str, str], episodes: int
) -> str:
    """The validation episodes' table (each seed's mean EL, their mean over seeds with its interval) and the
    probability of improvement between the configs on them: where a study chooses, never what it reports."""
    rows, pairs = [], []
    labels = list(cells)
    for label in labels:
        for m in maps_of[label]:
            per_seed = [c["validation"] for c in cells[label]]
            seeds = " / ".join(f"{np.mean([e.length for e in s if e.map == name_of[m]]):.1f}" for s in per_seed)
            rows.append([*row(label, per_seed, name_of[m])[:5], seeds])
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            for m in maps_of[a]:
                if m in maps_of[b]:
                    va = [c["validation"] for c in cells[a]]
                    vb = [c["validation"] for c in cells[b]]
                    pairs.append(improvement(a, b, va, vb, name_of[m]))
    md = markdown_table(
        ["method [config]", "map", "seeds", "episodes", "EL mean [95 % CI]", "EL per seed"],
        rows,
        f"{episodes} validation episodes per seed and map (choose configs on these; report the test episodes)",
    )
    if pairs:
        md += "\n" + markdown_table(
            ["method A", "method B", "map", "P(A > B) [95 % CI]"], pairs, "Probability of improvement on validation"
        )
    return md


def improvement(
    a: str, b: str, per_seed_a: list[list[EpisodeResult]], per_seed_b: list[list[EpisodeResult]], map_name: str
) -> list[str]:
    """[a, b, map, P(a > b) [95 % CI]] over the two methods' per-seed mean EL on ``map_name``."""

    def means(per_seed):
        return [float(np.mean([e.length for e in s if e.map == map_name])) for s in per_seed]

    p, lo, hi = probability_of_improvement(means(per_seed_a), means(per_seed_b))
    return [a, b, map_name, f"{p:.2f} [{lo:.2f}, {hi:.2f}]"]


def worst(label: str, per_seed: list[list[EpisodeResult]], names: list[str]) -> list[str]:
    """[label, the map of lowest mean EL / max EL, that share, how many maps reach 0.8 of their max]."""
    share = {}
    for n in names:
        eps = [e for s in per_seed for e in s if e.map == n]
        share[n] = float(np.mean([e.length for e in eps])) / eps[0].max_length
    low = min(share, key=lambda n: share[n])
    return [label, low, f"{share[low]:.2f}", f"{sum(v >= 0.8 for v in share.values())} of {len(share)}"]


def map_names(values: list[str] | None) -> list[str]:
    """``--maps`` as given: space-separated values, each of which may be comma-separated (as ``csaot eval --maps``)."""
    return [m.strip() for item in values or () for m in item.split(",") if m.strip()]


@dataclass(frozen=True)
class Arm:
    """One row group of a study: ``config`` with ``sets`` on top, trained on every seed, named ``label``."""

    label: str
    config: Path
    sets: tuple[str, ...] = ()


def config_arm(config: Path, sets: list[str]) -> Arm:
    """The arm of a plain config (scripts/study.py): labelled ``method [file stem]``."""
    return Arm(f"{load_config(config, sets).agents.method} [{config.stem}]", config, tuple(sets))


@dataclass
class StudyResult:
    markdown: str
    cells: dict[str, list[dict]]  # label -> one dict per seed: run, eval, blind (and validation) episodes
    auc: dict[str, np.ndarray]  # label -> each seed's AUC of training EL


def run_study(
    arms: list[Arm],
    seeds: list[int],
    uri: str,
    out: Path,
    maps: list[str] | None = None,
    procedural: list[str] = (),  # type: ignore[assignment]
    episodes: int = 20,
    validation: int = 0,
    auc_budget: int | None = None,
) -> StudyResult:
    """Train and test every arm on every seed (finished cells reused), write ``out``/results.md and
    ``out``/curves.png, and return the tables with what they were made from."""
    out.mkdir(parents=True, exist_ok=True)
    client = client_for(uri)
    extra_maps = []
    for spec in procedural:
        try:
            count, seed, difficulty = spec.split(":")
            extra_maps += solvable_procedural(int(count), int(seed), float(difficulty))
        except ValueError:
            raise SystemExit(f"--procedural {spec!r}: write COUNT:SEED:DIFFICULTY, e.g. 5:7000:0.8") from None
    cells: dict[str, list[dict]] = {}
    maps_of: dict[str, list[str]] = {}
    train_map_of: dict[str, str] = {}
    budgets: dict[str, int | None] = {}
    if len({a.label for a in arms}) < len(arms):
        raise SystemExit(f"arms {[a.label for a in arms]}: each needs its own label (its cells are found by it)")
    for arm in arms:
        cfg = load_config(arm.config, list(arm.sets))
        arm_maps = [*(maps or ([] if extra_maps else [cfg.env.map])), *extra_maps]
        maps_of[arm.label], budgets[arm.label] = arm_maps, cfg.runtime.budget.env_steps
        train_map_of[arm.label] = load_map(cfg.env.map).name
        cells[arm.label] = [
            cell(uri, arm.config, s, list(arm.sets), arm_maps, episodes, arm.label, validation) for s in seeds
        ]

    all_maps = list(dict.fromkeys(m for ms in maps_of.values() for m in ms))
    base = evaluate_baselines(
        maps=all_maps,
        episodes=episodes,
        uri=uri,
        show_progress=False,
        config=load_config(arms[0].config, list(arms[0].sets)),
    )

    header = [
        "method [config]",
        "map",
        "seeds",
        "episodes",
        "EL mean [95 % CI]",
        "EL IQM [95 % CI]",
        "full-length",
        "collision",
        "CR",
        "detection IoU",
        "train time / seed",
    ]
    name_of = {m: load_map(m).name for m in all_maps}  # episodes carry the map's own name
    rows, worst_rows = [], []
    for label, cs in cells.items():
        wall = np.mean([train_wall_s(c["run"]) for c in cs])
        # a seed its clock stopped before the env-step budget is said beside the train time: not the budget's policy
        budget = budgets[label]
        short = short_of(cs, budget) if budget else {}
        time_note = f"{wall / 60:.1f} min" + (f"; {_stopped(short)}" if short else "")
        for m in maps_of[label]:
            rows.append(row(label, [c["eval"] for c in cs], name_of[m], time_note))
            rows.append(row(f"{label} (blind)", [c["blind"] for c in cs], name_of[m]))
        worst_rows.append(worst(label, [c["eval"] for c in cs], [name_of[m] for m in maps_of[label]]))
    for name, res in base.items():
        for m in all_maps:
            rows.append(row(name, [res.episodes], name_of[m], "–"))
        worst_rows.append(worst(name, [res.episodes], list(name_of.values())))
    md = markdown_table(
        header,
        rows,
        f"{episodes} randomised test episodes per seed and map, seeds {seeds} "
        "(CI over training seeds; over episodes for the baselines)",
    )
    labels = list(cells)
    pairs = [
        improvement(a, b, [c["eval"] for c in cells[a]], [c["eval"] for c in cells[b]], name_of[m])
        for i, a in enumerate(labels)
        for b in labels[i + 1 :]
        for m in maps_of[a]
        if m in maps_of[b]
    ]
    if pairs:
        md += "\n" + markdown_table(
            ["method A", "method B", "map", "P(A > B) [95 % CI]"],
            pairs,
            "Probability of improvement (a seed of A against a seed of B, mean test EL)",
        )
    if validation > 0:
        md += "\n" + validation_tables(cells, maps_of, name_of, validation)
    if len(all_maps) > 1:
        md += "\n" + markdown_table(
            ["method [config]", "worst map", "its EL / max EL", "maps at >= 0.8 of max EL"],
            worst_rows,
            "The worst test map (mean EL over seeds and episodes, as a share of the map's max EL)",
        )

    # Learning curves and their area.
    from csaot_dist.tracking.figures import plt

    fig, ax = plt.subplots(figsize=(7, 4))
    auc_rows, aucs = [], {}
    for label, cs in cells.items():
        m = train_map_of[label]
        span = auc_budget or curve_span(budgets[label], [c["run"] for c in cs])
        # A seed that stopped before the span (its clock ran out first) would carry its last value over the rest
        # of the span: its curve says nothing there, so it is left out of the curve and the area, and named.
        short = short_of(cs, span)
        kept = [c for c in cs if c["seed"] not in short]
        if not kept:
            auc_rows.append([label, m, f"{span}", f"no seed reached {span} env steps ({_stopped(short)})"])
            aucs[label] = np.array([])
            continue
        curves = np.array([learning_curve(client, c["run"], m, span) for c in kept])
        x = np.linspace(0, span, curves.shape[1] + 1)[1:]
        ax.plot(x, curves.mean(0), label=label)
        ax.fill_between(x, curves.min(0), curves.max(0), alpha=0.2)
        aucs[label] = np.nanmean(curves, axis=1)
        auc, lo, hi = seed_means_ci([[float(a)] for a in aucs[label]])
        note = f" ({_stopped(short)}: left out)" if short else ""
        auc_rows.append([label, m, f"{span}", f"{auc:.2f} [{lo:.2f}, {hi:.2f}]{note}"])
    ax.set_xlabel("env steps")
    ax.set_ylabel("training EL (stochastic policy)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)
    md += "\n" + markdown_table(
        ["method [config]", "map", "env steps", "AUC of training EL [95 % CI over seeds]"],
        auc_rows,
        "Area under the learning curve (mean training EL over the budget)",
    )
    (out / "results.md").write_text(md)
    return StudyResult(md, cells, aucs)
