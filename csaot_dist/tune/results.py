"""What a search returns: one summary per trial, the best one, the trials table, ``best.yaml``, and the
closing of the trials' MLflow runs that their processes left open."""

from __future__ import annotations

import logging
import math
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from csaot_dist.config import Config
from csaot_dist.tracking import Tracker
from csaot_dist.tune.config import TuneConfig, plain

log = logging.getLogger(__name__)
TIME_ATTR = "env_steps"  # ASHA's clock: env steps, so every method is stopped on the same budget


def yaml_scalar(value: Any) -> str:
    """A value as ``--set`` parses it back (YAML flow style: ``1.0e-05``, ``[64, 64]``, ``true``)."""
    return yaml.safe_dump(value, default_flow_style=True, width=10_000).strip().removesuffix("...").strip()


def overrides_list(values: dict[str, Any]) -> list[str]:
    return [f"{k}={yaml_scalar(v)}" for k, v in values.items()]


class TuneError(RuntimeError):
    """A search that produced nothing to choose from (every trial failed)."""


@dataclass
class TrialSummary:
    trial_id: str
    values: dict[str, Any]
    run_id: str | None
    env_steps: int  # reached (== max_env_steps when it ran to the end)
    metrics: dict[str, float]  # the last report
    history: list[tuple[int, float]]  # (env steps, metric) per report
    outcome: str  # completed | stopped (by ASHA) | error | no-report
    error: str | None = None

    def metric(self, name: str) -> float:
        v = self.metrics.get(name)
        return float(v) if v is not None else math.nan


@dataclass
class TuneResult:
    run_id: str  # the parent run
    metric: str
    trials: list[TrialSummary]
    best: TrialSummary
    best_overrides: list[str]  # key=value, ready for --set
    best_config: Config
    best_yaml: str
    storage: Path
    out: Path | None = None
    artifacts: list[str] = field(default_factory=list)

    def set_args(self) -> str:
        """The best overrides as a shell-ready ``--set`` list."""
        return " ".join(f"--set {shlex.quote(o)}" for o in self.best_overrides)


def _summaries(grid: Any, tc: TuneConfig) -> list[TrialSummary]:
    out = []
    for r in grid:
        metrics = {
            k: v
            for k, v in (r.metrics or {}).items()
            if k.startswith("val_") or k in (TIME_ATTR, "episodes", "run_id", "trial_id")
        }
        history: list[tuple[int, float]] = []
        df = r.metrics_dataframe
        if df is not None and tc.metric in df and TIME_ATTR in df:
            history = [(int(s), float(v)) for s, v in zip(df[TIME_ATTR], df[tc.metric])]
        steps = int(metrics.get(TIME_ATTR, 0))
        if r.error is not None:
            outcome = "error"
        elif not history:
            outcome = "no-report"
        elif steps >= tc.scheduler.max_env_steps:
            outcome = "completed"
        else:
            outcome = "stopped"
        trial_id = str(metrics.get("trial_id") or Path(r.path).name)
        out.append(
            TrialSummary(
                trial_id,
                {k: plain(r.config[k]) for k in tc.space},
                metrics.get("run_id"),
                steps,
                {k: float(v) for k, v in metrics.items() if k.startswith("val_")},
                history,
                outcome,
                None if r.error is None else f"{type(r.error).__name__}: {r.error}",
            )
        )
    return sorted(out, key=lambda t: t.trial_id)


def best_trial(trials: list[TrialSummary], metric: str) -> TrialSummary | None:
    """The highest last value among the trials that ran the whole budget (best.yaml is retrained for the
    whole budget, and ASHA compares trials at equal budgets); without any, the trial kept longest."""
    scored = [t for t in trials if t.history and math.isfinite(t.metric(metric))]
    completed = [t for t in scored if t.outcome == "completed"]
    if completed:  # env steps past the budget (the last sample's overshoot) must not rank them
        return max(completed, key=lambda t: t.metric(metric))
    return max(scored, key=lambda t: (t.env_steps, t.metric(metric))) if scored else None


def _close_trial_runs(tracker: Tracker, trials: list[TrialSummary], parent_run_id: str, experiment_id: str) -> None:
    """Tag each trial run with its outcome; a run whose process was ended mid clean-up (the scheduler
    stops a trial by ending its process) is closed here, so no trial run stays RUNNING."""
    client = tracker.client
    by_trial = {
        r.data.tags.get("tune.trial_id"): r
        for r in client.search_runs([experiment_id], f"tags.`tune.job` = '{parent_run_id}'")
    }
    for t in trials:
        run = by_trial.get(t.trial_id)
        if run is None:
            continue
        t.run_id = run.info.run_id
        client.set_tag(t.run_id, "tune.outcome", t.outcome)
        client.set_tag(t.run_id, "tune.env_steps_reached", str(t.env_steps))
        if run.info.status == "RUNNING":
            client.set_terminated(t.run_id, "FAILED" if t.outcome == "error" else "FINISHED")


def trials_table(trials: list[TrialSummary], tc: TuneConfig) -> tuple[list[str], list[list[str]]]:
    header = ["trial", *tc.space, "env steps", tc.metric, "outcome", "MLflow run"]
    rows = []
    for t in trials:
        rows.append(
            [
                t.trial_id,
                *(yaml_scalar(t.values[k]) for k in tc.space),
                str(t.env_steps),
                f"{t.metric(tc.metric):.3f}",
                t.outcome,
                t.run_id or "-",
            ]
        )
    return header, rows


def best_yaml_text(tc: TuneConfig, best: TrialSummary, cfg: Config, parent_run_id: str) -> str:
    head = [
        f"# csaot tune: the best trial ({best.trial_id}, {tc.metric} {best.metric(tc.metric):.3f} on VALIDATION "
        f"episodes at {best.env_steps} env steps) of tune run {parent_run_id}:",
        f"# the base config {tc.base_path} with " + " ".join([*tc.overrides, *overrides_list(best.values)]) + ".",
        "# Validation numbers choose a config and are never reported: train with this file, then report csaot eval.",
    ]
    return "\n".join(head) + "\n" + cfg.to_yaml()
