"""A seeded study of one or more configs: train each on N seeds, test each trained run on
randomised episodes and with its frames blanked (the blind control), and write the results table
beside the zero-action, random and FollowTarget baselines on the same maps and episodes.

Each (config, seed) is one cell: a training run tagged ``study.cell`` in the config's MLflow
experiment plus its two nested eval runs. A cell that already finished (in an earlier session, say)
is reused, not retrained, so a long study is run in pieces: rerun the same command until it has
every cell; so is a run with the same training config that another study or ``csaot generalize``
finished (tag ``generalize.config``, evaluate/cells.py), whichever experiment holds it. The table's EL
is the mean over seeds of each seed's mean over its test episodes, with a percentile bootstrap 95 %
interval over the seeds (``tables.seed_means_ci``); full-length % and CR pool the episodes. The
learning curves (training EL against env steps, binned, mean over seeds) and their area under the
curve (AUC: the binned curve's mean, i.e. normalised by the budget) are written too.

    python scripts/study.py configs/recommended/SingleTurn.yaml --seeds 0 1 2 3 4 \
        --uri sqlite:///study.db --out docs/results/singleturn

``--validation N`` adds each seed's N validation episodes (``csaot eval --validation``: seeds no reported number
comes from) and their own table with the probability of improvement, to choose between configs on.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from csaot_dist.config import load_config
from csaot_dist.env.maps import load_map
from csaot_dist.evaluate.baseline_runs import evaluate_baselines, solvable_procedural
from csaot_dist.evaluate.cells import CONFIG_TAG, config_digest, finished_training, retire_stale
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


def _client(uri: str):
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


def _train_wall_s(run) -> float:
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
    client = _client(uri)
    key = f"{label}/seed{seed}"
    exp = client.get_experiment_by_name(cfg.tracking.experiment)
    runs = (
        []
        if exp is None
        else client.search_runs([exp.experiment_id], f"tags.`study.cell` = '{key}' and attributes.status = 'FINISHED'")
    )
    digest = config_digest(cfg)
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


def _row(label: str, per_seed: list[list[EpisodeResult]], map_name: str, extra: str = "") -> list[str]:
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
            rows.append([*_row(label, per_seed, name_of[m])[:5], seeds])
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            for m in maps_of[a]:
                if m in maps_of[b]:
                    va = [c["validation"] for c in cells[a]]
                    vb = [c["validation"] for c in cells[b]]
                    pairs.append(_improvement(a, b, va, vb, name_of[m]))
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


def _improvement(
    a: str, b: str, per_seed_a: list[list[EpisodeResult]], per_seed_b: list[list[EpisodeResult]], map_name: str
) -> list[str]:
    """[a, b, map, P(a > b) [95 % CI]] over the two methods' per-seed mean EL on ``map_name``."""

    def means(per_seed):
        return [float(np.mean([e.length for e in s if e.map == map_name])) for s in per_seed]

    p, lo, hi = probability_of_improvement(means(per_seed_a), means(per_seed_b))
    return [a, b, map_name, f"{p:.2f} [{lo:.2f}, {hi:.2f}]"]


def _worst(label: str, per_seed: list[list[EpisodeResult]], names: list[str]) -> list[str]:
    """[label, the map of lowest mean EL / max EL, that share, how many maps reach 0.8 of their max]."""
    share = {}
    for n in names:
        eps = [e for s in per_seed for e in s if e.map == n]
        share[n] = float(np.mean([e.length for e in eps])) / eps[0].max_length
    low = min(share, key=share.get)
    return [label, low, f"{share[low]:.2f}", f"{sum(v >= 0.8 for v in share.values())} of {len(share)}"]


