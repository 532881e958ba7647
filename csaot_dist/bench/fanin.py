"""Fan-in on loopback: many simulated workers' messages against one learner (the scale table of docs/benchmarks.md).

    csaot bench fanin --workers 10 100 300 [--config configs/recommended/SharpLoop.yaml]
        [--steps-per-s 70] [--seconds 20] [--publishers 2]        # or: csaot bench fanin ...

The simulated check that ``docs/benchmarks.md`` ("Scale on paper") asks for where the paper figures
cannot be run for real. One real window of the config's sampler (every role's fragment of the same
env steps) is sent, re-labelled per simulated worker (its own worker id, window refs and sequence
numbers), exactly as ``RolloutWorker`` sends it (``runtime.messages.window_messages``: the
observations once on ``traj/obs/{worker}``, each role's stripped fragment on ``traj/{role}``), at the
rate one worker samples (``--steps-per-s`` env steps a second, ``fragment_length`` steps a window),
by ``--publishers`` processes, each one zenoh session, through a hub (the driver's role) to one
learner process. The learner runs the receive path of ``LearnerActor`` (``--role``'s fragments and
every worker's observations: decode, check, join, de-duplicate, queue); a thread empties its queue
without training (the update rate is ``csaot bench learner``'s figure). Per point it reports what was
offered and what the learner got, in messages and bytes a second, the CPU cores that the hub's and
the learner's processes spent, and every loss by reason.

All processes share this machine's cores, so a point where the learner falls behind says where a
learner's receive path saturates on one core at most; publishers that fall behind their schedule are
reported (the offered rate is what they sent, not what was asked).
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import multiprocessing as mp
import os
import queue
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    pass


def sample_window(cfg) -> list:
    """One env window of real fragments (one per role), from the config's own sampler."""
    from csaot_dist.runtime.sampler import Sampler

    sampler = Sampler(cfg, "wfanin-00000000", seed=0)
    try:
        return sampler.sample().windows[0]
    finally:
        sampler.close()


def _publisher(
    cfg_dict: dict,
    run_id: str,
    endpoints: list[str],
    creds: Any,
    window: list,
    first: int,
    count: int,
    rate: float,
    seconds: float,
    share: bool,
    out: mp.Queue,
) -> None:
    """``count`` simulated workers, each sending one window every 1/rate s for ``seconds``."""
    import numpy as np

    from csaot_dist.config import config_from_dict
    from csaot_dist.runtime.messages import open_bus, window_messages
    from csaot_dist.runtime.records import new_worker_id

    cfg = config_from_dict(cfg_dict)
    bus = open_bus(run_id, cfg.transport, role="member", connect=endpoints, credentials=creds)
    rng = np.random.default_rng(first)
    ids = [new_worker_id(first + i) for i in range(count)]
    t0 = time.monotonic() + 1.0  # all processes connected before the schedule starts
    heap = [(t0 + float(rng.uniform(0, 1 / rate)), i, 0) for i in range(count)]  # random phases
    heapq.heapify(heap)
    sent = {"messages": 0, "bytes": 0, "windows": 0, "late_s": 0.0}
    try:
        while heap:
            due, i, ref = heapq.heappop(heap)
            if due > t0 + seconds:
                continue
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                sent["late_s"] = max(sent["late_s"], -wait)
            frags = [dataclasses.replace(f, worker_id=ids[i], seq=ref) for f in window]
            for key, arrays, meta in window_messages(frags, ref, share=share):
                sent["bytes"] += bus.publish(key, arrays, meta)
                sent["messages"] += 1
            sent["windows"] += 1
            heapq.heappush(heap, (due + 1 / rate, i, ref + 1))
        sent["elapsed_s"] = time.monotonic() - t0
        out.put(sent)
    finally:
        bus.close()


