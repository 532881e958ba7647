"""Ray mode: the driver's side of a distributed run — the zenoh hub, the learner and worker actors under
the supervisor, the stats inbox, and the orderly stop (workers first, then learners' final checkpoints)."""

from __future__ import annotations

import functools
import logging
import math
import queue
import signal
import threading
import time
from typing import Any

from csaot_dist.agents.role_agent import roles_for
from csaot_dist.config import Config, ConfigError
from csaot_dist.runtime import messages as msg
from csaot_dist.runtime.learner import checkpoint_path
from csaot_dist.runtime.loop import TrainResult, budget_done, budget_started_at, log_tick, raise_keyboard_interrupt
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.runtime.progress import Progress
from csaot_dist.runtime.supervisor import Health, Member, Supervisor, actor_name, actor_prefix, handle_stats
from csaot_dist.tracking import Tracker
from csaot_dist.transport.codec import SchemaMismatch
from csaot_dist.transport.security import Credentials

log = logging.getLogger(__name__)


def dashboard_url(ctx: Any = None) -> str | None:
    """The dashboard URL (http://host:port) of the Ray that ``ray.init`` returned ``ctx`` for (or of the
    one this process joined before), None where it has none."""
    import ray._private.worker as worker

    url = (ctx.address_info if ctx is not None else {}).get("webui_url")
    node = getattr(worker, "_global_node", None)
    url = url or getattr(node, "webui_url", None)
    return f"http://{url}" if url and not url.startswith("http") else url


def _default_workers(cfg: Config, n_learners: int) -> int:
    import ray

    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    free = cpus - n_learners * cfg.runtime.learner_cpus
    return max(1, int(math.floor(free / cfg.runtime.worker_cpus + 1e-9)))


def train_ray(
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
        rt = cfg.runtime
        from ray._private.utils import get_dashboard_dependency_error

        if rt.dashboard and (missing := get_dashboard_dependency_error()) is not None:
            raise ConfigError(
                f"runtime.dashboard (--dashboard): Ray's dashboard needs its packages: pip install 'ray[default]' ({missing})"
            )
        ctx = None
        if not ray.is_initialized():
            # No --address means a fresh local instance (not whatever cluster happens to run here).
            try:
                ctx = ray.init(
                    address=address or "local",
                    include_dashboard=rt.dashboard,
                    dashboard_host=rt.dashboard_host,
                    dashboard_port=rt.dashboard_port,
                    log_to_driver=True,
                    logging_level=logging.WARNING,
                )
            except ConnectionError as e:
                raise ConfigError(f"--address {address}: cannot connect to the Ray cluster: {e}") from None
            started_ray = True
            # ray.init installs Ray's own SIGTERM handler in this process, which aborts it (exit -6, no final
            # checkpoints, the run left RUNNING): put the driver's back, the orderly stop.
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, raise_keyboard_interrupt)
        if rt.dashboard:
            url = dashboard_url(ctx)
            log.warning("Ray dashboard at %s (run %s)", url or "(none: this Ray has no dashboard)", run_id)
            if url:
                tracker.set_tags({"ray.dashboard": url})
        # Where members connect: the advertised address (cluster), an external router, or the hub itself.
        endpoints = cfg.transport.advertise or cfg.transport.connect or bus.endpoints
        log.info("zenoh hub listening on %s (run %s)", ", ".join(bus.endpoints), run_id)
        cfg_dict = cfg.model_dump(mode="json")

        def credentials(kind: str) -> Credentials | None:  # in memory, through Ray (None: transport.insecure)
            return bus.secrets.credentials(kind) if bus.secrets is not None else None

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
        started_at = budget_started_at(t0)
        RemoteLearner = ray.remote(LearnerActor)
        RemoteWorker = ray.remote(RolloutWorker)

        def newest(role: str) -> int:  # the newest version this role published: a restart never goes below it
            return int(mon.learner.get(role, {}).get("version", 0))

        def learner_incarnation(role: str) -> str:  # what the replacement's first report is told apart from
            return f"v{newest(role)}"

        def learner_run_kwargs(role: str) -> dict[str, Any]:
            return {"min_version": newest(role)}

        learners: dict[str, Any] = {}
        for i, role in enumerate(roles):
            learners[role] = RemoteLearner.options(
                num_cpus=cfg.runtime.learner_cpus,
                num_gpus=cfg.runtime.learner_gpus,
                max_restarts=-1,
                max_task_retries=0,
                max_concurrency=4,
                name=actor_name(prefix, "learner", role),
            ).remote(cfg_dict, role, run_id, endpoints, cfg.runtime.seed + i, credentials("learner"), started_at)
            sup.start(
                Member(
                    f"learner/{role}",
                    learners[role],
                    incarnation=functools.partial(learner_incarnation, role),
                    run_kwargs=functools.partial(learner_run_kwargs, role),
                    on_restart="restarting it from its checkpoint",
                )
            )
        ray.get([a.wait_ready.remote() for a in learners.values()])

        def worker_incarnation(slot: int) -> str:  # the worker id reporting from that slot
            return health.incarnation.get(slot, "")

        n_workers = cfg.runtime.num_workers or _default_workers(cfg, len(roles))
        for i in range(n_workers):
            actor = RemoteWorker.options(
                num_cpus=cfg.runtime.worker_cpus,
                max_restarts=-1,
                max_task_retries=0,
                max_concurrency=3,
                scheduling_strategy="SPREAD",
                name=actor_name(prefix, "worker", i),
            ).remote(cfg_dict, run_id, endpoints, i, credentials("worker"))
            sup.start(
                Member(
                    f"worker/{i}",
                    actor,
                    incarnation=functools.partial(worker_incarnation, i),
                    run_kwargs=dict,
                    on_restart="Ray restarts it, it resumes with current weights",
                )
            )
        # A learner that reports no update while this much data flowed to it is hung.
        plenty = 4 * cfg.ppo.batch_fragments * cfg.runtime.fragment_length * n_workers

        last_log = time.monotonic()
        interrupted = False
        try:
            while not budget_done(cfg, mon, t0):
                deadline = time.monotonic() + 0.2
                while time.monotonic() < deadline:
                    try:
                        kind, m = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
                    except queue.Empty:
                        break
                    handle_stats(kind, m, mon, health)
                sup.restart_finished()
                sup.replace_silent(rt.liveliness_timeout_s, rt.start_timeout_s, mon.env_steps, plenty)
                progress.update(mon, {"workers": len(health.alive["worker"]), "learners": len(health.alive["learner"])})
                if time.monotonic() - last_log >= cfg.runtime.log_interval_s:
                    log_tick(tracker, mon)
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
