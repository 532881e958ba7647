"""Finished cells of a long job, found again: a cell's training run is tagged with what it trained (its
config, less where it was logged) and its eval run with what it tested, so that a job stopped by the
clock (a session's end, a lost node) is re-run with the same command and trains and tests only what is
missing. ``csaot generalize`` uses it, and ``scripts/study.py`` tags its training runs with the same digest
(beside its own ``study.cell``), so that either job takes a run the other trained with the same config."""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import tempfile
from pathlib import Path
from typing import Any

from mlflow.exceptions import MlflowException

from csaot_dist.config import Config, ConfigError, config_from_dict
from csaot_dist.evaluate.tables import EpisodeResult, episodes_from_csv

log = logging.getLogger(__name__)

CELL_TAG = "generalize.cell"  # "{method}/{train map}/seed{seed}", for people reading the store
CONFIG_TAG = "generalize.config"  # digest of the cell's training config (config_digest)
EVAL_TAG = "generalize.eval"  # digest of what its eval run tested (eval_digest)


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def config_digest(cfg: Config) -> str:
    """What a cell trained: its whole config but ``tracking`` (where it is logged), the checkpoint dir and
    ``agents.action_point`` and ``agents.weights`` (evaluation settings), with the encoder's weights file by its content."""
    data = cfg.model_dump(mode="json")
    data.pop("tracking", None)
    runtime = data.setdefault("runtime", {})
    runtime.pop("checkpoint_dir", None)
    # No train_maps trains on env.map alone: the same run as train_maps [env.map], which a generalize cell sets.
    if not runtime.get("train_maps"):
        runtime["train_maps"] = [data["env"]["map"]]
    # How the trained tracker acts at evaluation is no part of its training: it goes into the eval digest.
    data.get("agents", {}).pop("action_point", None)
    data.get("agents", {}).pop("weights", None)
    # The encoder's weights by their content, not their absolute path (another checkout, another folder).
    encoder = data.get("agents", {}).get("encoder", {})
    if encoder.get("weights_path"):
        encoder["weights_path"] = _file_digest(encoder["weights_path"])
    return _digest(data)