def _learner(
    cfg_dict: dict,
    role: str,
    run_id: str,
    endpoints: list[str],
    creds: Any,
    ready: Any,
    stop: Any,
    progress: Any,
    out: mp.Queue,
) -> None:
    """``LearnerActor``'s receive path, its queue emptied by a thread instead of PPO updates;
    ``progress``: fragments accepted or dropped so far, for the caller to wait on."""
    from csaot_dist.config import config_from_dict
    from csaot_dist.runtime.learner import RoleTrainer
    from csaot_dist.runtime.messages import OBS_ALL, open_bus, traj_key

    cfg = config_from_dict(cfg_dict)
    core = RoleTrainer(cfg, role, run_id, seed=0, resume=False)
    bus = open_bus(run_id, cfg.transport, role="member", connect=endpoints, credentials=creds)
    done = threading.Event()

    def drain() -> None:
        while not done.is_set():
            try:
                core.queue.get(timeout=0.1)
            except queue.Empty:
                pass
            progress.value = core.accepted + sum(core.dropped.values())

    thread = threading.Thread(target=drain, daemon=True)
    thread.start()
    # As LearnerActor: the bus counts what it rejects; what add_message and add_part return (why they
    # refused a message) the trainer counts itself.
    bus.subscribe(traj_key(role), core.add_message)
    bus.subscribe(OBS_ALL, lambda m: core.add_part(m.arrays, m.meta))
    ready.set()
    cpu0 = time.process_time()
    stop.wait()
    cpu = time.process_time() - cpu0
    done.set()
    thread.join(timeout=5)
    stats = bus.counts
    out.put(
        {
            "accepted": core.accepted,
            "dropped": dict(core.dropped),
            "rejected": sum(stats.rejected.values()) + sum(stats.handler_errors.values()),
            "messages": stats.messages_received,
            "bytes": stats.bytes_received,
            "cpu_s": cpu,
            "waiting": sum(len(v) for v in core.windows._waiting.values()),
        }
    )
    bus.close()


