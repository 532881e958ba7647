"""Learning room: a bounded fragment queue in front of one role's PPO learner, plus checkpoints.

Transport-free, so the serial runner and the Ray learner actor share it. Admission rules:
duplicates (same worker incarnation and sequence number) are dropped, fragments more than
``max_policy_lag`` versions behind are dropped, and a full queue makes the producer wait up to
``put_timeout`` before the fragment is dropped; every drop is counted by reason, never silent.
Fragments that travelled without their window's observations (``fragment.stripped_payload``) wait in a
``WindowJoin`` for them (or the observations for the fragment: the two use different keys); the
oldest of too many waiting is evicted and counted (``unjoined``).
Checkpoints are written atomically (temp file + rename) every ``checkpoint_every`` updates.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from csaot_dist.config import Config
from csaot_dist.fragment import Fragment, FragmentError, Payload, join, window_key
from csaot_dist.ppo import PPOLearner
from csaot_dist.runtime.messages import parse_fragment
from csaot_dist.runtime.records import process_rss_mb
from csaot_dist.throttle import first_of_each_decade
from csaot_dist.transport.codec import Message

log = logging.getLogger(__name__)

_DEDUP_WINDOW = 100_000  # (worker, seq) pairs remembered


class WindowJoin:
    """Pairs stripped fragments with their window's observations, whichever arrives first.

    Thread-safe (zenoh delivers the two keys' messages on its own threads). At most ``capacity`` of
    each kind wait; beyond that the oldest is evicted and ``on_evict`` is called, so a lost partner (a
    worker that died between its two messages, a learner that subscribed late) costs a count, never
    unbounded memory."""

    def __init__(self, capacity: int, on_evict: Callable[[], object]) -> None:
        self.capacity, self.on_evict = capacity, on_evict
        self._waiting: dict[str, OrderedDict[tuple[str, int], Payload]] = {
            "fragment": OrderedDict(),
            "observations": OrderedDict(),
        }
        self._lock = threading.Lock()

    def waiting(self) -> int:
        with self._lock:
            return sum(len(w) for w in self._waiting.values())

    def offer(self, arrays: dict[str, np.ndarray], meta: dict[str, str]) -> Fragment | None:
        """The joined fragment once both halves are here, else None; FragmentError for a bad half."""
        kind = meta.get("kind")
        if kind not in self._waiting:
            raise FragmentError(f"expected a stripped fragment or observations, got kind {kind!r}")
        key = window_key(meta)
        other = "observations" if kind == "fragment" else "fragment"
        evicted = 0
        with self._lock:
            partner = self._waiting[other].pop(key, None)
            if partner is None:
                mine = self._waiting[kind]
                if key in mine:
                    raise FragmentError(f"a second {kind} message for window {key}")
                mine[key] = (arrays, meta)
                while len(mine) > self.capacity:
                    mine.popitem(last=False)
                    evicted += 1
        for _ in range(evicted):
            self.on_evict()
        if partner is None:
            return None
        own, obs = ((arrays, meta), partner) if kind == "fragment" else (partner, (arrays, meta))
        return join(own, obs)


def checkpoint_path(cfg: Config, run_id: str, role: str) -> Path:
    return Path(cfg.runtime.checkpoint_dir) / run_id / f"{role}.pt"


class RoleTrainer:
    """One role's learning, without transport: fragments in (validated once, de-duplicated, too-stale ones
    dropped, a bounded queue), ``PPOLearner`` updates out, checkpoints. Serial mode runs it in the
    driver's process; ``actors.LearnerActor`` runs it on the bus. (``ppo.PPOLearner`` is the algorithm.)"""

    def __init__(
        self,
        cfg: Config,
        role: str,
        run_id: str,
        seed: int,
        *,
        resume: bool = True,
        put_timeout: float = 1.0,
        started_at: float | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        """``started_at``: when the run's wall-clock budget began (``clock()``'s scale: the driver's, so that a
        learner started later or restarted anneals by the same clock; None: now)."""
        self.cfg = cfg
        self.clock = clock
        self.started_at = clock() if started_at is None else started_at
        self.role = role
        self.ckpt = checkpoint_path(cfg, run_id, role)
        if resume and self.ckpt.is_file():
            self.learner = PPOLearner.load(self.ckpt, cfg)
            log.info("learner %s resumed from %s at version %d", role, self.ckpt, self.learner.version)
        else:
            self.learner = PPOLearner(role, cfg, seed=seed)
        self.queue: queue.Queue[Fragment] = queue.Queue(maxsize=cfg.runtime.learner_queue)
        self.put_timeout = put_timeout
        self.dropped = {"stale": 0, "duplicate": 0, "queue_full": 0, "invalid": 0, "unjoined": 0}
        self.accepted = 0
        self.updates_since_ckpt = 0
        self._seen: OrderedDict[tuple[str, int], None] = OrderedDict()
        self._lock = threading.Lock()
        self.lags: deque[int] = deque(maxlen=10_000)
        self._partial: list[Fragment] = []
        self.update_time_s = 0.0
        self.windows = WindowJoin(4 * cfg.runtime.learner_queue, lambda: self._drop("unjoined"))

    @property
    def version(self) -> int:
        return self.learner.version

    def _stale(self, frag: Fragment) -> bool:
        return self.learner.version - int(frag.policy_version.min()) > self.cfg.runtime.max_policy_lag

    def _invalid(self, err: Exception, source: str) -> str:
        reason = self._drop("invalid")
        if first_of_each_decade(self.dropped["invalid"]):
            log.warning("learner %s rejected fragment #%d from %s: %s", self.role, self.dropped["invalid"], source, err)
        return reason

    def add_message(self, m: Message) -> str | None:
        """A message heard on ``traj/{role}``: a stripped fragment (``obs_ref``: waits for its window's
        observations) or a whole one. Raises ``CodecError`` for a whole one that does not decode."""
        if "obs_ref" in m.meta:
            return self.add_part(m.arrays, m.meta)
        return self.add(parse_fragment(m))

    def add_part(self, arrays: dict[str, np.ndarray], meta: dict[str, str]) -> str | None:
        """Offer half of a fragment sent as two messages (a stripped fragment or its window's
        observations); the whole one goes through ``add`` once both are here. None: queued or waiting."""
        try:
            frag = self.windows.offer(arrays, meta)
        except FragmentError as e:
            return self._invalid(e, str(meta.get("worker_id", "?"))[:100])
        return None if frag is None else self.add(frag)

    def add(self, frag: Fragment) -> str | None:
        """Offer a fragment; returns None when queued, else the drop reason (also counted). Every
        fragment a learner trains on comes through here (from the wire, joined, or from serial mode's
        sampler), and this is where it is validated, once: dtypes, shapes, finite values and the sizes
        of this role's networks."""
        agent, feature_dim = self.learner.agent, self.learner.feature_dim
        try:
            frag.validate(
                role=self.role,
                action_dim=agent.action_dim,
                extra_dim=agent.extra_dim,
                state_dim=agent.state_dim,
                frame_shape=(*self.cfg.env.frame_size, 3),
            )
            # A learner with a trained encoder refuses features in its batch, with the reason.
            if frag.features.shape[1] and feature_dim and frag.features.shape[1] != feature_dim:
                raise FragmentError(
                    f"features: expected [T, {feature_dim}] (this learner's frozen encoder), got {frag.features.shape}"
                )
        except FragmentError as e:
            return self._invalid(e, frag.worker_id)
        key = (frag.worker_id, frag.seq)
        with self._lock:
            duplicate = key in self._seen
            if not duplicate:
                self._seen[key] = None
                while len(self._seen) > _DEDUP_WINDOW:
                    self._seen.popitem(last=False)
        if duplicate:  # _drop takes the lock itself
            return self._drop("duplicate")
        if self._stale(frag):
            return self._drop("stale")
        try:
            self.queue.put(frag, timeout=self.put_timeout)
        except queue.Full:
            return self._drop("queue_full")
        self.accepted += 1
        return None

    def _drop(self, reason: str) -> str:
        with self._lock:
            self.dropped[reason] += 1
        return reason

    def ready(self) -> bool:
        return len(self._partial) + self.queue.qsize() >= self.cfg.ppo.batch_fragments

    def train(self, timeout: float | None = None) -> dict[str, float] | None:
        """Take one batch (waiting up to ``timeout``), drop what went stale while queued, update."""
        batch, self._partial = self._partial, []
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(batch) < self.cfg.ppo.batch_fragments:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                frag = (
                    self.queue.get(timeout=remaining) if remaining is None or remaining > 0 else self.queue.get_nowait()
                )
            except queue.Empty:
                break
            if self._stale(frag):
                self._drop("stale")
                continue
            batch.append(frag)
        if len(batch) < self.cfg.ppo.batch_fragments:
            # Not enough yet: keep them here (putting them back could block on a queue refilled meanwhile).
            self._partial = batch
            return None
        lags = [self.learner.version - int(v) for f in batch for v in np.unique(f.policy_version)]
        self.lags.extend(lags)
        wall = self.cfg.runtime.budget.wall_time_s
        if self.cfg.ppo.lr_decay_clock and wall is not None:  # the config refuses the clock without a wall budget
            self.learner.clock_progress = (self.clock() - self.started_at) / wall
        t = time.perf_counter()
        metrics = self.learner.update(batch)
        dt = time.perf_counter() - t
        self.update_time_s += dt
        metrics = dict(metrics)
        metrics.update(
            {
                "version": float(self.learner.version),
                "update_s": dt,
                "queue": float(self.queue.qsize()),
                "policy_lag_median": float(np.median(lags)),
                "policy_lag_max": float(max(lags)),
                "accepted": float(self.accepted),
                **{f"dropped_{k}": float(v) for k, v in self.dropped.items()},
                "rss_mb": process_rss_mb(),
            }
        )
        self.updates_since_ckpt += 1
        if self.updates_since_ckpt >= self.cfg.runtime.checkpoint_every:
            self.save()
        return metrics

    def save(self) -> Path:
        self.ckpt.parent.mkdir(parents=True, exist_ok=True)
        self.learner.save(self.ckpt)
        self.updates_since_ckpt = 0
        return self.ckpt
