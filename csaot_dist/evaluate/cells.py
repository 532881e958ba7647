"""Finished cells of a long job, found again: a cell's training run is tagged with what it trained (its
config, less where it was logged) and its eval run with what it tested, so that a job stopped by the
clock (a session's end, a lost node) is re-run with the same command and trains and tests only what is
missing. ``csaot generalize`` uses it, and ``scripts/study.py`` tags its training runs with the same digest
(beside its own ``study.cell``), so that either job takes a run the other trained with the same config."""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path
from typing import Any

from csaot_dist.config import Config
from csaot_dist.evaluate.tables import EpisodeResult, episodes_from_csv

CELL_TAG = "generalize.cell"  # "{method}/{train map}/seed{seed}", for people reading the store
CONFIG_TAG = "generalize.config"  # digest of the cell's training config (config_digest)
EVAL_TAG = "generalize.eval"  # digest of what its eval run tested (eval_digest)


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def config_digest(cfg: Config) -> str:
    """What a cell trained: its whole config but ``tracking`` (where it is logged) and the checkpoint dir."""
    data = cfg.model_dump(mode="json")
    data.pop("tracking", None)
    runtime = data.setdefault("runtime", {})
    runtime.pop("checkpoint_dir", None)
    # No train_maps trains on env.map alone: the same run as train_maps [env.map], which a generalize cell sets.
    if not runtime.get("train_maps"):
        runtime["train_maps"] = [data["env"]["map"]]
    return _digest(data)


def eval_digest(settings: dict[str, Any], maps: list[Any]) -> str:
    """What an eval run tested: the eval settings and the test maps' whole specs (a generated map by its
    content, not its name)."""
    return _digest({"eval": settings, "maps": [m.model_dump(mode="json") for m in maps]})


def finished_training(client: Any, digest: str, experiment: str | None = None) -> Any | None:
    """The newest FINISHED training run tagged with config ``digest`` that has its checkpoints (a cell is
    re-evaluated from them), in ``experiment``, or anywhere in the store when ``experiment`` is None."""
    if experiment is None:
        ids = [e.experiment_id for e in client.search_experiments()]
    else:
        exp = client.get_experiment_by_name(experiment)
        ids = [] if exp is None else [exp.experiment_id]
    if not ids:
        return None
    runs = client.search_runs(
        ids,
        f"tags.`{CONFIG_TAG}` = '{digest}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=20,
    )
    # A run logged without checkpoint artifacts (tracking.log_checkpoints=false, outside the digest) cannot be
    # tested again: it does not count as the cell.
    return next((r for r in runs if client.list_artifacts(r.info.run_id, "checkpoints")), None)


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
