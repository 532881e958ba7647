"""Finished runs carried between MLflow stores: ``csaot runs export`` writes runs (tags, params, every
metric's history, artifacts, and the runs nested under them) to a folder; ``csaot runs import`` re-creates
them in another store.

Why: a long study lives in one store on one machine. Exported to a folder that travels (a commit, a copy, an
rsync to the cluster), its finished cells are found again by ``csaot generalize`` and ``scripts/study.py``
in the other store, because the tags they are found by (evaluate/cells.py: the config digest, the eval
digest, the parent link) travel with them. Plain files only (JSON, CSV and the artifacts as they are), no
pickle. Import is idempotent: each imported run is tagged with the id it had, and a run already imported
(or already in the store under its own id) is not imported twice.
"""

from __future__ import annotations

import csv
import fnmatch
import gzip
import io
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mlflow import MlflowClient
from mlflow.entities import Metric, Param
from mlflow.exceptions import MlflowException

from csaot_dist.tracking.mlflow_tracker import TrackingError, resolve_uri

FORMAT = 1
SOURCE_TAG = "csaot.archive.source"  # the run id a run had in the store it was exported from
LEFT_OUT_TAG = "csaot.archive.left_out"  # artifacts the export left out on purpose (comma-separated paths)
PARENT_TAG = "mlflow.parentRunId"
RUN_FILE = "run.json"
METRICS_FILE = "metrics.csv.gz"
ARTIFACTS_DIR = "artifacts"
# MLflow's log_batch limits (per call).
_BATCH_METRICS, _BATCH_PARAMS = 1000, 100


class ArchiveError(TrackingError):
    """A folder that is not an export of this format, or runs that cannot be found."""


@dataclass
class Moved:
    """What an export or import did: source run id → the id it has where it went (the same on export)."""

    runs: dict[str, str]
    skipped: list[str]  # runs left as they were: not finished (export) or already in the store (import)


def _runs_under(client: MlflowClient, run_ids: Iterable[str]) -> list[Any]:
    """The runs ``run_ids`` and every run nested under them, at any depth, parents first."""
    out: list[Any] = []
    frontier = list(run_ids)
    seen: set[str] = set()
    while frontier:
        rid = frontier.pop(0)
        if rid in seen:
            continue
        seen.add(rid)
        try:
            run = client.get_run(rid)
        except MlflowException:
            raise ArchiveError(f"unknown run id {rid!r}") from None
        out.append(run)
        children = client.search_runs([run.info.experiment_id], f"tags.`{PARENT_TAG}` = '{rid}'", max_results=50_000)
        frontier += [c.info.run_id for c in children]
    return out


def export_runs(
    uri: str | None,
    out: str | Path,
    *,
    experiments: Sequence[str] = (),
    run_ids: Sequence[str] = (),
    rewrite: Callable[[str, Path], None] | None = None,
    history: Sequence[str] = (),
    leave_out: Sequence[str] = (),
    progress: Callable[[str], None] | None = None,
) -> Moved:
    """Write the FINISHED runs of ``experiments`` (all of each) and ``run_ids`` (with the runs nested under
    them) to ``out/<run id>/``. A run still running, failed or killed is skipped and said so, and so are the runs
    nested under it; one already in ``out`` is written again (the newest state wins). ``rewrite(artifact path,
    local file)``, if given, may change each artifact's file in the export (the CLI's ``--slim`` slims checkpoints
    with it). ``history``, if given, is glob patterns of metric keys whose whole history is written; every other
    metric keeps its last value only (the run's table in the UI stays whole; the per-update ``learner/*`` curves
    are half the bytes). ``leave_out``, if given, is glob patterns of artifact paths not written at all
    (``checkpoints/*``: a cell kept for its curves and results only); the export names them, so the imported run
    says what it lacks."""
    client = MlflowClient(resolve_uri(uri))
    runs: list[Any] = []
    for name in experiments:
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise ArchiveError(f"no experiment {name!r} in {resolve_uri(uri)}")
        runs += client.search_runs([exp.experiment_id], max_results=50_000, order_by=["attributes.start_time ASC"])
    runs += _runs_under(client, run_ids)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    moved = Moved({}, [])
    by_id = {r.info.run_id: r for r in runs}
    # A run left out takes the runs nested under it along (a killed training run's evals would arrive orphaned,
    # and a study would read them as a finished cell's).
    left = {rid for rid, r in by_id.items() if r.info.status != "FINISHED"}
    while grown := {
        rid for rid, r in by_id.items() if rid not in left and r.data.tags.get("mlflow.parentRunId") in left
    }:
        left |= grown
    for run in by_id.values():
        rid = run.info.run_id
        if rid in left:
            moved.skipped.append(rid)
            continue
        _export_one(client, run, out, rewrite, tuple(history), tuple(leave_out))
        moved.runs[rid] = rid
        if progress:
            progress(f"exported {rid} ({run.info.run_name})")
    return moved


