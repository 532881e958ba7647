"""Supervision of a run's Ray actors: their names and ids, what the driver knows of their health, and one
restart routine for every kind.

Workers and learners are Ray actors with ``max_restarts=-1``: Ray brings a dead actor back, and the
supervisor calls ``run()`` on it again (a worker resumes with the current weights, a learner from its
checkpoint and never below the newest version it published). A worker silent for
``runtime.liveliness_timeout_s`` (or, before its first report, ``runtime.start_timeout_s``), or a learner
with no update while plenty of data flows to it, is killed so that Ray replaces it. The first report of a replacement logs how long the recovery took
(``perf/{worker|learner}_recovery_s``).
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from csaot_dist.runtime import messages as msg
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.runtime.records import worker_slot
from csaot_dist.transport.codec import CodecError
from csaot_dist.transport.errors import TransportError

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------- names and ids
def actor_prefix(run_id: str) -> str:
    """The name prefix of one driver incarnation's actors: a resumed driver must not collide with the
    actors of a killed one that Ray is still tearing down."""
    return f"csaot-{run_id[:8]}-{uuid.uuid4().hex[:4]}"


def actor_name(prefix: str, kind: str, ident: str | int) -> str:
    """``{prefix}-worker-3``, ``{prefix}-learner-navigation``."""
    return f"{prefix}-{kind}-{ident}"


def find_actor(run_id: str, kind: str, ident: str | int) -> Any:
    """The live actor ``kind``/``ident`` of run ``run_id`` (failure injection in the recovery bench and tests)."""
    import ray

    suffix = f"-{kind}-{ident}"
    (name,) = [a for a in ray.util.list_named_actors() if a.startswith(f"csaot-{run_id[:8]}") and a.endswith(suffix)]
    return ray.get_actor(name)


# ------------------------------------------------------------------------------------------- health
@dataclass
class Health:
    """What the driver knows of each component: last report, current incarnation, pending recoveries."""

    alive: dict[str, set[str]] = field(default_factory=lambda: {"worker": set(), "learner": set()})
    started_at: dict[int, float] = field(default_factory=dict)  # worker slot -> (re)start time
    last_seen: dict[int, float] = field(default_factory=dict)  # worker slot -> last steps report
    incarnation: dict[int, str] = field(default_factory=dict)  # worker slot -> worker id reporting
    failed_at: dict[str, tuple[float, str]] = field(default_factory=dict)  # "worker/3" -> (time, old id)
    learner_seen: dict[str, tuple[float, int]] = field(default_factory=dict)  # role -> (last report, env steps)

    def failed(self, component: str, old_ident: str = "") -> None:
        self.failed_at.setdefault(component, (time.monotonic(), old_ident))

    def recovered(self, component: str, ident: str, mon: Monitor) -> None:
        """First report of a replacement: log the time it took (a metric too)."""
        pending = self.failed_at.get(component)
        if pending is None or ident == pending[1]:
            return
        del self.failed_at[component]
        dt = time.monotonic() - pending[0]
        kind = component.split("/", 1)[0]
        log.warning("%s recovered in %.1fs", component, dt)
        mon.on_recovery(kind, dt)


def handle_stats(kind: str, m: Any, mon: Monitor, health: Health) -> None:
    """Feed one inbox item to the monitor and the health record; a malformed stats message is logged and
    skipped, but one of another wire schema ends the run: the driver could never count that member's
    steps, so the budget would never be reached (a study that updated the package mid-run replaced its
    workers for 20 min)."""
    if kind == "schema":
        key, err = m
        raise TransportError(
            f"a worker or learner of this run speaks another wire schema ({key}: {err}); every "
            "process of a run must run the same csaot_dist version: reinstall it on every node "
            "(or do not update it under a running job) and start the run again"
        )
    try:
        if kind == "episode":
            mon.on_episode(msg.decode_episode(m))
        elif kind == "steps":
            worker, seq, steps = msg.decode_steps(m)
            mon.on_steps(worker, seq, steps)
            slot = worker_slot(worker)
            health.last_seen[slot] = time.monotonic()
            health.incarnation[slot] = worker
            health.recovered(f"worker/{slot}", worker, mon)
        elif kind == "learner":
            role, metrics = msg.decode_scalars(m, "learner")
            mon.on_learner(role, metrics)
            health.learner_seen[role] = (time.monotonic(), mon.env_steps)
            health.recovered(f"learner/{role}", f"v{int(metrics.get('version', -1))}", mon)
        elif kind == "worker":
            mon.on_worker(*msg.decode_scalars(m, "worker"))
        elif kind == "alive":
            component, ident, is_alive = m
            if component in health.alive:
                (health.alive[component].add if is_alive else health.alive[component].discard)(ident)
    except CodecError as e:
        log.warning("driver rejected a %s stats message: %s", kind, e)


# ------------------------------------------------------------------------------------------ restarts
@dataclass
class Member:
    """One supervised actor and how to run it again."""

    component: str  # "worker/3", "learner/navigation"
    actor: Any
    incarnation: Callable[[], str]  # what its replacement's first report is told apart from
    run_kwargs: Callable[[], dict[str, Any]]  # arguments of its next run() (a learner's newest version)
    on_restart: str  # what a restart does, for the log line
    ref: Any = None  # its current run() call


class Supervisor:
    """The run's actors, restarted by one routine whatever their kind."""

    def __init__(self, health: Health) -> None:
        self.health = health
        self.members: dict[str, Member] = {}
        self.returned: dict[str, list[Any]] = {"worker": [], "learner": []}  # what each run() returned
        self.restarts = 0

    def start(self, member: Member) -> None:
        self.members[member.component] = member
        self._run(member)

    def _run(self, member: Member) -> None:
        member.ref = member.actor.run.remote(**member.run_kwargs())
        kind, _, ident = member.component.partition("/")
        if kind == "worker":
            self.health.started_at[int(ident)] = time.monotonic()

    def of_kind(self, kind: str) -> list[Member]:
        return [m for m in self.members.values() if m.component.startswith(f"{kind}/")]

    def restart_finished(self) -> None:
        """Call run() again on every member whose run() ended: it returned before the budget, or its
        actor died (Ray restarts the actor; this counts the failure once, not at every retry)."""
        import ray

        by_ref = {m.ref: m for m in self.members.values()}
        done, _ = ray.wait(list(by_ref), timeout=0, num_returns=len(by_ref))
        for ref in done:
            member = by_ref[ref]
            kind = member.component.split("/", 1)[0]
            new_failure = member.component not in self.health.failed_at  # not a retry while Ray restarts it
            try:
                self.returned[kind].append(ray.get(ref))
                log.warning("%s returned before the budget; starting it again", member.component)
            except ray.exceptions.RayError as e:
                if new_failure:
                    log.warning("%s failed (%s); %s", member.component, type(e).__name__, member.on_restart)
            if new_failure:
                self.restarts += 1
                self.health.failed(member.component, member.incarnation())
            self._run(member)

    def replace_silent(self, timeout_s: float, start_timeout_s: float, env_steps: int, plenty: int) -> None:
        """Kill (for Ray to replace) a worker silent for ``timeout_s`` since its last report (hung env, lost
        node) or, before its first, for ``start_timeout_s`` since it was (re)started (a new process imports
        torch and builds its envs first, which on a loaded machine took > 60 s and had every replacement
        killed in turn), and a learner that reported no update for ``timeout_s`` while ``plenty`` env steps
        arrived for it."""
        import ray

        now, h = time.monotonic(), self.health
        for m in self.of_kind("worker"):
            slot = int(m.component.split("/", 1)[1])
            started, seen = h.started_at[slot], h.last_seen.get(slot, -math.inf)
            reported = seen > started  # this incarnation has reported steps
            limit = timeout_s if reported else start_timeout_s
            if now - max(seen, started) > limit:
                what = "silent" if reported else "not started"
                log.warning("%s %s for %.0fs; replacing it", m.component, what, now - max(seen, started))
                ray.kill(m.actor, no_restart=False)
                h.started_at[slot] = now
        for m in self.of_kind("learner"):
            role = m.component.split("/", 1)[1]
            seen_t, seen_steps = h.learner_seen.setdefault(role, (now, env_steps))
            if now - seen_t > timeout_s and env_steps - seen_steps > plenty:
                log.warning(
                    "%s silent for %.0fs while %d env steps arrived; replacing it",
                    m.component,
                    now - seen_t,
                    env_steps - seen_steps,
                )
                ray.kill(m.actor, no_restart=False)
                h.learner_seen[role] = (now, env_steps)

    def kill_all(self) -> None:
        import ray

        for m in self.members.values():
            try:
                ray.kill(m.actor, no_restart=True)
            except Exception as e:  # already dead is fine; anything else is worth a line
                log.debug("kill actor %s: %s", m.component, e)