def map_names(values: list[str] | None) -> list[str]:
    """``--maps`` as given: space-separated values, each of which may be comma-separated (as ``csaot eval --maps``)."""
    return [m.strip() for item in values or () for m in item.split(",") if m.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("configs", nargs="+", type=Path)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--set", dest="sets", action="append", default=[], help="override for every config")
    ap.add_argument(
        "--maps",
        nargs="+",
        default=None,
        help="test maps, space- or comma-separated as csaot eval's (default: each config's env.map)",
    )
    ap.add_argument(
        "--procedural",
        action="append",
        default=[],
        metavar="COUNT:SEED:DIFFICULTY",
        help="add COUNT unseen generated test maps from SEED on, each checked solvable by FollowTarget "
        "(evaluate.solvable_procedural); repeatable, e.g. --procedural 5:7000:0.5 --procedural 5:7100:0.8",
    )
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument(
        "--validation",
        type=int,
        default=0,
        metavar="N",
        help="also evaluate each seed on N validation episodes (episodes no reported number comes from: choose "
        "between configs on these) and add their table; 0: off",
    )
    ap.add_argument("--uri", default="sqlite:///mlflow.db")
    ap.add_argument("--out", type=Path, required=True, help="folder for results.md, results.csv, curves.png")
    ap.add_argument(
        "--auc-budget",
        type=int,
        default=None,
        help="env steps the learning curves and their AUC cover (default: each config's budget); "
        "compare methods at a budget where neither saturates",
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args.out.mkdir(parents=True, exist_ok=True)
    client = _client(args.uri)

    extra_maps = []
    for spec in args.procedural:
        try:
            count, seed, difficulty = spec.split(":")
            extra_maps += solvable_procedural(int(count), int(seed), float(difficulty))
        except ValueError:
            ap.error(f"--procedural {spec!r}: write COUNT:SEED:DIFFICULTY, e.g. 5:7000:0.8")
    cells: dict[str, list[dict]] = {}
    maps_of: dict[str, list[str]] = {}
    train_map_of: dict[str, str] = {}
    budgets: dict[str, int | None] = {}
    for config in args.configs:
        cfg = load_config(config, args.sets)
        label = f"{cfg.agents.method} [{config.stem}]"
        maps = [*(map_names(args.maps) or ([] if extra_maps else [cfg.env.map])), *extra_maps]
        maps_of[label], budgets[label] = maps, cfg.runtime.budget.env_steps
        train_map_of[label] = load_map(cfg.env.map).name
        cells[label] = [
            cell(args.uri, config, s, args.sets, maps, args.episodes, label, args.validation) for s in args.seeds
        ]

    all_maps = list(dict.fromkeys(m for ms in maps_of.values() for m in ms))
    base = evaluate_baselines(
        maps=all_maps,
        episodes=args.episodes,
        uri=args.uri,
        show_progress=False,
        config=load_config(args.configs[0], args.sets),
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
    rows, worst = [], []
    for label, cs in cells.items():
        wall = np.mean([_train_wall_s(c["run"]) for c in cs])
        for m in maps_of[label]:
            rows.append(_row(label, [c["eval"] for c in cs], name_of[m], f"{wall / 60:.1f} min"))
            rows.append(_row(f"{label} (blind)", [c["blind"] for c in cs], name_of[m]))
        worst.append(_worst(label, [c["eval"] for c in cs], [name_of[m] for m in maps_of[label]]))
    for name, res in base.items():
        for m in all_maps:
            rows.append(_row(name, [res.episodes], name_of[m], "–"))
        worst.append(_worst(name, [res.episodes], list(name_of.values())))
    md = markdown_table(
        header,
        rows,
        f"{args.episodes} randomised test episodes per seed and map, seeds {args.seeds} "
        "(CI over training seeds; over episodes for the baselines)",
    )
    labels = list(cells)
    pairs = [
        _improvement(a, b, [c["eval"] for c in cells[a]], [c["eval"] for c in cells[b]], name_of[m])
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
    if args.validation > 0:
        md += "\n" + validation_tables(cells, maps_of, name_of, args.validation)
    if len(all_maps) > 1:
        md += "\n" + markdown_table(
            ["method [config]", "worst map", "its EL / max EL", "maps at >= 0.8 of max EL"],
            worst,
            "The worst test map (mean EL over seeds and episodes, as a share of the map's max EL)",
        )

    # Learning curves and their area.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    auc_rows = []
    for label, cs in cells.items():
        m = train_map_of[label]
        span = args.auc_budget or curve_span(budgets[label], [c["run"] for c in cs])
        curves = np.array([learning_curve(client, c["run"], m, span) for c in cs])
        x = np.linspace(0, span, curves.shape[1] + 1)[1:]
        mean = curves.mean(0)
        ax.plot(x, mean, label=label)
        ax.fill_between(x, curves.min(0), curves.max(0), alpha=0.2)
        auc, lo, hi = seed_means_ci([[float(np.nanmean(c))] for c in curves])
        auc_rows.append([label, m, f"{span}", f"{auc:.2f} [{lo:.2f}, {hi:.2f}]"])
    ax.set_xlabel("env steps")
    ax.set_ylabel("training EL (stochastic policy)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out / "curves.png", dpi=110)
    md += "\n" + markdown_table(
        ["method [config]", "map", "env steps", "AUC of training EL [95 % CI over seeds]"],
        auc_rows,
        "Area under the learning curve (mean training EL over the budget)",
    )
    (args.out / "results.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
