"""Transport benchmark: ~700 KB fragments (32 steps of 84x84x3 frames) between processes over the bus.

    csaot bench transport [--messages 400] [--pings 200] [--shared-memory]

Measures, with one hub (this process) and members in spawned processes, everything on loopback:
  worker→hub      a member publishes fragments, the hub's own subscriber decodes them (driver path);
  worker→learner  a member publishes, another member receives through the hub's router (traj path);
  latency         round trip: the worker sends a fragment, the learner answers with a small ack;
  raw zenoh       the same bytes with bare zenoh sessions (no codec), router+clients vs a peer mesh,
                  the measurement behind the topology choice in csaot_dist/transport/bus.py.
``--shared-memory`` turns zenoh's shared-memory transport on everywhere (``transport.shared_memory``;
off by default, docs/reliability.md: the soak), to compare the two side by side.
Throughput counts the encoded payload at the receiver, first to last arrival, encode and decode included.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import threading
import time
import uuid
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from csaot_dist.config import TransportConfig
from csaot_dist.env.truth import PRIVILEGED_DIM, TRUTH_DIM
from csaot_dist.fragment import TEACHER_DIM, Fragment
from csaot_dist.runtime.messages import fragment_message, open_bus, parse_fragment, stats_message
from csaot_dist.transport import Message, encode

if TYPE_CHECKING:
    from multiprocessing.synchronize import Event as MPEvent

# The raw transport on an open bus (its ping-pong keys are no part of a run's access rules); a run's
# secured bus is what `csaot bench fanin` and `csaot bench train` measure.
CFG = TransportConfig(insecure=True)
T, H, W = 32, 84, 84


def fragment(seq: int) -> Fragment:
    rng = np.random.default_rng(seq)

    def f32(*s: int) -> np.ndarray:
        return rng.standard_normal(s).astype(np.float32)

    return Fragment(
        role="navigation",
        worker_id="bench",
        seq=seq,
        frame=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        vec=f32(T, 3),
        extra=f32(T, 8),
        action=f32(T, 2),
        logprob=f32(T),
        logprob_pi=f32(T),
        value=f32(T),
        reward=f32(T),
        done=np.zeros(T, bool),
        terminated=np.zeros(T, bool),
        start=np.zeros(T, bool),
        h0=f32(128),
        c0=f32(128),
        bootstrap_value=f32(1),
        policy_version=np.zeros(T, np.int64),
        episode_id=np.zeros(T, np.int64),
        truth=f32(T, TRUTH_DIM),
        privileged=f32(T, PRIVILEGED_DIM),
        teacher=f32(T, TEACHER_DIM),
        teacher_drove=np.zeros(T, np.bool_),
        teacher_labelled=np.zeros(T, np.bool_),
        features=f32(T, 0),
        teacher_gap=f32(T),
    )


class Receiver:
    """Collects arrival times of N messages; parses each as a fragment, as a learner would."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.times: list[float] = []
        self.nbytes = 0
        self.done = threading.Event()

    def __call__(self, msg: Message) -> None:
        parse_fragment(msg)
        self.times.append(time.perf_counter())
        self.nbytes += msg.nbytes
        if len(self.times) == self.n:
            self.done.set()

    def result(self) -> dict[str, float]:
        span = self.times[-1] - self.times[0]
        per_msg = self.nbytes / len(self.times)
        return {"MB/s": (len(self.times) - 1) * per_msg / span / 1e6, "msgs/s": (len(self.times) - 1) / span}


def worker(run: str, cfg: TransportConfig, endpoints: list[str], n: int, pings: int, ready: MPEvent) -> None:
    with open_bus(run, cfg, role="member", connect=endpoints) as bus:
        pub = bus.publisher("traj/navigation")
        acks: list[float] = []
        got = threading.Event()

        def on_ack(m: Message) -> None:
            acks.append(time.perf_counter())
            got.set()

        bus.subscribe("stats/ack", on_ack)
        ready.wait(30)
        pub.wait_for_subscribers(10)
        frags = [fragment(i) for i in range(8)]
        for i in range(n):
            pub.put(*fragment_message(frags[i % 8]))
        time.sleep(1.0)  # let the throughput phase drain before pinging
        rtts = []
        for i in range(pings):
            got.clear()
            t0 = time.perf_counter()
            pub.put(*fragment_message(frags[i % 8]))
            if not got.wait(5):
                raise RuntimeError(f"ping {i} lost")
            rtts.append(acks[-1] - t0)
        bus.publish("stats/rtt", {"rtt": np.array(rtts)}, stats_message("worker", {})[1])


def learner(
    run: str, cfg: TransportConfig, endpoints: list[str], n: int, pings: int, out: mp.Queue, ready: MPEvent
) -> None:
    with open_bus(run, cfg, role="member", connect=endpoints) as bus:
        recv = Receiver(n)
        ack = bus.publisher("stats/ack")
        ack_payload = encode(*stats_message("learner", {"ok": True}))
        state = {"seen": 0}

        def on_frag(msg: Message) -> None:
            state["seen"] += 1
            if state["seen"] <= n:
                recv(msg)
            else:
                parse_fragment(msg)
                ack.put_encoded(ack_payload)

        bus.subscribe("traj/navigation", on_frag)
        ack.wait_for_subscribers(10)
        ready.set()
        recv.done.wait(120)
        out.put(recv.result())
        while state["seen"] < n + pings:
            time.sleep(0.05)
        time.sleep(0.5)