def _export_one(
    client: MlflowClient,
    run: Any,
    out: Path,
    rewrite: Callable[[str, Path], None] | None = None,
    history: tuple[str, ...] = (),
    leave_out: tuple[str, ...] = (),
) -> None:
    rid = run.info.run_id
    exp = client.get_experiment(run.info.experiment_id)
    meta = {
        "format": FORMAT,
        "run_id": rid,
        "experiment": exp.name,
        "run_name": run.info.run_name,
        "status": run.info.status,
        "start_time": run.info.start_time,
        "end_time": run.info.end_time,
        "tags": dict(run.data.tags),
        "params": dict(run.data.params),
    }
    if history:
        meta["history"] = list(history)  # said in the export: the other metrics were cut to their last value
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=f".{rid}."))
    try:
        (tmp / RUN_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True))
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(("key", "step", "timestamp", "value"))
        for key in sorted(run.data.metrics):
            points = client.get_metric_history(rid, key)
            if history and not any(fnmatch.fnmatchcase(key, pat) for pat in history):
                # The last value as MLflow reports it: the largest step, the latest timestamp at that step.
                points = [max(points, key=lambda m: (m.step, m.timestamp))] if points else []
            for m in points:
                w.writerow((key, m.step, m.timestamp, repr(float(m.value))))
        # mtime 0: the same history gives the same bytes (a re-export changes nothing in git).
        with gzip.GzipFile(tmp / METRICS_FILE, "wb", mtime=0) as gz:
            gz.write(buf.getvalue().encode())
        if client.list_artifacts(rid):
            (tmp / ARTIFACTS_DIR).mkdir()
            client.download_artifacts(rid, "", str(tmp / ARTIFACTS_DIR))
            left: list[str] = []
            for f in sorted(p for p in (tmp / ARTIFACTS_DIR).rglob("*") if p.is_file()):
                artifact = f.relative_to(tmp / ARTIFACTS_DIR).as_posix()
                if any(fnmatch.fnmatchcase(artifact, pat) for pat in leave_out):
                    f.unlink()
                    left.append(artifact)
                elif rewrite is not None:
                    rewrite(artifact, f)
            for d in sorted((p for p in (tmp / ARTIFACTS_DIR).rglob("*") if p.is_dir()), reverse=True):
                if not any(d.iterdir()):
                    d.rmdir()
            if left:  # said in the export, and kept as a tag on import: the run lacks these on purpose
                meta["left_out"] = left
                meta["tags"][LEFT_OUT_TAG] = ",".join(left)
                (tmp / RUN_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True))
        final = out / rid
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read(folder: Path) -> dict[str, Any]:
    path = folder / RUN_FILE
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ArchiveError(f"{path}: not an exported run ({e})") from None
    if meta.get("format") != FORMAT:
        raise ArchiveError(f"{path}: export format {meta.get('format')!r}, this version reads {FORMAT}")
    return meta


