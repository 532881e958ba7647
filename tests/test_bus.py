"""Bus over real zenoh on 127.0.0.1: every hub listens on a fresh free port (port 0 resolved). The buses
are opened as the runtime opens them (``messages.open_bus``: this build's wire schema, each key's kind)."""

from __future__ import annotations

import json
import multiprocessing as mp
import pickle
import socket
import subprocess
import sys
import textwrap
import time
import uuid
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from conftest import wait_until
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_codec import make_fragment  # noqa: E402  (tests/ is on sys.path under pytest)

from csaot_dist.config import TransportConfig
from csaot_dist.fragment import SCHEMA_VERSION
from csaot_dist.runtime.messages import (
    fragment_message,
    open_bus,
    parse_fragment,
    parse_weights,
    stats_message,
    traj_key,
    weights_key,
    weights_message,
)
from csaot_dist.transport import Bus, Message, TransportError, encode

# The transport's own behaviour, on an open bus: who may join a run's bus and what each member may do
# there (the default) is tests/test_security.py.
CFG = TransportConfig(max_payload_bytes=16 * 1024 * 1024, insecure=True)


@pytest.fixture
def run_id() -> str:
    return uuid.uuid4().hex[:12]


@pytest.fixture
def hub(run_id: str) -> Iterator[Bus]:
    with open_bus(run_id, CFG, role="hub") as b:
        yield b


@pytest.fixture
def member(hub: Bus) -> Iterator[Bus]:
    with open_bus(hub.run_id, CFG, role="member", connect=hub.endpoints) as b:
        yield b