def bench_bus(n: int, pings: int, cfg: TransportConfig = CFG) -> dict[str, dict[str, float]]:
    ctx = mp.get_context("spawn")
    run = uuid.uuid4().hex[:8]
    results: dict[str, dict[str, float]] = {}
    with open_bus(run, cfg, role="hub") as hub:
        # worker → hub
        recv = Receiver(n)
        sub = hub.subscribe("traj/navigation", recv)
        ready = ctx.Event()
        ready.set()
        w = ctx.Process(target=worker, args=(run, cfg, hub.endpoints, n, 0, ready))
        w.start()
        recv.done.wait(120)
        results["worker→hub"] = recv.result()
        w.join(60)
        sub.close()
        # worker → learner through the hub's router, then ping-pong
        rtts: list[np.ndarray] = []
        hub.subscribe("stats/rtt", lambda m: rtts.append(m.arrays["rtt"]))
        out, ready = ctx.Queue(), ctx.Event()
        lp = ctx.Process(target=learner, args=(run, cfg, hub.endpoints, n, pings, out, ready))
        lp.start()
        w = ctx.Process(target=worker, args=(run, cfg, hub.endpoints, n, pings, ready))
        w.start()
        results["worker→learner (via hub)"] = out.get(timeout=180)
        w.join(120)
        lp.join(30)
        if not rtts:
            raise RuntimeError("no latency results came back")
        r = np.sort(rtts[0]) * 1e3
        results["round trip ms"] = {
            "p50": float(np.median(r)),
            "p90": float(r[int(0.9 * len(r))]),
            "p99": float(r[min(len(r) - 1, int(0.99 * len(r)))]),
        }
    return results


# ------------------------------------------------------------------ raw zenoh, topology comparison
def _zconf(mode: str, listen: list[str], connect: list[str], shm: bool) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/delay", "0")
    return c


def _free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _raw_sub(mode: str, hub_ep: str, n: int, shm: bool, out: mp.Queue, ready: MPEvent) -> None:
    listen = [_free_endpoint()] if mode == "peer" else []
    with zenoh.open(_zconf(mode, listen, [hub_ep], shm)) as s:
        times: list[float] = []
        done = threading.Event()

        def cb(sample: zenoh.Sample) -> None:
            sample.payload.to_bytes()
            times.append(time.perf_counter())
            if len(times) == n:
                done.set()

        s.declare_subscriber("bench/raw", cb)
        ready.set()
        done.wait(120)
        out.put((n - 1) / (times[-1] - times[0]))


def _raw_pub(mode: str, hub_ep: str, n: int, shm: bool, payload: bytes) -> None:
    listen = [_free_endpoint()] if mode == "peer" else []
    with zenoh.open(_zconf(mode, listen, [hub_ep], shm)) as s:
        pub = s.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # peers: give gossip time to open the direct link
        for _ in range(n):
            pub.put(payload)
        time.sleep(1.0)


def bench_raw(n: int, payload: bytes, shm: bool = False) -> dict[str, dict[str, float]]:
    ctx = mp.get_context("spawn")
    results = {}
    for hub_mode, member_mode in (("router", "client"), ("peer", "peer")):
        ep = _free_endpoint()
        with zenoh.open(_zconf(hub_mode, [ep], [], shm)):
            out, ready = ctx.Queue(), ctx.Event()
            sp = ctx.Process(target=_raw_sub, args=(member_mode, ep, n, shm, out, ready))
            sp.start()
            ready.wait(30)
            pp = ctx.Process(target=_raw_pub, args=(member_mode, ep, n, shm, payload))
            pp.start()
            rate = out.get(timeout=180)
            pp.join(30)
            sp.join(30)
        results[f"raw {hub_mode}+{member_mode}s"] = {"MB/s": rate * len(payload) / 1e6, "msgs/s": rate}
    return results


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench transport", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--messages", type=int, default=400, help="fragments per throughput measurement")
    ap.add_argument("--pings", type=int, default=200, help="round trips for the latency measurement")
    ap.add_argument("--shared-memory", action="store_true", help="zenoh's shared-memory transport on")
    args = ap.parse_args(argv)
    payload = encode(*fragment_message(fragment(0)))
    print(f"fragment: {T}x{H}x{W}x3 frames, {len(payload) / 1e3:.0f} KB encoded, shared memory {args.shared_memory}")
    cfg = TransportConfig(insecure=True, shared_memory=args.shared_memory)
    results = {**bench_bus(args.messages, args.pings, cfg), **bench_raw(args.messages, payload, args.shared_memory)}
    for name, r in results.items():
        print(f"{name:28s} " + "  ".join(f"{k} {v:8.1f}" for k, v in r.items()))


if __name__ == "__main__":
    main()
