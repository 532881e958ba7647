"""Serial mode (``runtime.mode: serial``): the whole system in one process, no Ray and no zenoh — the same
sampler and learner rooms, for debugging, and what each ``csaot tune`` trial runs."""

from __future__ import annotations

import logging
import time

from csaot_dist.agents.role_agent import roles_for
from csaot_dist.config import Config
from csaot_dist.runtime.learner import RoleTrainer
from csaot_dist.runtime.loop import (
    StopTraining,
    TrainHook,
    TrainPoint,
    TrainResult,
    budget_done,
    budget_started_at,
    log_tick,
)
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.runtime.progress import Progress
from csaot_dist.runtime.sampler import Sampler
from csaot_dist.tracking import Tracker

log = logging.getLogger(__name__)


def train_serial(
    cfg: Config,
    tracker: Tracker,
    mon: Monitor,
    progress: Progress,
    t0: float,
    hook: TrainHook | None = None,
    hook_every: int = 0,
) -> TrainResult:
    """Everything in one process, no Ray and no zenoh: the same sampler and learner rooms, for debugging
    (and for ``csaot tune``'s trials: ``hook`` sees the weights every ``hook_every`` env steps and at the end)."""
    import torch

    torch.set_num_threads(cfg.runtime.torch_threads)
    run_id = tracker.run_id
    roles = roles_for(cfg.agents.method)
    started_at = budget_started_at(t0)
    learners = {
        r: RoleTrainer(cfg, r, run_id, cfg.runtime.seed + i, put_timeout=0.0, started_at=started_at)
        for i, r in enumerate(roles)
    }
    sampler = Sampler(cfg, "serial-0", cfg.runtime.seed + 1000)
    for r, lc in learners.items():
        sampler.weights.put(r, lc.version, lc.learner.weights(), lc.learner.epsilon)
    seq = 0
    last_log = time.monotonic()
    next_hook = hook_every

    def call_hook(final: bool) -> None:
        assert hook is not None  # called only when there is one
        log_tick(tracker, mon)  # the hook's metrics land after the training metrics they follow
        hook(
            TrainPoint(
                mon.env_steps, mon.episodes, final, {r: lc.learner.weights() for r, lc in learners.items()}, tracker
            )
        )

    try:
        while not budget_done(cfg, mon, t0):
            batch = sampler.sample()
            for frag in batch.fragments:
                learners[frag.role].add(frag)
            for ep in batch.episodes:
                mon.on_episode(ep)
            mon.on_steps(sampler.worker_id, seq, batch.steps)
            seq += 1
            for r, lc in learners.items():
                while lc.ready():
                    m = lc.train(timeout=0)
                    if m is None:
                        break
                    mon.on_learner(r, m)
                    sampler.weights.put(r, lc.version, lc.learner.weights(), lc.learner.epsilon)
            progress.update(mon, {"workers": 1, "learners": len(learners)})
            if time.monotonic() - last_log >= cfg.runtime.log_interval_s:
                log_tick(tracker, mon)
                last_log = time.monotonic()
            # A point between the start and the budget; the end gets its own (final) call below.
            if hook is not None and mon.env_steps >= next_hook and not budget_done(cfg, mon, t0):
                call_hook(final=False)
                next_hook = (mon.env_steps // hook_every + 1) * hook_every
        if hook is not None:
            call_hook(final=True)
    except StopTraining:
        log.info("serial run stopped by its hook at %d env steps", mon.env_steps)
    finally:
        sampler.close()
        checkpoints = {r: str(lc.save()) for r, lc in learners.items()}
    return TrainResult(
        run_id,
        mon.env_steps,
        mon.episodes,
        {r: lc.version for r, lc in learners.items()},
        worker_summaries=[
            {
                "worker_id": sampler.worker_id,
                "weights_received": sampler.weights.received,
                "versions": dict(sampler.weights.versions),
            }
        ],
        checkpoints=checkpoints,
    )
