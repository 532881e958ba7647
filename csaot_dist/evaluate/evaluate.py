"""``csaot eval``: deterministic-policy episodes of a trained run on a set of maps, logged to MLflow.

One Ray task per map (a streaming generator that yields each finished episode, so the driver's
progress bar moves per episode). Tasks get the config, the weights as numpy arrays and the map spec
itself — never a local path — so they run on any node of a cluster. Results go to a NESTED MLflow
run under the training run (tag ``mlflow.parentRunId``): ``eval/{map}/...`` metrics, the summary
table (CSV + Markdown), the per-episode CSV and a figure; the driver process is the only writer.

Reproducible: episode ``i`` of every map resets its env with a seed derived from (seed, i) in the
evaluation seed space (``episode_seed``: never a training seed), and the policy acts
deterministically (each Beta's mean, no ε), so the same seed gives the same numbers.

Test episodes vary: by default the env runs with ``EpisodeRandomization.evaluation()`` (target speed
±20 %, tracker start ±2 m along and ±0.5 m across its heading, dynamic obstacles at random phases),
drawn from each episode's seed, so a policy cannot pass by replaying one memorised trajectory;
``randomize=False`` (``--no-randomize``) evaluates the maps exactly as written. ``blind=True`` is the
blind control (``baselines.BlindPolicy``: all-zero frames), a separate nested run tagged
``blind=true``. ``evaluate_baselines`` logs the zero-action, random and scripted-driver (follow-target, route-follower, corner-follower) rows
(``baselines.py``) on the same maps and seeds.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from csaot_dist.config import Config, ConfigError, EpisodeRandomization, RouteStart, config_from_dict
from csaot_dist.env.maps import PAPER_MAPS, MapSpec, load_map
from csaot_dist.evaluate.episodes import (  # noqa: F401  (re-exported: the evaluation API)
    EVAL_SALT,
    EVAL_SEED_BASE,
    SPLITS,
    TASK_CPUS,
    VAL_SALT,
    EvalError,
    StepView,
    Weights,
    build_eval_policy,
    episode_seed,
    map_episodes,
    run_episode,
)
from csaot_dist.evaluate.tables import EpisodeResult, MapSummary, episodes_csv, summarize, summary_csv, summary_markdown
from csaot_dist.evaluate.trained import get_training_run, load_weights, mlflow_client  # noqa: F401  (re-exported)
from csaot_dist.tracking import Tracker


def resolve_maps(maps: Sequence[str | MapSpec] | None) -> list[MapSpec]:
    """Map specs for names or paths (default: the four paper maps); names must be unique."""
    from csaot_dist.env.maps import MapError

    specs = []
    for m in maps or PAPER_MAPS:
        try:
            specs.append(load_map(m))
        except MapError as e:
            raise EvalError(str(e)) from None
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise EvalError(f"maps with the same name {', '.join(dup)}: rename one (metrics are keyed by map name)")
    return specs


# -------------------------------------------------------------------------------------- episodes
def init_ray(address: str | None, num_cpus: int) -> bool:
    """Join ``address`` (or ``RAY_ADDRESS``, set by ``ray job submit``) or start a local Ray with
    ``num_cpus``, unless Ray is already up. Returns whether this call started it (then shut it down)."""
    import ray

    if ray.is_initialized():
        return False
    if address or os.environ.get("RAY_ADDRESS"):
        ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
    else:
        # "local": a fresh instance even while a `ray start` cluster runs on this machine (address=None
        # would join that one, and Ray forbids num_cpus when joining).
        ray.init(address="local", num_cpus=max(1, num_cpus), include_dashboard=False, logging_level=logging.WARNING)
    return True


def run_map_tasks(
    cfg: Config,
    weights: Weights,
    specs: Sequence[MapSpec],
    episodes: int,
    seed: int,
    *,
    show_progress: bool = True,
    task_cpus: float = TASK_CPUS,
    blind: bool = False,
    split: str = "test",
) -> dict[str, list[EpisodeResult]]:
    """Episodes of every map, one Ray task per map (Ray must be initialised); ``split``: the test episodes or
    the validation ones (``episodes.SPLITS``)."""
    import ray
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    task = ray.remote(num_cpus=task_cpus, max_retries=0)(map_episodes)
    cfg_ref = ray.put(cfg.model_dump(mode="json"))
    weights_ref = ray.put({r: {k: v.detach().cpu().numpy() for k, v in t.items()} for r, t in weights.items()})
    seeds = [SPLITS[split](seed, i) for i in range(episodes)]
    gens = {task.remote(cfg_ref, weights_ref, s.model_dump(mode="json"), seeds, blind): s.name for s in specs}
    results: dict[str, list[EpisodeResult]] = {s.name: [] for s in specs}
    label = "eval blind" if blind else "eval"
    with Progress(
        TextColumn(label + " {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        disable=not show_progress,
    ) as bar:
        bars = {name: bar.add_task(name, total=episodes) for name in results}
        pending = list(gens)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for gen in ready:
                name = gens[gen]
                try:
                    ref = next(cast("Iterator[Any]", gen))  # a generator task's ray.ObjectRefGenerator
                except StopIteration:
                    continue
                results[name].append(ray.get(ref))  # a failed task raises here, with its traceback
                bar.advance(bars[name])
                pending.append(gen)
    return results


# ------------------------------------------------------------------------------------------- job
@dataclass
class EvalResult:
    run_id: str  # the nested eval run
    parent_run_id: str
    summaries: dict[str, MapSummary]
    episodes: list[EpisodeResult]
    recording: Path | None = None
    artifacts: list[str] = field(default_factory=list)


def eval_randomization(randomize: bool | EpisodeRandomization) -> EpisodeRandomization:
    """True: the test setting (``EpisodeRandomization.evaluation()``); False: the maps as written."""
    if isinstance(randomize, EpisodeRandomization):
        return randomize
    return EpisodeRandomization.evaluation() if randomize else EpisodeRandomization()


def with_randomization(cfg: Config, randomize: bool | EpisodeRandomization) -> Config:
    """``cfg`` set up for test episodes: the given randomisation, and every episode from the map's start
    (a training config's ``env.route_start`` curriculum never reaches a test)."""
    data = cfg.model_dump(mode="json")
    data["env"]["randomize"] = eval_randomization(randomize).model_dump(mode="json")
    data["env"]["route_start"] = RouteStart().model_dump(mode="json")
    return config_from_dict(data, "eval config")


def eval_params(
    episodes: int, seed: int, randomize: EpisodeRandomization, blind: bool, split: str = "test"
) -> dict[str, Any]:
    space = f"episode_seed salt {EVAL_SALT:#x}" if split == "test" else f"validation_seed salt {VAL_SALT:#x}"
    return {
        "eval.episodes": episodes,
        "eval.seed": seed,
        "eval.seed_space": space,
        "eval.blind": blind,
        **{f"eval.randomize.{k}": v for k, v in randomize.model_dump().items()},
    }


def log_eval_artifacts(
    tracker: Tracker,
    summaries: dict[str, MapSummary],
    episodes: list[EpisodeResult],
    title: str,
    step: int,
    result: EvalResult,
) -> None:
    """Metrics ``eval/{map}/...``, the summary table (CSV + Markdown), per-episode CSV and the figure."""
    from csaot_dist.evaluate.plots import eval_bars
    from csaot_dist.tracking.figures import plt

    for s in summaries.values():
        tracker.log_metrics(s.metrics("eval"), step=step)
    tracker.flush()
    for text, name in (
        (summary_csv(list(summaries.values())), "eval/summary.csv"),
        (summary_markdown(list(summaries.values()), title), "eval/summary.md"),
        (episodes_csv(episodes), "eval/episodes.csv"),
    ):
        tracker.log_text(text, name)
        result.artifacts.append(name)
    fig = eval_bars(list(summaries.values()), title)
    tracker.log_figure(fig, "figures/eval.png")
    plt.close(fig)
    result.artifacts.append("figures/eval.png")


def evaluate_run(
    run_id: str,
    *,
    maps: Sequence[str | MapSpec] | None = None,
    episodes: int = 20,
    seed: int = 0,
    checkpoint: str | Path | dict[str, str] | None = None,
    uri: str | None = None,
    record: str | Path | None = None,
    address: str | None = None,
    show_progress: bool = True,
    tags: dict[str, str] | None = None,
    randomize: bool | EpisodeRandomization = True,
    blind: bool = False,
    trained: tuple[Config, Weights] | None = None,
    action_point: str | None = None,
    weights: str | None = None,
    split: str = "test",
) -> EvalResult:
    """Evaluate training run ``run_id`` and log a nested eval run under it (see the module doc).

    ``randomize``: True, the test setting; False, the maps as written; or an ``EpisodeRandomization``.
    ``blind``: the blind control (all-zero frames), tagged ``blind=true``. ``trained``: the config and
    weights to evaluate instead of the run's own (a registered model of the run, ``csaot eval --model``).
    ``action_point``, ``weights``: ``agents.action_point`` and ``agents.weights`` (the current weights or their
    Polyak average) for these episodes (None: the run's own). ``split``: ``test``,
    or ``validation`` (``csaot tune``'s seed space: episodes no reported number comes from, to choose a
    setting on; the run is tagged ``eval.split=validation`` and named ``val-...``)."""
    if split not in SPLITS:
        raise EvalError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    import ray

    from csaot_dist.tracking import load_run_config

    if episodes < 1:
        raise EvalError(f"--episodes must be >= 1, got {episodes}")
    parent = get_training_run(uri, run_id)
    try:
        cfg = trained[0] if trained is not None else load_run_config(uri, run_id)
    except ConfigError as e:
        raise EvalError(f"run {run_id}: {e}") from None
    rand = eval_randomization(randomize)
    cfg = with_randomization(cfg, rand)
    settings = {k: v for k, v in (("action_point", action_point), ("weights", weights)) if v is not None}
    if settings:  # validated as the config's own fields (a clear error naming the key)
        data = cfg.model_dump(mode="json")
        data["agents"].update(settings)
        try:
            cfg = config_from_dict(data, "eval config")
        except ConfigError as e:
            raise EvalError(str(e)) from None
    specs = resolve_maps(maps)
    if record is not None:
        from csaot_dist.evaluate.record import check_writer

        check_writer(record)
    tensors = trained[1] if trained is not None else load_weights(cfg, run_id, uri, checkpoint)

    started_ray = init_ray(address, num_cpus=min(os.cpu_count() or 1, len(specs)))
    try:
        per_map = run_map_tasks(
            cfg, tensors, specs, episodes, seed, show_progress=show_progress, blind=blind, split=split
        )
    finally:
        if started_ray:
            ray.shutdown()

    summaries = {s.name: summarize(s.name, per_map[s.name]) for s in specs}
    all_eps = [e for s in specs for e in per_map[s.name]]
    client = mlflow_client(uri)
    experiment = client.get_experiment(parent.info.experiment_id).name
    method = parent.data.tags.get("method", cfg.agents.method)
    prefix = "eval" if split == "test" else "val"
    name = f"{prefix}-{'blind-' if blind else ''}{parent.info.run_name or run_id[:8]}"
    tracker = Tracker(
        uri,
        experiment,
        run_name=name,
        parent_run_id=run_id,
        tags={
            "csaot.kind": "eval",
            "method": method,
            "train_map": parent.data.tags.get("train_map", ""),
            "paper_faithful": parent.data.tags.get("paper_faithful", ""),
            "eval.maps": ",".join(summaries),
            "blind": str(blind).lower(),
            "eval.randomized": str(rand.enabled).lower(),
            "eval.split": split,
            **(tags or {}),
        },
    )
    result = EvalResult(tracker.run_id, run_id, summaries, all_eps)
    status = "FAILED"
    try:
        tracker.log_params(
            {
                "eval.maps": ",".join(summaries),
                **eval_params(episodes, seed, rand, blind, split),
                "eval.checkpoint": "mlflow artifacts" if checkpoint is None else str(checkpoint),
                "eval.training_run": run_id,
                "eval.action_point": cfg.agents.action_point,
                "eval.weights": cfg.agents.weights,
            }
        )
        step = int(parent.data.metrics.get("perf/env_steps", 0))
        title = (
            f"{method}{' (blind)' if blind else ''} ({parent.data.tags.get('train_map', '?')}) evaluated, "
            f"{episodes} {'randomised ' if rand.enabled else ''}episodes per map"
        )
        log_eval_artifacts(tracker, summaries, all_eps, title, step, result)
        if record is not None:
            from csaot_dist.evaluate.baselines import BlindPolicy
            from csaot_dist.evaluate.record import record_episode

            policy = build_eval_policy(cfg, tensors)
            info = record_episode(
                BlindPolicy(policy) if blind else policy, cfg, specs[0], SPLITS[split](seed, 0), record
            )
            tracker.log_artifact(info.path, "recordings")
            result.recording = info.path
            result.artifacts.append(f"recordings/{info.path.name}")
        status = "FINISHED"
    finally:
        tracker.finish(status)
    return result
