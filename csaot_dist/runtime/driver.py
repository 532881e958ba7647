"""Driver of ``csaot train``: the only MLflow writer, the progress bar, the budget and the shutdown.

Order of work: validate everything that can fail (maps, tracking store, zenoh endpoint) before a
single process is spawned; open the MLflow run; open the zenoh hub; start learners, wait until
each serves weights; start workers; then aggregate stats, log, supervise, and stop at the budget.
Shutdown (budget, Ctrl-C or error) always stops workers, then learners (final checkpoints), logs
artifacts, closes the run and the zenoh session, and kills every actor it started.
"""

from __future__ import annotations

import logging
import math
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from csaot_dist.agents.role_agent import roles_for
from csaot_dist.config import Config, ConfigError
from csaot_dist.env.maps import load_map
from csaot_dist.runtime import messages as msg
from csaot_dist.runtime.learner import RoleTrainer, checkpoint_path
from csaot_dist.runtime.method_env import train_map_pool
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.runtime.progress import Progress
from csaot_dist.runtime.sampler import Sampler
from csaot_dist.runtime.supervisor import Health, Member, Supervisor, actor_name, actor_prefix, handle_stats
from csaot_dist.tracking import Tracker, TrackingError
from csaot_dist.tracking.figures import learning_curves
from csaot_dist.tracking.mlflow_tracker import git_commit
from csaot_dist.transport.codec import SchemaMismatch
from csaot_dist.transport.zenoh_config import endpoint_in_use

log = logging.getLogger(__name__)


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


def preflight(cfg: Config) -> list[str]:
    """Fail before spawning anything: maps load, zenoh endpoints are free. Returns the map names."""
    maps = cfg.runtime.train_maps or [cfg.env.map]
    names = []
    for m in maps:
        try:
            names.append(load_map(m).name)
        except (FileNotFoundError, ValueError) as e:
            raise ConfigError(f"runtime.train_maps / env.map: {e}") from None
    proc = cfg.runtime.procedural_train
    if proc.count:  # the workers generate the maps they draw; one here proves the generator runs
        load_map(train_map_pool(cfg)[len(maps)])
        names.append(f"procedural[{proc.seed}..{proc.seed + proc.count - 1}]@{proc.difficulty[0]}-{proc.difficulty[1]}")
    if cfg.agents.encoder.kind in ("pretrained", "autoencoder"):  # the weights file exists and fits env.frame_size
        from csaot_dist.agents.encoders import load_pretrained_encoder

        try:
            load_pretrained_encoder(
                cfg.agents.encoder.weights_path or "",
                tuple(cfg.env.frame_size),
                label_free=cfg.agents.encoder.kind == "autoencoder",
            )
        except (FileNotFoundError, ValueError) as e:
            raise ConfigError(str(e)) from None
    if cfg.runtime.mode == "ray":
        for ep in cfg.transport.listen:
            if endpoint_in_use(ep):
                raise ConfigError(
                    f"transport.listen: {ep} is already in use (another run or program listens "
                    "there); pick another port, or port 0 for a free one"
                )
        if cfg.transport.zenoh_config and not Path(cfg.transport.zenoh_config).is_file():
            raise ConfigError(f"transport.zenoh_config: file not found: {cfg.transport.zenoh_config}")
    return names


def _budget_done(cfg: Config, mon: Monitor, t0: float) -> bool:
    b = cfg.runtime.budget
    return (
        (b.env_steps is not None and mon.env_steps >= b.env_steps)
        or (b.episodes is not None and mon.episodes >= b.episodes)
        or (b.wall_time_s is not None and time.monotonic() - t0 >= b.wall_time_s)
    )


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
    _log_tick(tracker, mon)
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


def _log_tick(tracker: Tracker, mon: Monitor) -> None:
    for key, value, step in mon.drain_metrics():
        tracker.log_metric(key, value, step)
    tracker.flush()


