"""``csaot baselines``: the reference rows beside every learning result — zero-action, random and the
privileged scripted drivers (``evaluate/baselines.py``) on the same evaluation episodes as ``csaot eval``,
logged as one MLflow run; and the unseen generated test maps that ``FollowTarget`` is known to solve."""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence

from csaot_dist.config import Config, EpisodeRandomization, config_from_dict
from csaot_dist.env.maps import MapSpec, load_map
from csaot_dist.evaluate.episodes import EvalError, episode_seed, run_episode
from csaot_dist.evaluate.evaluate import (
    EvalResult,
    eval_params,
    eval_randomization,
    log_eval_artifacts,
    resolve_maps,
    with_randomization,
)
from csaot_dist.evaluate.tables import EpisodeResult, summarize
from csaot_dist.runtime.method_env import MethodEnv
from csaot_dist.tracking import Tracker

log = logging.getLogger(__name__)


def baseline_config(base: Config | None = None) -> Config:
    """The config the baselines run on: ``base``'s env, the navigation-only (SingleAgent) env face."""
    data = (base or Config()).model_dump(mode="json")
    data["agents"] = {"method": "single", "use_mop": False, "task_rewards": False}
    return config_from_dict(data, "baseline config")


def baseline_episodes(
    name: str, cfg: Config, spec: MapSpec, seeds: Sequence[int], seed: int
) -> Iterator[EpisodeResult]:
    """Episodes of baseline ``name`` on one map, one per reset seed (a fresh policy per map)."""
    from csaot_dist.evaluate.baselines import make_baseline

    policy = make_baseline(name, spec, cfg.env.control_period, seed)
    env = MethodEnv(cfg, spec)
    try:
        for s in seeds:
            yield run_episode(policy, env, s)
    finally:
        env.close()


def solvable_procedural(
    count: int,
    seed: int,
    difficulty: float,
    *,
    config: Config | None = None,
    baseline: str = "follow-target",
    max_tries: int = 1000,
) -> list[str]:
    """References (``procedural:SEED:DIFFICULTY``) to the first ``count`` generated maps from ``seed`` on
    that ``baseline`` (the privileged ``FollowTarget``) tracks to full length as written (no collision,
    never lost): unseen test maps that are known to be solvable. A seed that fails is skipped."""

    cfg = with_randomization(baseline_config(config), False)
    found: list[str] = []
    for s in range(seed, seed + max_tries):
        if len(found) == count:
            return found
        ref = f"procedural:{s}:{difficulty:.2f}"
        spec = load_map(ref)
        (ep,) = baseline_episodes(baseline, cfg, spec, [episode_seed(0, 0)], 0)
        if ep.length >= spec.max_episode_length and not ep.collision:
            found.append(ref)
    if len(found) < count:
        raise EvalError(
            f"only {len(found)} of seeds {seed}..{seed + max_tries - 1} at difficulty {difficulty} are "
            f"solvable by {baseline}; asked for {count}"
        )
    return found


def evaluate_baselines(
    *,
    maps: Sequence[str | MapSpec] | None = None,
    episodes: int = 20,
    seed: int = 0,
    config: Config | None = None,
    randomize: bool | EpisodeRandomization = True,
    baselines: Sequence[str] | None = None,
    uri: str | None = None,
    experiment: str = "baselines",
    show_progress: bool = True,
) -> dict[str, EvalResult]:
    """Zero-action, random and the scripted drivers (``baselines.DEFAULT_BASELINES``, or the ``baselines``
    named, any of ``baselines.BASELINES``) on ``maps``, the same episodes
    (seeds, randomisation) ``evaluate_run`` uses. MLflow: a parent run (``csaot.kind=baselines``) with
    the results table (``tables/results.md|csv``), and a nested eval run per baseline (tags ``method`` =
    the baseline's name, ``paper_faithful=n/a``) with what an eval run logs. Serial in this process:
    no network runs, an episode is a few hundred milliseconds."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from csaot_dist.evaluate.baselines import BASELINES, DEFAULT_BASELINES
    from csaot_dist.evaluate.results_table import results_table

    if episodes < 1:
        raise EvalError(f"--episodes must be >= 1, got {episodes}")
    names = list(baselines or DEFAULT_BASELINES)
    unknown = [b for b in names if b not in BASELINES]
    if unknown:
        raise EvalError(f"unknown baseline(s) {', '.join(unknown)}; baselines are {', '.join(BASELINES)}")
    rand = eval_randomization(randomize)
    cfg = with_randomization(baseline_config(config), rand)
    specs = resolve_maps(maps)
    seeds = [episode_seed(seed, i) for i in range(episodes)]
    uri = uri if uri is not None else cfg.tracking.uri

    per_method: dict[str, dict[str, list[EpisodeResult]]] = {}
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        disable=not show_progress,
    ) as bar:
        for b in names:
            task = bar.add_task(b, total=episodes * len(specs))
            per_method[b] = {}
            for spec in specs:
                per_method[b][spec.name] = []
                for ep in baseline_episodes(b, cfg, spec, seeds, seed):
                    per_method[b][spec.name].append(ep)
                    bar.advance(task)

    parent = Tracker(
        uri,
        experiment,
        run_name="baselines",
        tags={
            "csaot.kind": "baselines",
            "paper_faithful": "n/a",
            "eval.maps": ",".join(s.name for s in specs),
            "eval.randomized": str(rand.enabled).lower(),
        },
    )
    results: dict[str, EvalResult] = {}
    status = "FAILED"
    try:
        params = {
            "eval.maps": ",".join(s.name for s in specs),
            **eval_params(episodes, seed, rand, False),
            **{k: v for k, v in cfg.flat().items() if k.startswith("env.")},
        }
        parent.log_params(params)
        for b in names:
            eps = per_method[b]
            summaries = {name: summarize(name, e) for name, e in eps.items()}
            all_eps = [e for name in eps for e in eps[name]]
            child = Tracker(
                uri,
                experiment,
                run_name=f"eval-{b}",
                parent_run_id=parent.run_id,
                tags={
                    "csaot.kind": "eval",
                    "method": b,
                    "paper_faithful": "n/a",
                    "blind": "false",
                    "eval.maps": ",".join(summaries),
                    "eval.randomized": str(rand.enabled).lower(),
                },
            )
            result = EvalResult(child.run_id, parent.run_id, summaries, all_eps)
            child_status = "FAILED"
            try:
                child.log_params({**params, "eval.baseline": b})
                title = f"{b} baseline, {episodes} {'randomised ' if rand.enabled else ''}episodes per map"
                log_eval_artifacts(child, summaries, all_eps, title, 0, result)
                child_status = "FINISHED"
            finally:
                child.finish(child_status)
            results[b] = result
        table = results_table({b: results[b].episodes for b in names}, [s.name for s in specs])
        parent.log_text(table.to_markdown(), "tables/results.md")
        parent.log_text(table.to_csv(), "tables/results.csv")
        status = "FINISHED"
    finally:
        parent.finish(status)
    return results
