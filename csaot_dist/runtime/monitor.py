"""Driver-side aggregation of what workers and learners report: counters, MLflow metrics, progress text."""

from __future__ import annotations

import statistics
import time
from collections import defaultdict, deque
from typing import Any

from csaot_dist.env.procedural import NAME_PREFIX as PROCEDURAL_PREFIX  # the maps of runtime.procedural_train
from csaot_dist.runtime.records import EpisodeRecord, worker_slot

_COUNTS = ("weights_received", "env_errors")  # per-incarnation counters among a worker's figures


class Monitor:
    def __init__(self, start_steps: int = 0, start_episodes: int = 0) -> None:
        self.env_steps = start_steps
        self.episodes = start_episodes
        self.history: dict[str, list[tuple[int, float, float]]] = defaultdict(list)  # map -> (step, EL, CR)
        self.recent: deque[EpisodeRecord] = deque(maxlen=20)
        self._pending: list[tuple[str, float, int]] = []  # (key, value, step)
        self.learner: dict[str, dict[str, float]] = {}
        self._learner_fresh: dict[str, dict[str, float]] = {}
        self.worker_perf: dict[str, dict[str, float]] = {}  # worker slot ("w3") -> its current incarnation's
        self._incarnation: dict[str, str] = {}  # worker slot -> the worker id those figures are from
        self._retired: dict[str, float] = defaultdict(float)  # counts of replaced incarnations, kept in the totals
        self.recoveries: list[tuple[str, float]] = []
        self._last_seq: dict[str, int] = {}
        self.t0 = time.monotonic()
        self._rate_mark = (self.t0, start_steps)
        self.steps_per_s = 0.0

    # ------------------------------------------------------------------------------- inputs
    def on_steps(self, worker_id: str, seq: int, steps: int) -> bool:
        """Count steps once per (worker incarnation, seq); a repeated report is ignored."""
        # Each incarnation numbers its reports 0, 1, 2, ... in order (zenoh keeps per-publisher order),
        # so remembering the last seq per incarnation is enough and stays small.
        if seq <= self._last_seq.get(worker_id, -1):
            return False
        self._last_seq[worker_id] = seq
        self.env_steps += steps
        return True

    def on_episode(self, ep: EpisodeRecord) -> None:
        self.episodes += 1
        # Generated training maps (runtime.procedural_train, hundreds of them) share one set of metrics.
        name = "procedural" if ep.map.startswith(PROCEDURAL_PREFIX) else ep.map
        self.history[name].append((self.env_steps, float(ep.length), ep.cumulative_reward))
        self.recent.append(ep)
        self._pending.append((f"train/{name}/episode_length", float(ep.length), self.env_steps))
        self._pending.append((f"train/{name}/cumulative_reward", ep.cumulative_reward, self.env_steps))
        # 1 when the episode ended in a collision: tells "learned to crash" apart from "lost the target".
        self._pending.append((f"train/{name}/collision", float(ep.collision), self.env_steps))

    def on_learner(self, role: str, metrics: dict[str, float]) -> None:
        self.learner[role] = metrics
        self._learner_fresh[role] = metrics

    def on_worker(self, worker_id: str, perf: dict[str, float]) -> None:
        # One entry per worker slot (``w3-1a2b3c4d`` -> ``w3``): a replacement's figures replace its dead
        # predecessor's, which otherwise stayed in every mean and max for the rest of the run (a soak's worker
        # RSS max never fell after its kills); the predecessor's counts stay in the run's totals.
        n = worker_slot(worker_id)
        slot = f"w{n}" if n >= 0 else worker_id
        old = self.worker_perf.get(slot)
        if old is not None and self._incarnation.get(slot) != worker_id:
            for k in _COUNTS:
                self._retired[k] += old.get(k, 0.0)
        self._incarnation[slot] = worker_id
        self.worker_perf[slot] = perf

    def on_recovery(self, kind: str, seconds: float) -> None:
        """A replaced worker or restarted learner reported again ``seconds`` after its failure."""
        self.recoveries.append((kind, seconds))
        self._pending.append((f"perf/{kind}_recovery_s", seconds, self.env_steps))

    # ------------------------------------------------------------------------------ outputs
    def update_rate(self) -> None:
        now = time.monotonic()
        t, s = self._rate_mark
        if now - t >= 1.0:
            self.steps_per_s = (self.env_steps - s) / (now - t)
            self._rate_mark = (now, self.env_steps)

    def drain_metrics(self) -> list[tuple[str, float, int]]:
        """(key, value, step) for MLflow since the last call; episodes keep the step they ended at."""
        out, self._pending = self._pending, []
        now = self.env_steps
        for role, m in self._learner_fresh.items():
            out.extend((f"learner/{role}/{k}", v, now) for k, v in m.items())
        self._learner_fresh = {}
        self.update_rate()
        out.append(("perf/env_steps_per_s", self.steps_per_s, now))
        out.append(("perf/env_steps", float(self.env_steps), now))
        out.append(("perf/episodes", float(self.episodes), now))
        if self.worker_perf:
            for k in (
                "inference_frac",
                "env_frac",
                "teacher_frac",
                "transport_frac",
                "transport_bytes_per_s",
                "transport_bytes_per_step",
                "weights_received",
                "env_errors",
            ):
                vals = [p[k] for p in self.worker_perf.values() if k in p]
                if vals:  # shares and per-step figures are a mean over workers, rates and counts a sum
                    mean = "frac" in k or k.endswith("per_step")
                    total = statistics.fmean(vals) if mean else sum(vals) + self._retired.get(k, 0.0)
                    out.append((f"perf/worker_{k}", total, now))
            rss = [p["rss_mb"] for p in self.worker_perf.values() if "rss_mb" in p]
            if rss:  # the largest worker: a leak shows there first
                out.append(("perf/worker_rss_mb_max", max(rss), now))
        upd = [m["updates_per_s"] for m in self.learner.values() if "updates_per_s" in m]
        if upd:
            out.append(("perf/learner_updates_per_s", sum(upd), now))
        return out

    def last_el_cr(self) -> tuple[float, float] | None:
        if not self.recent:
            return None
        return (
            statistics.fmean(e.length for e in self.recent),
            statistics.fmean(e.cumulative_reward for e in self.recent),
        )

    def summary(self) -> dict[str, Any]:
        el_cr = self.last_el_cr()
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "steps_per_s": self.steps_per_s,
            "recent_el": el_cr[0] if el_cr else float("nan"),
            "recent_cr": el_cr[1] if el_cr else float("nan"),
            "learner_versions": {r: int(m.get("version", 0)) for r, m in self.learner.items()},
        }