# ------------------------------------------------------------------------------------- serial mode
def _train_serial(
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
    learners = {r: RoleTrainer(cfg, r, run_id, cfg.runtime.seed + i, put_timeout=0.0) for i, r in enumerate(roles)}
    sampler = Sampler(cfg, "serial-0", cfg.runtime.seed + 1000)
    for r, lc in learners.items():
        sampler.set_weights(r, lc.version, lc.learner.weights(), lc.learner.epsilon)
    seq = 0
    last_log = time.monotonic()
    next_hook = hook_every

    def call_hook(final: bool) -> None:
        _log_tick(tracker, mon)  # the hook's metrics land after the training metrics they follow
        hook(
            TrainPoint(
                mon.env_steps, mon.episodes, final, {r: lc.learner.weights() for r, lc in learners.items()}, tracker
            )
        )

    try:
        while not _budget_done(cfg, mon, t0):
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
                    sampler.set_weights(r, lc.version, lc.learner.weights(), lc.learner.epsilon)
            progress.update(mon, {"workers": 1, "learners": len(learners)})
            if time.monotonic() - last_log >= cfg.runtime.stats_interval_s:
                _log_tick(tracker, mon)
                last_log = time.monotonic()
            # A point between the start and the budget; the end gets its own (final) call below.
            if hook is not None and mon.env_steps >= next_hook and not _budget_done(cfg, mon, t0):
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
                "weights_received": sampler.weights_received,
                "versions": dict(sampler.versions),
            }
        ],
        checkpoints=checkpoints,
    )


# ---------------------------------------------------------------------------------------- ray mode
def _default_workers(cfg: Config, n_learners: int) -> int:
    import ray

    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    free = cpus - n_learners * cfg.runtime.learner_cpus
    return max(1, int(math.floor(free / cfg.runtime.worker_cpus + 1e-9)))


