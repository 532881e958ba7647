"""``csaot tune``: a Ray Tune search (ASHA) over a training config's hyperparameters, on validation episodes.

Each trial trains the base config with its sampled values in serial mode (one process, one Ray Tune
trial) for at most ``scheduler.max_env_steps`` env steps; every ``report_every_steps`` env steps the
driver's hook (``runtime.driver.train(hook=...)``) plays the current weights on the validation maps with
validation seeds (``tune.validation``: a seed space no training reset and no test episode uses), logs
``tune/val_el`` & co. in the trial's MLflow run and reports them to Tune, whose ASHA scheduler stops the
trials behind. The final report is made after the trial's run has closed, so the scheduler's stop at
the budget never cuts a run's own clean-up short. A trial the scheduler stops earlier ends with its
process: its run holds everything up to the stop (flushed at every report), and the job closes it
(``tune.outcome=stopped``).

MLflow: one parent run (``csaot.kind=tune``) with the tune config, the trials table, ``best.yaml`` and
the best ``--set`` list; one nested training run per trial (``csaot.kind=tune-trial``, tag
``mlflow.parentRunId``). Every one of them carries ``tune.split=validation``: their numbers choose a
config and are never reported; reported numbers come from ``csaot eval`` (test seeds, all maps) of a
run trained with ``best.yaml``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import yaml

from csaot_dist.config import Config, ConfigError, flatten
from csaot_dist.evaluate.tables import csv_text, markdown_table
from csaot_dist.tracking import Tracker, resolve_uri
from csaot_dist.tune.config import Choice, LogUniform, RandInt, TuneConfig, Uniform, plain, with_values
from csaot_dist.tune.results import (  # noqa: F401  (re-exported: what a search returns, and its report)
    TIME_ATTR,
    TrialSummary,
    TuneError,
    TuneResult,
    _close_trial_runs,
    _summaries,
    best_trial,
    best_yaml_text,
    overrides_list,
    trials_table,
    yaml_scalar,
)
from csaot_dist.tune.validation import VAL_SALT

log = logging.getLogger(__name__)


# -------------------------------------------------------------------------------------- helpers
def absolute_uri(uri: str) -> str:
    """A local store made absolute: trials run in other processes, each started in its own folder."""
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return f"sqlite:///{Path(uri[len('sqlite:///') :]).expanduser().resolve()}"
    if "://" not in uri and not uri.startswith("file:"):  # a plain path: MLflow's file store
        return str(Path(uri).expanduser().resolve())
    return uri


def ray_space(tc: TuneConfig) -> dict[str, Any]:
    """The search space as Ray Tune sample objects, keyed by the dotted config keys."""
    from ray import tune

    out: dict[str, Any] = {}
    for key, d in tc.space.items():
        if isinstance(d, LogUniform):
            out[key] = tune.loguniform(d.low, d.high)
        elif isinstance(d, Uniform):
            out[key] = tune.uniform(d.low, d.high)
        elif isinstance(d, Choice):
            out[key] = tune.choice(d.values)
        elif isinstance(d, RandInt):
            out[key] = tune.randint(d.low, d.high + 1)  # tune.randint's upper bound is exclusive
        else:  # a new kind in config.py without its mapping here
            raise ConfigError(f"space.{key}: distribution {d.kind!r} has no Ray Tune mapping")
    return out


def trial_config(job: dict[str, Any], values: dict[str, Any], name: str) -> Config:
    """A trial's training config: the base, its values, one process, the job's budget and store."""
    data = with_values(job["base"], values, f"tune trial {name}").model_dump(mode="json")
    data["runtime"].update(
        mode="serial", budget={"env_steps": job["max_env_steps"]}, checkpoint_dir=job["checkpoint_dir"]
    )
    # No checkpoint artifacts: a trial's weights are not a result (retrain with best.yaml), and a
    # trial that the scheduler stops has little time left for uploads.
    data["tracking"].update(uri=job["uri"], experiment=job["experiment"], run_name=name, log_checkpoints=False)
    return with_values(data, {}, f"tune trial {name}")


# ---------------------------------------------------------------------------------- one trial
def tune_trial(values: dict[str, Any], job: dict[str, Any]) -> None:
    """The body of one Ray Tune trial (runs in its own actor process)."""
    from ray import tune

    from csaot_dist.config import EpisodeRandomization
    from csaot_dist.env.maps import MapSpec
    from csaot_dist.runtime.driver import StopTraining, TrainPoint, train
    from csaot_dist.tune.validation import Validator

    # Tune starts a trial in its own folder; the base config's relative paths (maps) mean the caller's
    # (on another node of a cluster that folder may not exist: paths there must be absolute anyway).
    if Path(job["cwd"]).is_dir():
        os.chdir(job["cwd"])
    logging.getLogger("csaot_dist").setLevel(logging.WARNING)  # trials' INFO lines would flood the terminal
    values = {k: plain(v) for k, v in values.items()}
    trial_id = tune.get_context().get_trial_id()
    cfg = trial_config(job, values, f"trial-{trial_id}")
    val = job["validation"]
    validator = Validator(
        cfg,
        [MapSpec.model_validate(s) for s in val["maps"]],
        val["episodes"],
        val["seed"],
        EpisodeRandomization.model_validate(val["randomize"]),
    )
    final: dict[str, Any] = {}

    def hook(point: TrainPoint) -> None:
        metrics = validator.run(point.weights).metrics()
        for k, v in metrics.items():
            point.tracker.log_metric(f"tune/{k}", v, point.env_steps)
        point.tracker.flush()  # in the store before Tune hears of it (a stopped trial ends right after)
        report = {**metrics, TIME_ATTR: point.env_steps, "episodes": point.episodes, "run_id": point.tracker.run_id}
        if point.final:
            final.update(report)
            return
        try:
            tune.report(report)
        except SystemExit:  # how Tune ends a trial's thread once its scheduler stops it
            raise StopTraining from None

    tags = {
        "csaot.kind": "tune-trial",
        "tune.split": "validation",
        "tune.job": job["parent_run_id"],
        "tune.trial_id": trial_id,
        "tune.overrides": " ".join(overrides_list(values)),
    }
    try:
        train(
            cfg,
            show_progress=False,
            parent_run_id=job["parent_run_id"],
            tags=tags,
            hook=hook,
            hook_every_steps=job["report_every_steps"],
        )
    finally:
        validator.close()
    if final:
        tune.report(final)


# ---------------------------------------------------------------------------------------- job
def run_tune(
    tc: TuneConfig, *, address: str | None = None, out: str | Path | None = None, show_progress: bool = True
) -> TuneResult:
    """Run the search (see the module doc); returns the trials, the best one and its config."""
    import ray
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search.basic_variant import BasicVariantGenerator
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from csaot_dist.evaluate.episodes import EvalError
    from csaot_dist.evaluate.evaluate import init_ray, resolve_maps
    from csaot_dist.tune.progress import TrialProgress

    # Everything that can fail on input fails before Ray starts.
    base = tc.base_config()
    tc.check_space(base)
    try:
        val_specs = resolve_maps(tc.validation.maps or [base.env.map])
    except EvalError as e:
        raise ConfigError(f"validation.maps: {e}") from None
    uri = absolute_uri(resolve_uri(tc.tracking.uri or base.tracking.uri))
    storage = Path(tc.storage_path or "tune_results").expanduser().resolve()
    out_path = Path(out) if out is not None else None

    parent = Tracker(
        uri,
        tc.tracking.experiment,
        run_name=tc.tracking.run_name or f"tune-{tc.base_path.stem}",
        tags={
            "csaot.kind": "tune",
            "tune.split": "validation",
            "method": base.agents.method,
            "paper_faithful": str(base.agents.paper_faithful).lower(),
            "train_map": ",".join(base.runtime.train_maps or [base.env.map]),
            "tune.val_maps": ",".join(s.name for s in val_specs),
        },
    )
    name = f"tune-{parent.run_id[:8]}"
    status = "FAILED"
    started_ray = False
    try:
        parent.log_params(
            {
                **flatten(tc.model_dump(mode="json")),
                "tune.base_config": str(tc.base_path),
                "tune.budget_env_steps": tc.budget_env_steps,
                "tune.scheduler": tc.scheduler.kind,
                "tune.val_maps": ",".join(s.name for s in val_specs),
                "tune.val_seed_space": f"validation_seed salt {VAL_SALT:#x}",
            }
        )
        parent.log_text(yaml.safe_dump(tc.model_dump(mode="json"), sort_keys=False), "tune.yaml")
        parent.log_text(base.to_yaml(), "base_config.yaml")

        job = {
            "base": base.model_dump(mode="json"),
            "uri": uri,
            "experiment": tc.tracking.experiment,
            "parent_run_id": parent.run_id,
            "cwd": str(Path.cwd()),
            "max_env_steps": tc.scheduler.max_env_steps,
            "report_every_steps": tc.report_every_steps,
            "checkpoint_dir": str(storage / name / "checkpoints"),
            "validation": {
                "maps": [s.model_dump(mode="json") for s in val_specs],
                "episodes": tc.validation.episodes,
                "seed": tc.validation.seed,
                "randomize": tc.validation.randomize.model_dump(mode="json"),
            },
        }
        trainable = tune.with_resources(tune.with_parameters(tune_trial, job=job), {"cpu": tc.cpus_per_trial})
        scheduler = ASHAScheduler(
            time_attr=TIME_ATTR,
            max_t=tc.scheduler.max_env_steps,
            grace_period=tc.scheduler.grace_period_steps,
            reduction_factor=tc.scheduler.reduction_factor,
        )
        search = BasicVariantGenerator(max_concurrent=tc.max_concurrent_trials or 0, random_state=tc.seed)

        started_ray = init_ray(address, num_cpus=tc.num_cpus or os.cpu_count() or 1)
        with Progress(
            TextColumn("[bold]tune[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("trials"),
            TimeElapsedColumn(),
            TextColumn("{task.fields[info]}"),
            disable=not show_progress,
        ) as bar:
            task = bar.add_task("tune", total=tc.num_samples, info="starting")
            tuner = tune.Tuner(
                trainable,
                param_space=ray_space(tc),
                tune_config=tune.TuneConfig(
                    metric=tc.metric,
                    mode="max",
                    scheduler=scheduler,
                    search_alg=search,
                    num_samples=tc.num_samples,
                    trial_dirname_creator=lambda trial: trial.trial_id,
                ),
                run_config=tune.RunConfig(
                    name=name, storage_path=str(storage), verbose=0, callbacks=[TrialProgress(bar, task, tc.metric)]
                ),
            )
            grid = tuner.fit()

        trials = _summaries(grid, tc)
        experiment_id = parent.client.get_run(parent.run_id).info.experiment_id
        _close_trial_runs(parent, trials, parent.run_id, experiment_id)
        header, rows = trials_table(trials, tc)
        parent.log_text(csv_text(header, rows), "tune/trials.csv")
        parent.log_text(markdown_table(header, rows), "tune/trials.md")
        counts = {o: sum(t.outcome == o for t in trials) for o in ("completed", "stopped", "error", "no-report")}
        parent.log_metrics({f"tune/trials_{o.replace('-', '_')}": n for o, n in counts.items()}, step=0)
        parent.log_metrics({"tune/env_steps_trained": sum(t.env_steps for t in trials)}, step=0)

        best = best_trial(trials, tc.metric)
        if best is None:
            first = next((t.error for t in trials if t.error), "no trial reported a validation result")
            raise TuneError(
                f"no trial of tune run {parent.run_id} reported a validation result; the first error: "
                f"{first} (Ray Tune's logs: {storage / name})"
            )
        best_overrides = [*tc.overrides, *overrides_list(best.values)]  # on top of the base config file
        best_cfg = with_values(base.model_dump(mode="json"), best.values, "best trial")
        text = best_yaml_text(tc, best, best_cfg, parent.run_id)
        result = TuneResult(parent.run_id, tc.metric, trials, best, best_overrides, best_cfg, text, storage / name)
        parent.log_metrics({f"tune/best_{tc.metric}": best.metric(tc.metric)}, step=best.env_steps)
        parent.set_tags(
            {
                "tune.best_trial": best.trial_id,
                "tune.best_run_id": best.run_id or "",
                "tune.best_overrides": " ".join(best_overrides),
            }
        )
        parent.log_text(text, "best.yaml")
        parent.log_text(result.set_args() + "\n", "best_overrides.txt")
        result.artifacts += [
            "tune.yaml",
            "base_config.yaml",
            "tune/trials.csv",
            "tune/trials.md",
            "best.yaml",
            "best_overrides.txt",
        ]
        if out_path is not None:
            out_path.parent.mkdir(parents=True, exist_ok=True)
            out_path.write_text(text)
            result.out = out_path
        status = "FINISHED"
        return result
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        parent.finish(status)
        if started_ray:
            ray.shutdown()