def raw_session(hub: Bus) -> zenoh.Session:
    """A plain zenoh client, i.e. a sender that does not go through our codec (hostile or buggy)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(hub.endpoints))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def test_defaults_are_loopback_and_multicast_off(hub: Bus, member: Bus) -> None:
    assert hub.endpoints and all(ep.startswith("tcp/127.0.0.1:") and not ep.endswith(":0") for ep in hub.endpoints)
    for bus, mode in ((hub, "router"), (member, "client")):
        assert bus.config_value("mode") == mode
        assert bus.config_value("scouting/multicast/enabled") is False
        eps = bus.config_value("listen/endpoints") + bus.config_value("connect/endpoints")
        assert eps and all(ep.startswith("tcp/127.0.0.1:") for ep in eps), eps
    assert member.config_value("listen/endpoints") == []


def test_pubsub_5mb_fragment_same_process(hub: Bus, member: Bus) -> None:
    got: list[Message] = []
    hub.subscribe(traj_key("navigation"), got.append)
    frag = make_fragment(T=64, hw=(84, 96), seed=1)  # 64*84*96*3 B = 1.5 MB of frames ...
    frag.frame = np.random.default_rng(2).integers(0, 256, (64, 160, 160, 3), dtype=np.uint8)  # ... now 4.9 MB
    pub = member.publisher(traj_key("navigation"))
    assert pub.wait_for_subscribers(5)
    sent = pub.put(*fragment_message(frag))
    assert sent > 4_900_000
    assert wait_until(lambda: len(got) == 1)
    back = parse_fragment(got[0])
    np.testing.assert_array_equal(back.frame, frag.frame)
    assert got[0].key == "traj/navigation" and got[0].nbytes == sent
    assert member.counts.bytes_sent == sent and hub.counts.bytes_received == sent and hub.counts.messages_received == 1


def _child_member(run_id: str, endpoints: list[str], q: mp.Queue, cfg: TransportConfig = CFG) -> None:
    """Runs in a spawned process: a late-joining worker that fetches weights, then ships a fragment."""
    with open_bus(run_id, cfg, role="member", connect=endpoints) as bus:
        w = parse_weights(bus.get(weights_key("navigation"), timeout=5))
        frag = make_fragment(T=32, hw=(128, 128), seed=w.version)  # 1.5 MB ...
        frag.frame = np.random.default_rng(w.version).integers(0, 256, (32, 236, 236, 3), dtype=np.uint8)  # 5.3 MB
        pub = bus.publisher(traj_key("navigation"))
        if not pub.wait_for_subscribers(5):
            q.put("no subscriber")
            return
        q.put(pub.put(*fragment_message(frag)))
        bus.declare_alive("worker", "child")
        q.get(timeout=10)  # parent says done


def test_member_in_another_process(hub: Bus) -> None:
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    got: list[Message] = []
    hub.queryable(weights_key("navigation"), lambda: weights_message("navigation", 42, 0.5, {"w": np.ones(4)}))
    hub.subscribe(traj_key("navigation"), got.append)
    child = ctx.Process(target=_child_member, args=(hub.run_id, hub.endpoints, q))
    child.start()
    try:
        sent = q.get(timeout=30)
        assert isinstance(sent, int) and sent > 5_000_000, sent
        assert wait_until(lambda: len(got) == 1, 10)
        frag = parse_fragment(got[0])
        assert frag.seq == 42 and frag.frame.shape == (32, 236, 236, 3)
        expect = np.random.default_rng(42).integers(0, 256, (32, 236, 236, 3), dtype=np.uint8)
        np.testing.assert_array_equal(frag.frame, expect)
        assert wait_until(lambda: ("worker", "child") in hub.alive())
        q.put("done")
        child.join(15)
        assert child.exitcode == 0
        assert wait_until(lambda: ("worker", "child") not in hub.alive())  # token gone with the process
    finally:
        if child.is_alive():
            child.kill()
            child.join()


def _zenoh_shm_mappings() -> set[str]:
    """The zenoh shared-memory segments (/dev/shm/*.zenoh) this process has mapped."""
    with open("/proc/self/maps") as f:
        return {line.split()[-1] for line in f if line.rstrip().endswith(".zenoh")}


@pytest.mark.parametrize("shared_memory", [False, True])
def test_shared_memory_off_by_default(run_id: str, shared_memory: bool) -> None:
    """zenoh maps each sender's 16 MiB pool into every receiver and keeps it after the sender is gone
    (eclipse-zenoh/zenoh#2787): ~20 MiB per replaced worker in every learner (the soak). Off by default,
    no sender's segment is ever mapped here; on, the hub maps the child's."""
    cfg = CFG if not shared_memory else CFG.model_copy(update={"shared_memory": True})
    before = _zenoh_shm_mappings()
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    got: list[Message] = []
    with open_bus(run_id, cfg, role="hub") as hub:
        hub.queryable(weights_key("navigation"), lambda: weights_message("navigation", 1, 0.5, {"w": np.ones(4)}))
        hub.subscribe(traj_key("navigation"), got.append)
        child = ctx.Process(target=_child_member, args=(run_id, hub.endpoints, q, cfg))
        child.start()
        try:
            assert isinstance(q.get(timeout=30), int)
            assert wait_until(lambda: len(got) == 1, 10)
            q.put("done")
            child.join(15)
        finally:
            if child.is_alive():
                child.kill()
                child.join()
        mapped = _zenoh_shm_mappings() - before
    assert bool(mapped) == shared_memory, mapped


def test_queryable_serves_late_joiner(hub: Bus, member: Bus) -> None:
    current = {"v": 3}
    member.queryable(
        weights_key("detection"),
        lambda: weights_message("detection", current["v"], 0.9, {"w": np.full(2, float(current["v"]))}),
    )
    with open_bus(hub.run_id, CFG, role="member", connect=hub.endpoints) as late:
        assert wait_until(lambda: late.get(weights_key("detection"), 1.0) is not None)
        current["v"] = 7
        w = parse_weights(late.get(weights_key("detection"), 2.0))
        assert w.version == 7 and w.tensors["w"].tolist() == [7.0, 7.0]
        t0 = time.monotonic()
        # No queryable: answered at once, not at the timeout (30 s; half of it tells the two apart on any machine).
        assert late.get(weights_key("nobody"), 30.0) is None
        assert time.monotonic() - t0 < 15.0


def test_queryable_nothing_yet_and_failing_provider(hub: Bus, member: Bus) -> None:
    member.queryable(weights_key("movement"), lambda: None)
    member.queryable(weights_key("obstacle"), lambda: 1 / 0)
    time.sleep(0.1)
    assert hub.get(weights_key("movement"), 1.0) is None
    t0 = time.monotonic()
    assert hub.get(weights_key("obstacle"), 30.0) is None
    assert time.monotonic() - t0 < 15.0  # the error reply ends the query, not the 30-s timeout
    assert member.counts.handler_errors == {"weights/obstacle": 1}  # logged with its traceback, and counted


def test_liveliness_appears_and_disappears(hub: Bus) -> None:
    events: list[tuple[str, str, bool]] = []
    with open_bus(hub.run_id, CFG, role="member", connect=hub.endpoints) as early:
        early.declare_alive("learner", "navigation")
        hub.watch_alive(lambda c, i, alive: events.append((c, i, alive)))  # history: sees the early token
        m = open_bus(hub.run_id, CFG, role="member", connect=hub.endpoints)
        m.declare_alive("worker", "3")
        assert wait_until(lambda: {("learner", "navigation"), ("worker", "3")} <= set(e[:2] for e in events))
        assert hub.alive() == {("learner", "navigation"), ("worker", "3")}
        m.close()
        m.close()  # idempotent
        assert wait_until(lambda: ("worker", "3", False) in events)
        assert hub.alive() == {("learner", "navigation")}
        with pytest.raises(TransportError, match="closed"):
            m.publish("stats/x", {}, {"schema": SCHEMA_VERSION, "kind": "stats"})


_bad_payloads = [
    b"",
    b"not safetensors at all",
    b"\x00" * 7,
    (1 << 60).to_bytes(8, "little") + b"{}",
    encode({"x": np.zeros(3, np.float32)}, {"schema": "0", "kind": "fragment"}),  # foreign schema
    encode(*weights_message("navigation", 1, 0.1, {"w": np.ones(2)})),  # wrong kind for a traj key
]


def test_malformed_rejected_counted_and_receiver_keeps_going(hub: Bus, member: Bus) -> None:
    got: list[Message] = []
    rejects: list[tuple[str, Exception]] = []
    hub.subscribe(traj_key("navigation"), got.append, on_reject=lambda k, e: rejects.append((k, e)))
    valid = encode(*fragment_message(make_fragment()))
    truncated, oversized = valid[: len(valid) // 2], valid + b"\x00" * CFG.max_payload_bytes
    flipped = bytearray(valid)
    flipped[12] ^= 0xFF  # inside the JSON header
    bad = [*_bad_payloads, truncated, bytes(flipped), oversized]
    with raw_session(hub) as raw:
        pub = raw.declare_publisher(
            f"csaot/{hub.run_id}/traj/navigation", congestion_control=zenoh.CongestionControl.BLOCK
        )
        assert wait_until(lambda: pub.matching_status)
        for payload in bad:
            pub.put(valid)
            pub.put(payload)
        pub.put(valid)
        assert wait_until(lambda: len(got) == len(bad) + 1)
    assert wait_until(lambda: hub.counts.rejected == {"traj/navigation": len(bad)})
    assert len(rejects) == len(bad) and all(k == f"csaot/{hub.run_id}/traj/navigation" for k, _ in rejects)
    assert any("exceeds the limit" in str(e) for _, e in rejects)
    # Another wire schema is told apart from damage: its sender runs another version of the package.
    from csaot_dist.transport.codec import SchemaMismatch

    assert [str(e) for _, e in rejects if isinstance(e, SchemaMismatch)] == [
        f"unsupported schema '0' (this build speaks {SCHEMA_VERSION!r})"
    ]
    assert all(parse_fragment(m).seq == 0 for m in got)
    assert not hub.counts.handler_errors  # rejections are not handler errors


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payloads=st.lists(st.binary(max_size=2048), min_size=20, max_size=60))
def test_fuzzed_messages_into_live_subscriber(hub: Bus, payloads: list[bytes]) -> None:
    got: list[Message] = []
    sub = hub.subscribe(f"stats/fuzz{uuid.uuid4().hex[:6]}", got.append)
    with raw_session(hub) as raw:
        pub = raw.declare_publisher(f"csaot/{hub.run_id}/{sub.key}", congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status)
        for p in payloads:
            pub.put(p)
        pub.put(encode(*stats_message("fuzz", {"done": True})))  # delivery is ordered: this one comes last
        assert wait_until(lambda: len(got) == 1)
    assert sub.rejected == len(payloads) and sub.received == 1
    sub.close()


def test_handler_errors_are_surfaced_not_swallowed(hub: Bus, member: Bus, caplog) -> None:
    seen: list[int] = []

    def handler(msg: Message) -> None:
        seen.append(1)
        if len(seen) == 1:
            raise RuntimeError("learner bug")

    sub = hub.subscribe("stats/worker", handler)
    pub = member.publisher("stats/worker")
    assert pub.wait_for_subscribers(5)
    for _ in range(3):
        pub.put(*stats_message("w", {"el": 1}))
    assert wait_until(lambda: len(seen) == 3)  # the subscription survives its handler's exception
    assert hub.counts.handler_errors == {"stats/worker": 1} and sub.received == 3
    assert any(r.exc_info and "learner bug" in str(r.exc_info[1]) for r in caplog.records)  # logged, traceback kept


def test_two_runs_do_not_mix(hub: Bus) -> None:
    got_a: list[Message] = []
    got_b: list[Message] = []
    with (
        open_bus(hub.run_id, CFG, role="member", connect=hub.endpoints) as a,
        open_bus("other-run", CFG, role="member", connect=hub.endpoints) as b,
    ):
        a.subscribe("stats/**", got_a.append)
        b.subscribe("stats/**", got_b.append)
        pa, pb = a.publisher("stats/w"), b.publisher("stats/w")
        assert pa.wait_for_subscribers(5) and pb.wait_for_subscribers(5)
        pa.put(*stats_message("a", {"run": "a"}))
        pb.put(*stats_message("b", {"run": "b"}))
        assert wait_until(lambda: len(got_a) == 1 and len(got_b) == 1)
        time.sleep(0.2)
        assert [m.meta["source"] for m in got_a] == ["a"] and [m.meta["source"] for m in got_b] == ["b"]
        assert got_a[0].key == "stats/w"


def test_kind_checked_per_key_family(hub: Bus, member: Bus) -> None:
    got: list[Message] = []
    hub.subscribe("stats/*/*", got.append)  # stats/** holds several kinds (episode, steps, learner, ...)
    hub.subscribe("weights/*", got.append)
    episode = ({"el": np.array([15])}, {"schema": SCHEMA_VERSION, "kind": "episode"})
    assert member.publisher("stats/episode/w1").wait_for_subscribers(5)
    assert member.publisher("weights/navigation").wait_for_subscribers(5)
    member.publish("stats/episode/w1", *episode)
    member.publish("weights/navigation", *episode)  # not weights: rejected
    member.publish("weights/navigation", *weights_message("navigation", 1, 0.0, {"w": np.ones(1)}))
    assert wait_until(lambda: len(got) == 2 and hub.counts.rejected == {"weights/*": 1})
    assert sorted(m.kind for m in got) == ["episode", "weights"]
    assert (
        member.counts.messages_sent == 3
        and hub.counts.messages_received == 2
        and member.counts.bytes_sent == hub.counts.bytes_received
    )


def test_a_bare_bus_knows_no_message_types(hub: Bus) -> None:
    """The transport moves bytes: without the runtime's schema and kinds a bus hands over any well-formed
    message, whatever its schema or its kind on the key (``open_bus`` is what adds both checks)."""
    with Bus(hub.run_id, CFG, role="member", connect=hub.endpoints) as bare:
        got: list[Message] = []
        bare.subscribe("weights/*", got.append)
        pub = hub.publisher("weights/navigation")
        assert pub.wait_for_subscribers(5)

        def arrived() -> bool:  # sent again until one arrives: on a loaded machine the route can lag the match
            if not got:
                pub.put({"x": np.ones(1, np.float32)}, {"schema": "99", "kind": "episode"})
            return bool(got)

        assert wait_until(arrived, poll=0.2) and not bare.counts.rejected


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "x$y", "a#1", "q?", "@admin", "has space"])
def test_invalid_run_ids_and_keys(hub: Bus, bad: str) -> None:
    with pytest.raises(ValueError, match="invalid run id"):
        open_bus(bad, CFG, role="hub")
    with pytest.raises(ValueError, match="invalid"):
        hub.publisher(f"traj/{bad.replace('/', '//')}")  # "traj/a/b" is a fine key; "traj/a//b" is not
    with pytest.raises(ValueError, match="invalid component"):
        hub.declare_alive(bad, "1")


