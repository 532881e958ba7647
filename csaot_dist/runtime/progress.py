"""The driver's progress bar (rich): env steps against the budget, episodes, recent EL/CR, steps/s, alive."""

from __future__ import annotations

import time

from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as RichProgress

from csaot_dist.config import Config
from csaot_dist.runtime.monitor import Monitor


class Progress:
    def __init__(self, cfg: Config, enabled: bool = True) -> None:
        b = cfg.runtime.budget
        # The bar follows the first budget that is set; the others still stop the run.
        if b.env_steps is not None:
            self.unit, self.total = "steps", b.env_steps
        elif b.episodes is not None:
            self.unit, self.total = "episodes", b.episodes
        else:
            self.unit, self.total = "seconds", int(b.wall_time_s or 0)
        self.enabled = enabled
        self._t0 = time.monotonic()
        self._bar = RichProgress(
            TextColumn("[bold]train[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn(self.unit),
            TimeElapsedColumn(),
            TextColumn("{task.fields[info]}"),
            refresh_per_second=4,
            disable=not enabled,
        )
        self._task = self._bar.add_task("train", total=self.total, info="starting")

    def __enter__(self) -> Progress:
        self._bar.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._bar.__exit__(*exc)

    def update(self, mon: Monitor, alive: dict[str, int]) -> None:
        done = {"steps": mon.env_steps, "episodes": mon.episodes, "seconds": int(time.monotonic() - self._t0)}[
            self.unit
        ]
        mon.update_rate()
        el_cr = mon.last_el_cr()
        recent = f"EL {el_cr[0]:.1f} CR {el_cr[1]:.1f}" if el_cr else "EL - CR -"
        versions = ",".join(str(int(m.get("version", 0))) for m in mon.learner.values()) or "0"
        info = (
            f"ep {mon.episodes} | {recent} | {mon.steps_per_s:.0f} steps/s | v {versions} | "
            f"alive w{alive.get('workers', 0)} l{alive.get('learners', 0)}"
        )
        self._bar.update(self._task, completed=min(done, self.total), info=info)
