"""Driver of ``csaot train``: the only MLflow writer, the progress bar, the budget and the shutdown.

Order of work: validate everything that can fail (maps, tracking store, zenoh endpoint) before a
single process is spawned; open the MLflow run; open the zenoh hub; start learners, wait until
each serves weights; start workers; then aggregate stats, log, supervise, and stop at the budget.
Shutdown (budget, Ctrl-C or error) always stops workers, then learners (final checkpoints), logs
artifacts, closes the run and the zenoh session, and kills every actor it started.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path

from csaot_dist.agents.role_agent import roles_for
from csaot_dist.config import Config, ConfigError
from csaot_dist.runtime.learner import checkpoint_path

# StopTraining, TrainHook, TrainPoint, TrainResult: re-exported, what callers of train() use.
from csaot_dist.runtime.loop import StopTraining, TrainHook, TrainPoint, TrainResult, log_tick, raise_keyboard_interrupt  # noqa: F401
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.runtime.preflight import preflight
from csaot_dist.runtime.progress import Progress
from csaot_dist.runtime.ray_mode import train_ray
from csaot_dist.runtime.serial import train_serial
from csaot_dist.tracking import Tracker, TrackingError
from csaot_dist.tracking.figures import learning_curves
from csaot_dist.tracking.mlflow_tracker import git_commit

log = logging.getLogger(__name__)


def _open_tracker(
    cfg: Config,
    resume: str | None,
    maps: list[str],
    parent_run_id: str | None,
    extra_tags: dict[str, str] | None = None,
) -> Tracker:
    tags = {
        "method": cfg.agents.method,
        "paper_faithful": str(cfg.agents.paper_faithful).lower(),
        "train_map": ",".join(maps),
        "git_commit": git_commit() or "unknown",
        "csaot.kind": "train",
        **(extra_tags or {}),
    }
    tracker = Tracker(
        cfg.tracking.uri,
        cfg.tracking.experiment,
        run_id=resume,
        run_name=cfg.tracking.run_name,
        tags=tags,
        parent_run_id=parent_run_id,
    )
    if resume is None:
        tracker.log_params(cfg.flat())
        tracker.log_text(cfg.to_yaml(), "config.yaml")
    return tracker


def _finish_artifacts(cfg: Config, tracker: Tracker, mon: Monitor, checkpoints: dict[str, str]) -> None:
    log_tick(tracker, mon)
    import matplotlib.pyplot as plt

    fig = (
        learning_curves(mon.history, title=f"{cfg.agents.method} on {', '.join(mon.history)}") if mon.history else None
    )
    try:
        if cfg.tracking.log_checkpoints:
            for path in checkpoints.values():
                if Path(path).is_file():
                    tracker.log_artifact(path, "checkpoints")
        if fig is not None:
            tracker.log_figure(fig, "figures/learning_curve.png")
    except Exception as e:  # the store went away: the files stay on disk, say where
        log.warning(
            "could not upload artifacts to MLflow (%s); checkpoints stay in %s",
            e,
            Path(cfg.runtime.checkpoint_dir) / tracker.run_id,
        )
    finally:
        if fig is not None:
            plt.close(fig)


# ------------------------------------------------------------------------------------------- entry
def train(
    cfg: Config,
    *,
    address: str | None = None,
    resume: str | None = None,
    show_progress: bool = True,
    parent_run_id: str | None = None,
    tags: dict[str, str] | None = None,
    hook: TrainHook | None = None,
    hook_every_steps: int | None = None,
) -> TrainResult:
    """Train until the budget; ``parent_run_id`` nests the MLflow run (e.g. under a generalization study),
    ``tags`` are added to (or replace) the run's tags. ``hook`` (serial mode only) is called with a
    ``TrainPoint`` each time the env steps pass a multiple of ``hook_every_steps`` before the budget, and
    once at the budget (``final``); it may raise ``StopTraining`` to end the run early."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if hook is not None:
        if cfg.runtime.mode != "serial":
            raise ConfigError("runtime.mode: a training hook needs runtime.mode=serial (weights in this process)")
        if not hook_every_steps or hook_every_steps < 1:
            raise ConfigError(f"hook_every_steps must be a positive number of env steps, got {hook_every_steps}")
    maps = preflight(cfg)
    # Actors (and restarted learners) find checkpoints by this path wherever their cwd is; on a
    # cluster it must be shared storage for a learner to resume on another node. The logged config
    # holds it resolved, so --resume finds the checkpoints from any directory.
    cfg = cfg.model_copy(deep=True)
    cfg.runtime.checkpoint_dir = str(Path(cfg.runtime.checkpoint_dir).expanduser().resolve())
    try:
        tracker = _open_tracker(cfg, resume, maps, parent_run_id, tags)
    except TrackingError as e:
        raise ConfigError(f"tracking.uri: {e}") from None
    status = "FAILED"
    mon = Monitor()
    in_main = threading.current_thread() is threading.main_thread()
    old_sigterm = signal.signal(signal.SIGTERM, raise_keyboard_interrupt) if in_main else None
    result: TrainResult | None = None
    try:
        start_steps = int(tracker.last_metric("perf/env_steps") or 0) if resume else 0
        start_eps = int(tracker.last_metric("perf/episodes") or 0) if resume else 0
        mon = Monitor(start_steps, start_eps)
        if resume:
            log.info(
                "resuming run %s at %d env steps, %d episodes (budgets are totals for the run)",
                tracker.run_id,
                start_steps,
                start_eps,
            )
        if cfg.runtime.mode == "ray":
            tracker.start_system_metrics()
        t0 = time.monotonic()
        progress = Progress(cfg, enabled=show_progress)
        with progress:
            if cfg.runtime.mode == "serial":
                result = train_serial(cfg, tracker, mon, progress, t0, hook, hook_every_steps or 0)
            else:
                result = train_ray(cfg, tracker, mon, progress, t0, address)
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        log.warning(
            "interrupted: stopped all processes; checkpoints are in %s",
            Path(cfg.runtime.checkpoint_dir) / tracker.run_id,
        )
        raise
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, old_sigterm)
        checkpoints = (
            result.checkpoints
            if result
            else {r: str(checkpoint_path(cfg, tracker.run_id, r)) for r in roles_for(cfg.agents.method)}
        )
        try:
            _finish_artifacts(cfg, tracker, mon, checkpoints)
        finally:
            tracker.finish(status)
    result.env_steps, result.episodes, result.status = mon.env_steps, mon.episodes, status
    result.recoveries = list(mon.recoveries)
    if not result.learner_versions:
        result.learner_versions = mon.summary()["learner_versions"]
    return result