def test_wildcards_only_in_subscriptions(hub: Bus) -> None:
    hub.subscribe("traj/*", lambda m: None)
    with pytest.raises(ValueError, match="invalid key part"):
        hub.publisher("traj/*")
    with pytest.raises(ValueError, match="invalid key part"):
        hub.subscribe("traj/nav*", lambda m: None)


def test_listen_endpoint_in_use_is_a_clear_error(run_id: str) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(TransportError) as info:
            open_bus(run_id, CFG, role="hub", listen=[ep])
    assert str(info.value) == (
        f"cannot listen on {ep}: address already in use (another process holds it; "
        "choose another port in transport.listen, or port 0 for a free one)"
    )


def test_member_without_reachable_hub(run_id: str) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    with pytest.raises(TransportError, match="zenoh cannot connect to the hub at"):
        open_bus(run_id, CFG, role="member", connect=[ep])
    with pytest.raises(TransportError, match="needs the hub's endpoints"):
        open_bus(run_id, CFG, role="member")


def test_user_zenoh_config_passes_through(tmp_path, run_id: str) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = tmp_path / "zenoh.json5"
    path.write_text(
        f'{{ listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},  // the file wins where it speaks\n'
        "  transport: { link: { rx: { max_message_size: 123456 } } } }"
    )
    cfg = TransportConfig(zenoh_config=str(path))
    with open_bus(run_id, cfg, role="hub") as hub:
        assert hub.endpoints == [f"tcp/127.0.0.1:{port}"]
        assert hub.config_value("transport/link/rx/max_message_size") == 123456
        assert hub.config_value("scouting/multicast/enabled") is False  # our default where it is silent
    path.write_text("{ not json5")
    with pytest.raises(TransportError, match="cannot be loaded"):
        open_bus(run_id, cfg, role="hub")


