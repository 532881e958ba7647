"""The terminal's view of a search: a Ray Tune callback (driver process) that moves a rich progress bar."""

from __future__ import annotations

import math
from typing import Any

from ray.tune import Callback


class TrialProgress(Callback):
    """Trials done out of ``num_samples`` and the best validation value reported so far."""

    def __init__(self, bar: Any, task: Any, metric: str) -> None:
        self.bar, self.task, self.metric = bar, task, metric
        self.best = -math.inf
        self.done = 0

    # Tune pickles its callbacks with the experiment (for restores); the bar lives in this process only.
    def __getstate__(self) -> dict[str, Any]:
        return {"bar": None, "task": None, "metric": self.metric, "best": self.best, "done": self.done}

    def _show(self) -> None:
        if self.bar is None:
            return
        best = f"{self.best:.2f}" if math.isfinite(self.best) else "-"
        self.bar.update(self.task, completed=self.done, info=f"best {self.metric} {best}")

    def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
        v = result.get(self.metric)
        if isinstance(v, (int, float)) and math.isfinite(v):
            self.best = max(self.best, float(v))
        self._show()

    def on_trial_complete(self, iteration, trials, trial, **info) -> None:
        self.done += 1
        self._show()

    def on_trial_error(self, iteration, trials, trial, **info) -> None:
        self.done += 1
        self._show()