@functools.lru_cache(maxsize=16)
def _file_digest_at(path: str, mtime_ns: int, size: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return "sha256:" + h.hexdigest()[:16]


def _file_digest(path: str) -> str:
    """A file's content digest, or its path where it is not here (then only the same path matches)."""
    p = Path(path).expanduser()
    if not p.is_file():
        return path
    st = p.stat()
    return _file_digest_at(str(p.resolve()), st.st_mtime_ns, st.st_size)


def eval_settings(settings: dict[str, Any], cfg: Config) -> dict[str, Any]:
    """What a cell's eval run tests beyond its episodes: the config's ``agents.action_point`` and
    ``agents.weights`` where they are not the defaults (so that evaluations made before the options existed
    keep their digest)."""
    a = cfg.agents
    return {
        **settings,
        **({"action_point": a.action_point} if a.action_point != "mean" else {}),
        **({"weights": a.weights} if a.weights != "current" else {}),
    }


def eval_digest(settings: dict[str, Any], maps: list[Any]) -> str:
    """What an eval run tested: the eval settings and the test maps' whole specs (a generated map by its
    content, not its name)."""
    return _digest({"eval": settings, "maps": [m.model_dump(mode="json") for m in maps]})


def finished_training(
    client: Any, digest: str, experiment: str | None = None, cfg: Config | None = None, *, prefer: str | None = None
) -> Any | None:
    """The newest FINISHED training run tagged with config ``digest`` that has its checkpoints (a cell is
    re-evaluated from them), in ``experiment``, or anywhere in the store when ``experiment`` is None; there,
    a run of experiment ``prefer`` comes before any other (a job's own cells before another study's).

    With ``cfg`` (whose digest is ``digest``), also a run tagged by an older revision of the config tree: a
    field added since (at its default, which keeps the old behaviour) changes every digest, so such a run's
    own ``config.yaml``, read by this revision, is digested again and taken when it matches."""
    if experiment is None:
        ids = _all_experiment_ids(client)
    else:
        exp = client.get_experiment_by_name(experiment)
        ids = [] if exp is None else [exp.experiment_id]
    if not ids:
        return None
    own = client.get_experiment_by_name(prefer) if prefer else None

    def preferred(runs: list[Any]) -> list[Any]:  # stable: newest first within each group
        return sorted(runs, key=lambda r: own is None or r.info.experiment_id != own.experiment_id)

    runs = client.search_runs(
        ids,
        f"tags.`{CONFIG_TAG}` = '{digest}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=50,
    )
    hit = next((r for r in preferred(runs) if _has_checkpoints(client, r)), None)
    if hit is not None or cfg is None:
        return hit
    older = client.search_runs(
        ids,
        f"tags.`{CONFIG_TAG}` != '{digest}' and attributes.status = 'FINISHED' "
        f"and params.`env.map` = '{cfg.env.map}' and params.`agents.method` = '{cfg.agents.method}' "
        f"and params.`runtime.seed` = '{cfg.runtime.seed}'",
        order_by=["attributes.start_time DESC"],
        max_results=50,
    )
    return next((r for r in preferred(older) if _digest_now(client, r) == digest and _has_checkpoints(client, r)), None)


STALE_AFTER_S = 900.0  # a live training run logs perf/env_steps every runtime.log_interval_s (2 s by default)


def retire_stale(client: Any, digest: str, log_interval_s: float = 2.0, *, now_ms: int | None = None) -> list[str]:
    """Mark KILLED the RUNNING training runs tagged with config ``digest`` that have logged nothing for
    ``max(STALE_AFTER_S, 20 x log_interval_s)``: a job stopped without warning (a session's end, a lost node, SIGKILL)
    leaves its cell RUNNING in the store for ever, where the MLflow UI shows it as training. Each gets the tag
    ``csaot.stale`` saying why; its end time is its last metric. A run that still logs is left alone, so two
    jobs that share a store do not retire each other's cells. Returns the ids marked."""
    import time

    now_ms = int(time.time() * 1000) if now_ms is None else now_ms
    idle_ms = 1000.0 * max(STALE_AFTER_S, 20.0 * log_interval_s)
    runs = client.search_runs(
        _all_experiment_ids(client), f"tags.`{CONFIG_TAG}` = '{digest}' and attributes.status = 'RUNNING'"
    )
    marked = []
    for run in runs:
        steps = client.get_metric_history(run.info.run_id, "perf/env_steps")
        last = max((m.timestamp for m in steps), default=run.info.start_time)
        if now_ms - last < idle_ms:
            continue
        minutes = (now_ms - last) / 60000.0
        client.set_tag(run.info.run_id, "csaot.stale", f"RUNNING with no metric for {minutes:.0f} min; marked KILLED")
        client.set_terminated(run.info.run_id, "KILLED", end_time=last)
        log.warning(
            "training run %s of this cell was left RUNNING by a stopped job (no metric for %.0f min): marked KILLED",
            run.info.run_id,
            minutes,
        )
        marked.append(run.info.run_id)
    return marked


def _all_experiment_ids(client: Any, page_size: int = 1000) -> list[str]:
    ids, token = [], None
    while True:  # MLflow returns at most 1,000 experiments a page
        page = client.search_experiments(max_results=page_size, page_token=token)
        ids += [e.experiment_id for e in page]
        token = page.token
        if not token:
            return ids


def _has_checkpoints(client: Any, run: Any) -> bool:
    # A run logged without checkpoint artifacts (tracking.log_checkpoints=false, outside the digest) cannot be
    # tested again: it does not count as the cell.
    return bool(client.list_artifacts(run.info.run_id, "checkpoints"))


def trained_with(client: Any, run: Any, digest: str) -> bool:
    """Whether ``run`` was trained with the config of ``digest``: its tag says so, or (a run of an older revision
    of the config tree) its own config.yaml, read by this revision, digests to it."""
    return run.data.tags.get(CONFIG_TAG) == digest or _digest_now(client, run) == digest


def _digest_now(client: Any, run: Any) -> str | None:
    """config_digest of a run's config.yaml as this revision reads it; None if it has none or no longer
    validates (a field since removed or renamed: not the same config)."""
    import yaml

    try:
        with tempfile.TemporaryDirectory() as tmp:
            text = Path(client.download_artifacts(run.info.run_id, "config.yaml", tmp)).read_text()
        return config_digest(config_from_dict(yaml.safe_load(text), f"run {run.info.run_id} config.yaml"))
    except (OSError, MlflowException, ConfigError) as e:
        log.info("run %s: not reusable as a cell (%s)", run.info.run_id, str(e).splitlines()[0] if str(e) else e)
        return None


def finished_eval(client: Any, train_run: Any, digest: str) -> tuple[str, list[EpisodeResult]] | None:
    """(run id, episodes) of a FINISHED eval run under ``train_run`` tagged with eval ``digest``, or None."""
    runs = client.search_runs(
        [train_run.info.experiment_id],
        f"tags.mlflow.parentRunId = '{train_run.info.run_id}' and tags.`{EVAL_TAG}` = '{digest}' "
        "and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    if not runs:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        text = Path(client.download_artifacts(runs[0].info.run_id, "eval/episodes.csv", tmp)).read_text()
    return runs[0].info.run_id, episodes_from_csv(text)