def import_runs(uri: str | None, src: str | Path, progress: Callable[[str], None] | None = None) -> Moved:
    """Re-create every run exported under ``src`` in the store at ``uri``: its experiment (by name, created if
    missing), tags, params, metric histories, artifacts, status and times; a nested run under its imported
    parent. Runs already there (by ``SOURCE_TAG``, or by their own id) are left alone."""
    src = Path(src)
    folders = sorted(p for p in src.iterdir() if p.is_dir() and not p.name.startswith(".")) if src.is_dir() else []
    if not folders:
        raise ArchiveError(f"{src}: no exported runs (expected folders with {RUN_FILE})")
    metas = {m["run_id"]: (m, f) for f in folders for m in [_read(f)]}
    client = MlflowClient(resolve_uri(uri))
    moved = Moved({}, [])

    # Parents before children: a run's depth is the length of its chain of exported parents.
    def depth(rid: str) -> int:
        d, parent = 0, metas[rid][0]["tags"].get(PARENT_TAG)
        while parent in metas and d <= len(metas):
            d, parent = d + 1, metas[parent][0]["tags"].get(PARENT_TAG)
        return d

    for rid in sorted(metas, key=lambda r: (depth(r), metas[r][0]["start_time"] or 0)):
        meta, folder = metas[rid]
        existing = _already_here(client, meta)
        if existing is not None:
            moved.runs[rid] = existing
            moved.skipped.append(rid)
            continue
        moved.runs[rid] = _import_one(client, meta, folder, moved.runs)
        if progress:
            progress(f"imported {rid} ({meta['run_name']}) as {moved.runs[rid]}")
    return moved


def _already_here(client: MlflowClient, meta: dict[str, Any]) -> str | None:
    try:
        client.get_run(meta["run_id"])
        return str(meta["run_id"])  # the store it came from
    except MlflowException:
        pass
    exp = client.get_experiment_by_name(meta["experiment"])
    if exp is None:
        return None
    hits = client.search_runs([exp.experiment_id], f"tags.`{SOURCE_TAG}` = '{meta['run_id']}'", max_results=1)
    return hits[0].info.run_id if hits else None


def _import_one(client: MlflowClient, meta: dict[str, Any], folder: Path, ids: dict[str, str]) -> str:
    exp = client.get_experiment_by_name(meta["experiment"])
    exp_id = exp.experiment_id if exp is not None else client.create_experiment(meta["experiment"])
    tags = {k: v for k, v in meta["tags"].items() if k not in (PARENT_TAG, "mlflow.runName")}
    tags[SOURCE_TAG] = meta["run_id"]
    parent = meta["tags"].get(PARENT_TAG)
    if parent is not None:
        tags[PARENT_TAG] = ids.get(parent, parent)  # an unexported parent keeps its id: a dangling link, as before
    run = client.create_run(exp_id, start_time=meta["start_time"], tags=tags, run_name=meta["run_name"])
    new = run.info.run_id
    try:
        params = [Param(k, v) for k, v in meta["params"].items()]
        for i in range(0, len(params), _BATCH_PARAMS):
            client.log_batch(new, params=params[i : i + _BATCH_PARAMS])
        with gzip.open(folder / METRICS_FILE, "rt") as f:
            rows = list(csv.DictReader(f))
        metrics = [Metric(r["key"], float(r["value"]), int(r["timestamp"]), int(r["step"])) for r in rows]
        for i in range(0, len(metrics), _BATCH_METRICS):
            client.log_batch(new, metrics=metrics[i : i + _BATCH_METRICS])
        if (folder / ARTIFACTS_DIR).is_dir():
            client.log_artifacts(new, str(folder / ARTIFACTS_DIR))
        client.set_terminated(new, meta["status"], end_time=meta["end_time"])
    except BaseException:
        client.delete_run(new)  # half a run must not count as a finished cell
        raise
    return new


__all__ = ["ArchiveError", "Moved", "SOURCE_TAG", "export_runs", "import_runs"]