def _result(q: mp.Queue, procs: list, timeout: float) -> dict:
    """The next result from ``q``, failing at once (with the exit code) if the processes all ended without one."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return q.get(timeout=0.5)
        except queue.Empty:
            if not any(p.is_alive() for p in procs):
                codes = [p.exitcode for p in procs]
                raise RuntimeError(
                    f"a bench process exited (codes {codes}) without its result; see its traceback above"
                ) from None
            if time.monotonic() > deadline:
                raise RuntimeError(f"no result within {timeout:.0f} s") from None


def run_point(
    cfg,
    window: list,
    workers: int,
    steps_per_s: float,
    seconds: float,
    publishers: int,
    role: str = "navigation",
    settle_s: float = 30.0,
) -> dict[str, Any]:
    """One point: ``workers`` simulated workers for ``seconds``; waits (up to ``settle_s``) until the
    learner has everything that was sent before it reads the counters."""
    from csaot_dist.runtime.messages import open_bus

    ctx = mp.get_context("spawn")
    run_id = uuid.uuid4().hex
    cfg_dict = cfg.model_dump(mode="json")
    hub = open_bus(run_id, cfg.transport, role="hub")  # transport.listen: loopback, a free port by default

    def creds(kind: str) -> Any:  # the run's credentials, as the driver gives them (None: an open bus)
        return hub.secrets.credentials(kind) if hub.secrets is not None else None

    q_learner, q_pub = ctx.Queue(), ctx.Queue()
    ready, stop = ctx.Event(), ctx.Event()
    progress = ctx.Value("q", 0)
    learner = ctx.Process(
        target=_learner,
        args=(cfg_dict, role, run_id, hub.endpoints, creds("learner"), ready, stop, progress, q_learner),
    )
    learner.start()
    try:
        deadline = time.monotonic() + 120
        while not ready.wait(0.2):
            if not learner.is_alive():
                raise RuntimeError(f"the learner process exited (code {learner.exitcode}) before it was ready")
            if time.monotonic() > deadline:
                raise RuntimeError("the learner process did not come up within 120 s")
        rate = steps_per_s / cfg.runtime.fragment_length  # windows a second per simulated worker
        share = cfg.runtime.share_observations
        per = [workers // publishers + (i < workers % publishers) for i in range(publishers)]
        procs, first = [], 0
        hub_cpu0, t0 = time.process_time(), time.monotonic()
        for count in per:
            if count:
                procs.append(
                    ctx.Process(
                        target=_publisher,
                        args=(
                            cfg_dict,
                            run_id,
                            hub.endpoints,
                            creds("worker"),
                            window,
                            first,
                            count,
                            rate,
                            seconds,
                            share,
                            q_pub,
                        ),
                    )
                )
                procs[-1].start()
                first += count
        sent = [_result(q_pub, procs, seconds + 300) for _ in procs]
        for p in procs:
            p.join(timeout=60)
        offered_s = max(s["elapsed_s"] for s in sent)
        windows = sum(s["windows"] for s in sent)
        expected = windows  # one fragment of ``role`` per window, whichever way it travels
        # A condition, not a clock: until every sent fragment is accepted or dropped (counted), or
        # nothing has moved for 3 s (then the rest is lost in transit: reported), bounded by settle_s.
        deadline, last, still = time.monotonic() + settle_s, -1, time.monotonic()
        while progress.value < expected and time.monotonic() < deadline and learner.is_alive():
            if progress.value != last:
                last, still = progress.value, time.monotonic()
            elif time.monotonic() - still > 3.0:
                break
            time.sleep(0.1)
        hub_cpu = time.process_time() - hub_cpu0
        stop.set()
        got = _result(q_learner, [learner], 120)
        learner.join(timeout=60)
    finally:
        stop.set()
        if learner.is_alive():
            learner.terminate()
        hub.close()
    n_msgs = sum(s["messages"] for s in sent)
    n_bytes = sum(s["bytes"] for s in sent)
    wall = time.monotonic() - t0
    return {
        "workers": workers,
        "offered_msgs_per_s": n_msgs / offered_s,
        "offered_bytes_per_s": n_bytes / offered_s,
        "offered_windows": windows,
        "expected_fragments": expected,
        "accepted": got["accepted"],
        "learner_msgs_per_s": got["messages"] / offered_s,
        "learner_bytes_per_s": got["bytes"] / offered_s,
        "learner_cores": got["cpu_s"] / wall,
        "hub_cores": hub_cpu / wall,
        "learner_us_per_msg": 1e6 * got["cpu_s"] / max(1, got["messages"]),
        "lost": expected - got["accepted"],
        "dropped": got["dropped"],
        "rejected": got["rejected"],
        "unjoined_waiting": got["waiting"],
        "publisher_late_s": max(s["late_s"] for s in sent),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(
        prog="csaot bench fanin", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--workers", type=int, nargs="+", default=[10, 100, 300])
    ap.add_argument("--config", default="configs/recommended/SharpLoop.yaml")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override KEY=VALUE")
    ap.add_argument("--steps-per-s", type=float, default=70.0, help="env steps a second per simulated worker")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--publishers", type=int, default=2, help="publisher processes (one zenoh session each)")
    ap.add_argument("--role", default="navigation")
    args = ap.parse_args(argv)

    from csaot_dist.config import load_config

    tmp = tempfile.mkdtemp(prefix="csaot-fanin-")
    cfg = load_config(args.config, [*args.sets, f"runtime.checkpoint_dir={tmp}"])
    window = sample_window(cfg)
    rows = [run_point(cfg, window, n, args.steps_per_s, args.seconds, args.publishers, args.role) for n in args.workers]
    print(
        f"\n{Path(args.config).name}, {args.steps_per_s:.0f} env steps/s per simulated worker, "
        f"{cfg.runtime.fragment_length}-step windows, {args.publishers} publisher processes, "
        f"learner role {args.role}, {args.seconds:.0f} s per point, {os.cpu_count()} cores\n"
    )
    print(
        "| simulated workers | into the hub (msg/s, MB/s) | into the learner (msg/s, MB/s) | learner CPU "
        "(cores; µs/msg) | hub CPU (cores) | fragments lost (of sent) | publishers late by |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        drops = ", ".join(f"{k} {v}" for k, v in r["dropped"].items() if v)
        print(
            f"| {r['workers']} | {r['offered_msgs_per_s']:,.0f}, {r['offered_bytes_per_s'] / 1e6:.2f} | "
            f"{r['learner_msgs_per_s']:,.0f}, {r['learner_bytes_per_s'] / 1e6:.2f} | "
            f"{r['learner_cores']:.2f}; {r['learner_us_per_msg']:.0f} | {r['hub_cores']:.2f} | "
            f"{r['lost']} of {r['expected_fragments']}{f' ({drops})' if drops else ''} | "
            f"{r['publisher_late_s']:.2f} s |"
        )
    return rows


if __name__ == "__main__":
    main()
