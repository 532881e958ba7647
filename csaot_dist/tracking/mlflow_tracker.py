"""MLflow writer used only by the driver (SQLite dislikes many writers).

Metrics are batched and sent every flush. If the tracking store becomes unreachable mid-run, the
batch is kept in memory (bounded) and appended to a local JSONL fallback file next to the working
directory, the user is warned once, and later flushes retry; training never stops for MLflow.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mlflow import MlflowClient
from mlflow.entities import Metric, Param, RunTag
from mlflow.exceptions import MlflowException

from csaot_dist.config import Config, ConfigError, config_from_dict

if TYPE_CHECKING:
    from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

log = logging.getLogger(__name__)

DEFAULT_URI = "sqlite:///mlflow.db"  # MLflow's own default store in the working directory
MAX_PARAM_LEN = 6000
MAX_BUFFER = 200_000  # metrics kept in memory while the store is down


class TrackingError(RuntimeError):
    """The tracking store cannot be used at start (bad URI, unreachable server)."""


# An unreachable server should cost seconds, not MLflow's default minutes of retries with backoff.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "1")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


def resolve_uri(uri: str | None) -> str:
    return uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_URI


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).resolve().parent
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


class Tracker:
    """One MLflow run: params, tags, buffered metrics, artifacts."""

    def __init__(
        self,
        uri: str | None,
        experiment: str,
        *,
        run_id: str | None = None,
        run_name: str | None = None,
        tags: dict[str, str] | None = None,
        parent_run_id: str | None = None,
        fallback_dir: str | Path = ".",
    ) -> None:
        self.uri = resolve_uri(uri)
        self.client = MlflowClient(tracking_uri=self.uri)
        try:
            if run_id is None:
                exp = self.client.get_experiment_by_name(experiment)
                exp_id = exp.experiment_id if exp else self.client.create_experiment(experiment)
                all_tags = dict(tags or {})
                if parent_run_id:
                    all_tags["mlflow.parentRunId"] = parent_run_id
                if run_name:
                    all_tags["mlflow.runName"] = run_name
                self.run_id = self.client.create_run(exp_id, tags=all_tags, run_name=run_name).info.run_id
            else:
                run = self.client.get_run(run_id)  # raises for an unknown id
                self.run_id = run.info.run_id
                self.client.update_run(self.run_id, status="RUNNING")
        except MlflowException as e:
            raise TrackingError(f"MLflow tracking store {self.uri!r} cannot be used: {e.message}") from None
        except Exception as e:  # connection errors surface as requests/sqlalchemy/OS errors
            raise TrackingError(f"MLflow tracking store {self.uri!r} is unreachable: {e}") from None
        self._pending: list[Metric] = []
        self._retry: list[Metric] = []  # failed to send, already in the fallback file
        self._bad_keys: set[str] = set()
        self._last_ts: dict[str, int] = {}
        self._warned = False
        self.fallback_path = Path(fallback_dir) / f"mlflow-fallback-{self.run_id}.jsonl"
        self._sysmon: SystemMetricsMonitor | None = None

    # ----------------------------------------------------------------------------- run metadata
    def log_params(self, params: dict[str, Any]) -> None:
        existing = self.client.get_run(self.run_id).data.params
        batch = [Param(k, str(v)[:MAX_PARAM_LEN]) for k, v in params.items() if k not in existing]
        for i in range(0, len(batch), 100):  # MLflow caps params per batch at 100
            self.client.log_batch(self.run_id, params=batch[i : i + 100])

    def set_tags(self, tags: dict[str, str]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def start_system_metrics(self, interval_s: float = 10.0) -> None:
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        self._sysmon = SystemMetricsMonitor(
            self.run_id, sampling_interval=interval_s, tracking_uri=self.uri, resume_logging=True
        )
        self._sysmon.start()

    # ---------------------------------------------------------------------------------- metrics
    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        for k, v in metrics.items():
            self.log_metric(k, v, step)

    def log_metric(self, key: str, value: float, step: int) -> None:
        # MLflow's store keys a point by (key, timestamp, step, value): two equal episode lengths logged
        # in the same millisecond at the same step would merge into one. Per-key timestamps that always
        # advance keep every point.
        ts = max(int(time.time() * 1000), self._last_ts.get(key, 0) + 1)
        self._last_ts[key] = ts
        self._pending.append(Metric(key, float(value), ts, int(step)))

    def last_metric(self, key: str) -> float | None:
        hist = self.client.get_metric_history(self.run_id, key)
        return max(hist, key=lambda m: m.step).value if hist else None

    def flush(self) -> bool:
        """Send buffered metrics; on failure keep them, write them to the fallback file, warn once."""
        if not self._pending and not self._retry:
            return True
        fresh, self._pending = self._pending, []
        batch = self._retry + fresh
        sent = 0
        try:
            for i in range(0, len(batch), 1000):  # MLflow caps metrics per batch at 1000
                chunk = batch[i : i + 1000]
                try:
                    self.client.log_batch(self.run_id, metrics=chunk)
                except MlflowException as e:
                    if e.error_code != "INVALID_PARAMETER_VALUE":
                        raise
                    self._send_valid_only(chunk, e)  # a bad name must not block every later point
                sent = i + len(chunk)
            self._retry = []
            return True
        except Exception as e:  # store down: any transport/DB error; keep the data, keep training
            self._retry = batch[sent:][-MAX_BUFFER:]
            with self.fallback_path.open("a") as f:  # each point once: only those not written before
                for m in fresh:
                    f.write(
                        json.dumps({"key": m.key, "value": m.value, "timestamp": m.timestamp, "step": m.step}) + "\n"
                    )
            if not self._warned:
                log.warning(
                    "MLflow store %s unreachable (%s); buffering metrics and writing them to %s",
                    self.uri,
                    e,
                    self.fallback_path,
                )
                self._warned = True
            return False

    def _send_valid_only(self, chunk: list[Metric], err: MlflowException) -> None:
        for m in chunk:
            try:
                self.client.log_batch(self.run_id, metrics=[m])
            except MlflowException as e:
                if e.error_code != "INVALID_PARAMETER_VALUE":
                    raise
                if m.key not in self._bad_keys:
                    self._bad_keys.add(m.key)
                    log.warning("MLflow refused metric %r (%s); dropping its points", m.key, e.message)

    # -------------------------------------------------------------------------------- artifacts
    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.run_id, str(path), artifact_path)

    def log_text(self, text: str, artifact_file: str) -> None:
        self.client.log_text(self.run_id, text, artifact_file)

    def log_figure(self, fig: Any, artifact_file: str) -> None:
        self.client.log_figure(self.run_id, fig, artifact_file)

    def finish(self, status: str = "FINISHED") -> None:
        if self._sysmon is not None:
            self._sysmon.finish()
            self._sysmon = None
        ok = self.flush()
        if not ok:
            log.warning("metrics not delivered to MLflow remain in %s", self.fallback_path)
        try:
            self.client.set_terminated(self.run_id, status=status)
        except Exception as e:  # the run's data is already safe in the fallback file
            log.warning("could not mark MLflow run %s %s: %s", self.run_id, status, e)


def load_run_config(uri: str | None, run_id: str) -> Config:
    """The resolved config a run was started with (its ``config.yaml`` artifact)."""
    import yaml
    from mlflow.artifacts import download_artifacts

    client = MlflowClient(tracking_uri=resolve_uri(uri))
    try:
        client.get_run(run_id)
        path = download_artifacts(run_id=run_id, artifact_path="config.yaml", tracking_uri=resolve_uri(uri))
    except Exception as e:  # unknown run or missing artifact: say which
        raise ConfigError(
            f"--resume {run_id}: cannot read the run's config.yaml from {resolve_uri(uri)}: {e}"
        ) from None
    return config_from_dict(yaml.safe_load(Path(path).read_text()), f"run {run_id} config.yaml")
