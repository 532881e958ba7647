"""Runners: the rollout worker and the role learner as long-lived processes on the zenoh bus.

Plain classes; the driver wraps them with ``ray.remote`` (threaded actors, so ``stop`` can be
called while ``run`` loops). Each opens its zenoh session inside its own process, in ``run``'s
thread's process, never in the driver (sessions cannot be pickled or forked).
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from typing import Any

import torch

from csaot_dist.config import Config, config_from_dict
from csaot_dist.runtime import messages as msg
from csaot_dist.runtime.learner import RoleTrainer
from csaot_dist.runtime.records import incarnation_number, new_worker_id, process_rss_mb
from csaot_dist.runtime.sampler import Sampler
from csaot_dist.throttle import first_of_each_decade
from csaot_dist.transport.codec import CodecError, encode
from csaot_dist.transport.security import Credentials

log = logging.getLogger(__name__)

WEIGHTS_WAIT_S = 120.0


def _limit_threads(cfg: Config) -> None:
    # Oversubscription (every process using every core) kills throughput on small machines.
    torch.set_num_threads(cfg.runtime.torch_threads)


class RolloutWorker:
    """Samples fragments with the latest weights and publishes them per role."""

    def __init__(
        self, cfg: dict[str, Any], run_id: str, endpoints: list[str], index: int, credentials: Credentials | None = None
    ) -> None:
        """``credentials``: the run's worker credentials (``hub.secrets``), given in memory through Ray."""
        self.cfg = config_from_dict(cfg, "driver")
        _limit_threads(self.cfg)
        self.run_id, self.endpoints, self.index = run_id, endpoints, index
        self._credentials = credentials
        self.worker_id = ""
        self._stop = threading.Event()
        self._runs = 0
        self.fragments_sent = 0
        self.rejected_weights = 0
        self._sampler: Sampler | None = None  # the running incarnation's, for progress()

    def stop(self) -> None:
        self._stop.set()

    def node(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()

    def progress(self) -> dict[str, Any]:
        """The running incarnation's counters so far (run() returns them at the end): a health probe,
        answered while run() samples (the actor serves several calls at once)."""
        s = self._sampler
        return {
            "worker_id": self.worker_id,
            "fragments_sent": self.fragments_sent,
            "weights_received": s.weights.received if s else 0,
            "steps": s.steps_done if s else 0,
        }

    def _reject_weights(self, err: Exception) -> None:
        self.rejected_weights += 1
        if first_of_each_decade(self.rejected_weights):
            log.warning("worker %s rejected weights message #%d: %s", self.worker_id, self.rejected_weights, err)

    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        # A fresh id for every run() (also after a restart) keeps (worker, seq) unique, so nothing a
        # new incarnation sends is mistaken for a duplicate; it also gets fresh env seeds.
        self.worker_id = new_worker_id(self.index)
        seed = cfg.runtime.seed + 1000 * (self.index + 1)
        if self._runs or _reconstructed():
            seed += incarnation_number(self.worker_id) % 1_000_003
        self._runs += 1
        bus = msg.open_bus(
            self.run_id, cfg.transport, role="member", connect=self.endpoints, credentials=self._credentials
        )
        sampler: Sampler | None = None
        try:
            sampler = self._sampler = Sampler(cfg, self.worker_id, seed)
            bus.declare_alive("worker", self.worker_id)

            def on_weights(m) -> None:
                """Weights that do not fit this policy are counted and dropped, never applied."""
                try:
                    role, version, eps, tensors = msg.decode_weights(m)
                    expected = m.key.rsplit("/", 1)[-1] if m.key else role
                    if role != expected:
                        raise ValueError(f"weights for role {role!r} arrived on the key of {expected!r}")
                    sampler.weights.check(role, tensors)
                except (CodecError, ValueError, KeyError) as e:
                    self._reject_weights(e)
                    return
                sampler.weights.put(role, version, tensors, eps)

            for role in sampler.roles:
                bus.subscribe(msg.weights_key(role), on_weights)
            deadline = time.monotonic() + WEIGHTS_WAIT_S
            for role in sampler.roles:  # late joiners (and restarts) fetch the current weights at once
                while not self._stop.is_set():
                    try:
                        reply = bus.get(msg.weights_key(role), timeout=2.0)
                    except CodecError as e:  # a malformed reply: count it, ask again
                        self._reject_weights(e)
                        continue
                    if reply is not None:
                        on_weights(reply)
                        if sampler.weights.versions[role] >= 0 or role in sampler.weights.pending_roles():
                            break
                    if time.monotonic() > deadline:
                        raise TimeoutError(
                            f"worker {self.worker_id}: no weights for role {role!r} after {WEIGHTS_WAIT_S}s"
                        )
            share = cfg.runtime.share_observations and len(sampler.roles) > 1
            steps_seq = windows_sent = 0
            t_start, transport_s, bytes0 = time.perf_counter(), 0.0, bus.counts.bytes_sent
            last_perf = time.monotonic()

            def publish_perf() -> None:
                """This worker's figures since it started (shares of its wall time, counts, versions)."""
                wall = time.perf_counter() - t_start
                sent = bus.counts.bytes_sent - bytes0
                perf = {
                    "inference_frac": sampler.timings["inference_s"] / wall,
                    "env_frac": sampler.timings["env_s"] / wall,
                    "teacher_frac": sampler.timings["teacher_s"] / wall,
                    "transport_frac": transport_s / wall,
                    "transport_bytes_per_s": sent / wall,
                    "transport_bytes_per_step": sent / max(1, sampler.steps_done),
                    "steps": float(sampler.steps_done),
                    "env_errors": float(sampler.env_errors),
                    "weights_received": float(sampler.weights.received),
                    "rss_mb": process_rss_mb(),
                    **{f"version/{r}": float(v) for r, v in sampler.weights.versions.items()},
                }
                bus.publish(
                    msg.stats_key("worker", self.worker_id), *msg.encode_scalars("worker", self.worker_id, perf)
                )

            while not self._stop.is_set():
                batch = sampler.sample()
                t = time.perf_counter()
                for window in batch.windows:
                    for key, arrays, meta in msg.window_messages(window, windows_sent, share):
                        bus.publish(key, arrays, meta)
                    self.fragments_sent += len(window)
                    windows_sent += 1
                for ep in batch.episodes:
                    bus.publish(msg.stats_key("episode", self.worker_id), *msg.encode_episode(ep))
                # Steps are reported only with delivered fragments, so a crash never counts a partial one.
                bus.publish(
                    msg.stats_key("steps", self.worker_id), *msg.encode_steps(self.worker_id, steps_seq, batch.steps)
                )
                steps_seq += 1
                transport_s += time.perf_counter() - t
                if time.monotonic() - last_perf > 2.0:
                    publish_perf()
                    last_perf = time.monotonic()
            # A last report as it stops: a run shorter than the interval still logs its figures.
            publish_perf()
            return {
                "worker_id": self.worker_id,
                "node": self.node(),
                "steps": sampler.steps_done,
                "weights_received": sampler.weights.received,
                "versions": dict(sampler.weights.versions),
                "env_errors": sampler.env_errors,
                "fragments_sent": self.fragments_sent,
            }
        finally:
            if sampler is not None:
                self._sampler = None
                sampler.close()
            bus.close()


def _reconstructed() -> bool:
    """True in an actor that Ray restarted after a failure."""
    import warnings

    import ray

    with warnings.catch_warnings():  # Ray's own property trips its own actor_id deprecation warning
        warnings.simplefilter("ignore")
        return bool(ray.is_initialized() and ray.get_runtime_context().was_current_actor_reconstructed)


class LearnerActor:
    """The Ray actor of one role's learner: a ``RoleTrainer`` fed from the bus, serving (queryable) and
    publishing its weights, reporting its metrics."""

    def __init__(
        self,
        cfg: dict[str, Any],
        role: str,
        run_id: str,
        endpoints: list[str],
        seed: int,
        credentials: Credentials | None = None,
        started_at: float | None = None,
    ) -> None:
        """``credentials``: the run's learner credentials (``hub.secrets``), given in memory through Ray;
        ``started_at``: the driver's wall-clock start (``time.time()``), which ``ppo.lr_decay_clock`` anneals by."""
        self.cfg = config_from_dict(cfg, "driver")
        _limit_threads(self.cfg)
        self.role, self.run_id, self.endpoints = role, run_id, endpoints
        self._credentials = credentials
        self.core = RoleTrainer(self.cfg, role, run_id, seed, resume=True, started_at=started_at)
        self._stop = threading.Event()
        self._ready = threading.Event()
        self.rejected = 0

    def stop(self) -> None:
        self._stop.set()

    def wait_ready(self, timeout: float = 60.0) -> int:
        if not self._ready.wait(timeout):
            raise TimeoutError(f"learner {self.role} did not come up within {timeout}s")
        return self.core.version

    def run(self, min_version: int = 0) -> dict[str, Any]:
        """Serve and train until stopped. ``min_version``: the newest version this role ever published
        (the driver passes it after a restart), so versions never go backwards even when the last
        updates before a crash were not yet checkpointed."""
        core, role = self.core, self.role
        if min_version > core.version:
            log.warning(
                "learner %s restored version %d, lost updates up to %d; continuing at %d",
                role,
                core.version,
                min_version,
                min_version + 1,
            )
            core.learner.version = min_version + 1
        bus = msg.open_bus(
            self.run_id, self.cfg.transport, role="member", connect=self.endpoints, credentials=self._credentials
        )
        try:
            ident = f"{role}-{uuid.uuid4().hex[:8]}"
            bus.declare_alive("learner", ident)
            weights_lock = threading.Lock()

            current: dict[str, Any] = {}

            def refresh() -> None:  # after an update: the newest weights, encoded when first asked for
                message = msg.encode_weights(role, core.version, core.learner.epsilon, core.learner.weights())
                with weights_lock:
                    current["message"], current["payload"] = message, None

            def payload() -> bytes:  # encoded once per update, for the publisher and the queryable alike
                with weights_lock:
                    if current["payload"] is None:
                        current["payload"] = encode(*current["message"])
                    return current["payload"]

            refresh()

            def on_reject(_key: str, _err: Exception) -> None:  # counted here; the bus logs the reason
                self.rejected += 1

            def on_fragment(m) -> None:
                try:
                    core.add_message(m)
                except CodecError as e:
                    self.rejected += 1
                    if first_of_each_decade(self.rejected):
                        log.warning("learner %s rejected message #%d: %s", role, self.rejected, e)

            bus.queryable(msg.weights_key(role), payload)
            weights_pub = bus.publisher(msg.weights_key(role))
            weights_pub.put_encoded(payload())

            def on_observations(m) -> None:
                core.add_part(m.arrays, m.meta)  # the bus checked the kind; the join checks the rest

            bus.subscribe(msg.traj_key(role), on_fragment, on_reject=on_reject)
            bus.subscribe(msg.OBS_ALL, on_observations, on_reject=on_reject)
            self._ready.set()
            t0, n_updates = time.perf_counter(), 0
            interval, last_put, unsent = self.cfg.runtime.weights_interval_s, time.monotonic(), False
            n_published = 1
            while not self._stop.is_set():
                metrics = core.train(timeout=0.5)
                if metrics is not None:
                    n_updates += 1
                    refresh()
                    unsent = True
                if unsent and time.monotonic() - last_put >= interval:  # runtime.weights_interval_s
                    weights_pub.put_encoded(payload())
                    last_put, unsent, n_published = time.monotonic(), False, n_published + 1
                if metrics is None:
                    continue
                metrics["updates_per_s"] = n_updates / (time.perf_counter() - t0)
                metrics["rejected"] = float(self.rejected)
                metrics["weights_published"] = float(n_published)
                bus.publish(msg.stats_key("learner", role), *msg.encode_scalars("learner", role, metrics))
            path = core.save()
            return {
                "role": role,
                "version": core.version,
                "checkpoint": str(path),
                "dropped": dict(core.dropped),
                "rejected": self.rejected,
                "accepted": core.accepted,
            }
        finally:
            bus.close()