def _train_ray(
    cfg: Config, tracker: Tracker, mon: Monitor, progress: Progress, t0: float, address: str | None
) -> TrainResult:
    import ray

    from csaot_dist.runtime.actors import LearnerActor, RolloutWorker

    run_id = tracker.run_id
    roles = roles_for(cfg.agents.method)
    started_ray = False
    bus = msg.open_bus(run_id, cfg.transport, role="hub")  # endpoint in use -> error here, before spawning
    sup: Supervisor | None = None
    result = TrainResult(run_id, 0, 0, {})
    try:
        if not ray.is_initialized():
            # No --address means a fresh local instance (not whatever cluster happens to run here).
            try:
                ray.init(
                    address=address or "local",
                    include_dashboard=False,
                    log_to_driver=True,
                    logging_level=logging.WARNING,
                )
            except ConnectionError as e:
                raise ConfigError(f"--address {address}: cannot connect to the Ray cluster: {e}") from None
            started_ray = True
        # Where members connect: the advertised address (cluster), an external router, or the hub itself.
        endpoints = cfg.transport.advertise or cfg.transport.connect or bus.endpoints
        log.info("zenoh hub listening on %s (run %s)", ", ".join(bus.endpoints), run_id)
        cfg_dict = cfg.model_dump(mode="json")
        inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()

        def sink(kind: str):
            def handler(m) -> None:
                inbox.put((kind, m))

            return handler

        def on_reject(key: str, err: Exception) -> None:
            if isinstance(err, SchemaMismatch):  # a member of this run on other code: fatal, not noise
                inbox.put(("schema", (key, err)))

        for kind in msg.STATS_KINDS:
            bus.subscribe(msg.stats_key(kind, "*"), sink(kind), on_reject=on_reject)
        health = Health()
        sup = Supervisor(health)

        def on_alive(component: str, ident: str, is_alive: bool) -> None:
            inbox.put(("alive", (component, ident, is_alive)))

        bus.watch_alive(on_alive)

        prefix = actor_prefix(run_id)
        RemoteLearner = ray.remote(LearnerActor)
        RemoteWorker = ray.remote(RolloutWorker)

        def newest(role: str) -> int:  # the newest version this role published: a restart never goes below it
            return int(mon.learner.get(role, {}).get("version", 0))

        learners: dict[str, Any] = {}
        for i, role in enumerate(roles):
            learners[role] = RemoteLearner.options(
                num_cpus=cfg.runtime.learner_cpus,
                num_gpus=cfg.runtime.learner_gpus,
                max_restarts=-1,
                max_task_retries=0,
                max_concurrency=4,
                name=actor_name(prefix, "learner", role),
            ).remote(cfg_dict, role, run_id, endpoints, cfg.runtime.seed + i)
            sup.start(
                Member(
                    f"learner/{role}",
                    learners[role],
                    incarnation=lambda role=role: f"v{newest(role)}",
                    run_kwargs=lambda role=role: {"min_version": newest(role)},
                    on_restart="restarting it from its checkpoint",
                )
            )
        ray.get([a.wait_ready.remote() for a in learners.values()])

        n_workers = cfg.runtime.num_workers or _default_workers(cfg, len(roles))
        for i in range(n_workers):
            actor = RemoteWorker.options(
                num_cpus=cfg.runtime.worker_cpus,
                max_restarts=-1,
                max_task_retries=0,
                max_concurrency=3,
                scheduling_strategy="SPREAD",
                name=actor_name(prefix, "worker", i),
            ).remote(cfg_dict, run_id, endpoints, i)
            sup.start(
                Member(
                    f"worker/{i}",
                    actor,
                    incarnation=lambda i=i: health.incarnation.get(i, ""),
                    run_kwargs=dict,
                    on_restart="Ray restarts it, it resumes with current weights",
                )
            )
        # A learner that reports no update while this much data flowed to it is hung.
        plenty = 4 * cfg.ppo.batch_fragments * cfg.runtime.fragment_length * n_workers

        last_log = time.monotonic()
        interrupted = False
        try:
            while not _budget_done(cfg, mon, t0):
                deadline = time.monotonic() + 0.2
                while time.monotonic() < deadline:
                    try:
                        kind, m = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
                    except queue.Empty:
                        break
                    handle_stats(kind, m, mon, health)
                sup.restart_finished()
                sup.replace_silent(cfg.runtime.liveliness_timeout_s, mon.env_steps, plenty)
                progress.update(mon, {"workers": len(health.alive["worker"]), "learners": len(health.alive["learner"])})
                if time.monotonic() - last_log >= cfg.runtime.stats_interval_s:
                    _log_tick(tracker, mon)
                    last_log = time.monotonic()
        except KeyboardInterrupt:  # Ctrl-C / SIGTERM: the same orderly stop, then report it
            interrupted = True
            log.warning("interrupted: stopping workers, then learners (final checkpoints); Ctrl-C again kills them")
        result.restarts = sup.restarts
        result.worker_summaries.extend(sup.returned["worker"])

        # Stop sampling first, then let learners write their final checkpoints.
        for w in sup.of_kind("worker"):
            w.actor.stop.remote()
        for w in sup.of_kind("worker"):
            try:
                result.worker_summaries.append(ray.get(w.ref, timeout=60))
            except ray.exceptions.RayError as e:
                log.warning("%s did not stop cleanly: %s", w.component, type(e).__name__)
        for lrn in sup.of_kind("learner"):
            lrn.actor.stop.remote()
        for lrn in sup.of_kind("learner"):
            role = lrn.component.split("/", 1)[1]
            try:
                s = ray.get(lrn.ref, timeout=120)
                result.learner_summaries.append(s)
                result.checkpoints[role] = s["checkpoint"]
                result.learner_versions[role] = s["version"]
            except ray.exceptions.RayError as e:
                log.warning("learner %s did not stop cleanly: %s", role, type(e).__name__)
                path = checkpoint_path(cfg, run_id, role)
                if path.is_file():
                    result.checkpoints[role] = str(path)
        # Late stats that arrived during shutdown still count.
        while True:
            try:
                kind, m = inbox.get_nowait()
            except queue.Empty:
                break
            handle_stats(kind, m, mon, health)
        if interrupted:
            raise KeyboardInterrupt
        return result
    finally:
        if sup is not None:
            sup.kill_all()
        bus.close()
        if started_ray:
            ray.shutdown()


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
    old_sigterm = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt) if in_main else None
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
                result = _train_serial(cfg, tracker, mon, progress, t0, hook, hook_every_steps or 0)
            else:
                result = _train_ray(cfg, tracker, mon, progress, t0, address)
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


def _raise_keyboard_interrupt(signum, frame) -> None:  # SIGTERM shuts down like Ctrl-C
    raise KeyboardInterrupt
