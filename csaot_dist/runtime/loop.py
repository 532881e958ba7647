"""What both run loops share: what a run returns, what a training hook sees, the stop rule and the
periodic log of the monitor's metrics to MLflow."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from csaot_dist.config import Config
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.tracking import Tracker


@dataclass
class TrainResult:
    run_id: str
    env_steps: int
    episodes: int
    learner_versions: dict[str, int]
    worker_summaries: list[dict[str, Any]] = field(default_factory=list)
    learner_summaries: list[dict[str, Any]] = field(default_factory=list)
    checkpoints: dict[str, str] = field(default_factory=dict)
    status: str = "FINISHED"
    restarts: int = 0
    recoveries: list[tuple[str, float]] = field(default_factory=list)  # (worker|learner, seconds to recover)


@dataclass
class TrainPoint:
    """What a serial run's hook sees (``train(hook=...)``): ``csaot tune`` validates the policy here."""

    env_steps: int
    episodes: int
    final: bool  # the budget is reached: these are the run's final weights
    weights: dict[str, dict[str, Any]]  # role -> state tensors (``Policy.load_role_weights``)
    tracker: Tracker  # the run's writer: what the hook logs lands in the training run


TrainHook = Callable[[TrainPoint], None]


class StopTraining(Exception):
    """Raised by a hook to end a serial run early and cleanly (status FINISHED, final checkpoints)."""


def budget_done(cfg: Config, mon: Monitor, t0: float) -> bool:
    b = cfg.runtime.budget
    return (
        (b.env_steps is not None and mon.env_steps >= b.env_steps)
        or (b.episodes is not None and mon.episodes >= b.episodes)
        or (b.wall_time_s is not None and time.monotonic() - t0 >= b.wall_time_s)
    )


def budget_started_at(t0: float) -> float:
    """The wall-clock time (``time.time()``) at which the budget's monotonic clock read ``t0``: the scale that every
    process and node shares, for the learners' ``ppo.lr_decay_clock``."""
    return time.time() - (time.monotonic() - t0)


def log_tick(tracker: Tracker, mon: Monitor) -> None:
    for key, value, step in mon.drain_metrics():
        tracker.log_metric(key, value, step)
    tracker.flush()


def raise_keyboard_interrupt(signum: int, frame: Any) -> None:
    """The driver's SIGTERM handler: shut down like Ctrl-C (the orderly stop)."""
    raise KeyboardInterrupt