def test_bus_cannot_be_pickled(hub: Bus) -> None:
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(hub)


def test_sender_refuses_oversized(hub: Bus) -> None:
    small = open_bus(
        hub.run_id, TransportConfig(max_payload_bytes=4096, insecure=True), role="member", connect=hub.endpoints
    )
    with small, pytest.raises(ValueError, match="exceeds transport.max_payload_bytes=4096"):
        small.publish("stats/x", {"a": np.zeros(2048, np.float32)}, {"schema": SCHEMA_VERSION, "kind": "stats"})


def test_close_leaves_nothing_that_blocks_exit() -> None:
    script = textwrap.dedent("""
        import threading, time
        from csaot_dist.config import TransportConfig
        from csaot_dist.runtime.messages import open_bus, stats_message
        cfg = TransportConfig(insecure=True)
        hub = open_bus("exit", cfg, role="hub")
        m = open_bus("exit", cfg, role="member", connect=hub.endpoints)
        hub.subscribe("stats/**", lambda msg: None)
        hub.queryable("weights/x", lambda: None)
        hub.watch_alive(lambda *a: None)
        m.declare_alive("worker", "1")
        p = m.publisher("stats/w")
        p.wait_for_subscribers(5)
        p.put(*stats_message("w", {"a": 1}))
        m.close(); hub.close(); hub.close()
        # zenoh-python may finish dropping callbacks on short-lived threads; none may linger
        deadline = time.monotonic() + 2
        while threading.active_count() > 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert threading.enumerate() == [threading.main_thread()], threading.enumerate()
        print("clean")
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0 and out.stdout.strip() == "clean", out.stderr


def _child_alive_forever(run_id: str, endpoints: list[str]) -> None:
    with open_bus(run_id, CFG, role="member", connect=endpoints) as bus:
        bus.declare_alive("worker", "doomed")
        time.sleep(60)


def test_killed_process_token_vanishes(hub: Bus) -> None:
    child = mp.get_context("spawn").Process(target=_child_alive_forever, args=(hub.run_id, hub.endpoints))
    child.start()
    try:
        assert wait_until(lambda: ("worker", "doomed") in hub.alive(), 20)
        child.kill()  # SIGKILL: no close(), the OS drops the TCP link
        # The link drop, not zenoh's 10-s lease, ends the token: gone before the lease could have run out
        # (its keep-alives go every 2.5 s, so the earliest expiry is 7.5 s after the kill).
        assert wait_until(lambda: ("worker", "doomed") not in hub.alive(), 6.0)
    finally:
        child.kill()
        child.join()


def test_driver_ends_a_run_whose_members_speak_another_schema() -> None:
    """A driver that cannot read its workers' stats would never count their steps and would replace them
    until the wall clock ran out (it happened to a study when the package changed under it): it stops."""
    from csaot_dist.runtime.supervisor import handle_stats
    from csaot_dist.transport import TransportError
    from csaot_dist.transport.codec import SchemaMismatch

    err = SchemaMismatch(f"unsupported schema '3' (this build speaks {SCHEMA_VERSION!r})")
    with pytest.raises(TransportError, match=r"another wire schema .*same csaot_dist version"):
        handle_stats("schema", ("csaot/run/stats/steps/w0-1", err), None, None)  # type: ignore[arg-type]
