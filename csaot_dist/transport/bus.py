"""The message bus: one small interface over a zenoh 1.x session, opened inside each process.

Topology: hub and members. The driver opens the *hub*, a zenoh **router** listening on
``transport.listen`` (loopback, a free port by default); workers and learners open *members*,
zenoh **clients** that connect to ``hub.endpoints``. All traffic goes through the hub's router.
Why not a peer mesh: on this 2-core machine (docs/benchmarks.md, ``csaot bench transport``) raw
~700 KB payloads move at 0.6-0.7 GB/s member→router→member and 1.0-1.2 GB/s in a peer mesh (zenoh's
shared memory off, our default: ``transport.shared_memory``), while the bus itself, once Python encodes
and decodes, reaches ~0.5 GB/s (~700 fragments/s) either way — ~70x what 100 rollout workers send. So
the simpler topology wins: members need no listening port (no firewall hole, no port allocation per
worker), no gossip or scouting; there is one endpoint to secure (TLS/ACL through
``transport.zenoh_config``); and every member's liveliness token hangs on one link, so the driver sees a
dead process as soon as its TCP connection drops. The price: members cannot talk while the hub (driver) is down.

Keys are always ``csaot/{run}/{key}``: the run id scopes everything, so two runs on one network never
mix. The bus knows no message types: which keys exist and what each carries is the runtime's
(``runtime/messages.py``, which opens its buses with the wire ``schema`` and ``kinds``, the kind each key
carries). Every received payload is decoded with the size limit, and with that schema and kind where
given; a payload that fails is counted in ``bus.counts.rejected[key]``, reported to ``on_reject`` and dropped —
it never reaches the handler nor crashes the receiver. A handler that raises is logged with its
traceback and counted (``bus.counts.handler_errors``); the subscription goes on with the next message.

Handlers run on zenoh's receive thread: keep them short (decode-and-enqueue). Publishers use
congestion control BLOCK, so a slow receiver slows its senders instead of losing data.

A session cannot be pickled or survive a fork: pass ``run_id``, the ``TransportConfig`` and
``hub.endpoints`` to a child process and open a new member there. Set ``RUST_LOG=warn`` to see
zenoh's own log (e.g. messages zenoh drops above its own size limit).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import numpy as np
import zenoh

from csaot_dist.config import TransportConfig
from csaot_dist.throttle import first_of_each_decade
from csaot_dist.transport.channels import BusCounts, Counters, Publisher, Subscription, check_key, check_part
from csaot_dist.transport.codec import CodecError, Message, decode, encode
from csaot_dist.transport.errors import TransportError
from csaot_dist.transport.security import AccessRule, Credentials, RunSecrets, session_security
from csaot_dist.transport.zenoh_config import build_config, endpoints

__all__ = ["Bus", "BusCounts", "Publisher", "Subscription", "TransportError"]

log = logging.getLogger(__name__)

Encodable = tuple[Mapping[str, np.ndarray], Mapping[str, str]]  # (arrays, meta), what encode() takes


class Bus:
    """A zenoh session scoped to one run: publish/subscribe, query, liveliness. See the module doc."""

    def __init__(
        self,
        run_id: str,
        cfg: TransportConfig,
        *,
        role: Literal["hub", "member"],
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        schema: str | None = None,
        kinds: Callable[[str], str | None] | None = None,
        secrets: RunSecrets | None = None,
        rules: Sequence[AccessRule] = (),
        credentials: Credentials | None = None,
    ) -> None:
        """``schema``: the only wire schema accepted (another raises ``SchemaMismatch``, reported to
        ``on_reject``); ``kinds(key)``: the one message kind a key carries, None where any may.
        A hub given ``secrets`` admits only members with their credentials, each to its ``rules``
        (``transport/security.py``); a member joins such a hub with its ``credentials``."""
        if role not in ("hub", "member"):
            raise ValueError(f"Bus role must be 'hub' or 'member', got {role!r}")
        self.run_id = check_part(run_id, "run id")
        self.cfg = cfg
        self.role = role
        self.schema, self._kinds = schema, kinds
        self.prefix = f"csaot/{run_id}"
        self._pid = os.getpid()
        self._counters = Counters()
        self._publishers: dict[str, Publisher] = {}
        self._subs: list[Subscription] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._closed = False
        zenoh.try_init_log_from_env()  # only acts when RUST_LOG is set
        self.secrets = secrets  # a hub's: what its members' credentials are made from
        security, self._private = session_security(role, self.prefix, secrets, rules, credentials)
        try:
            self._zconfig = build_config(cfg, role, listen, connect, security)
            # hub: where members connect; member: where it connected
            self.endpoints: list[str] = endpoints(self._zconfig, "listen" if role == "hub" else "connect")
            self._session = self._open()
        except BaseException:
            if self._private is not None:
                self._private.remove()
            raise

    def config_value(self, key: str) -> Any:
        """A value of the zenoh config this bus was opened with (e.g. "listen/endpoints")."""
        return json.loads(self._zconfig.get_json(key))

    def _open(self) -> zenoh.Session:
        try:
            return zenoh.open(self._zconfig)
        except zenoh.ZError as e:
            text = str(e)
            if self.role == "hub" and "Address already in use" in text:
                busy = [ep for ep in self.endpoints if ep.split("?")[0].split("#")[0] in text] or self.endpoints
                raise TransportError(
                    f"cannot listen on {', '.join(busy)}: address already in use "
                    "(another process holds it; choose another port in transport.listen, "
                    "or port 0 for a free one)"
                ) from e
            what = f"listen on {self.endpoints}" if self.role == "hub" else f"connect to the hub at {self.endpoints}"
            raise TransportError(f"zenoh cannot {what}: {text}") from e

    def _check_usable(self) -> None:
        if self._closed:
            raise TransportError(f"bus of run {self.run_id!r} is closed")
        if os.getpid() != self._pid:
            raise TransportError(
                "this Bus was opened in another process (forked?); zenoh sessions do not "
                "survive a fork: open a new Bus in this process"
            )

    def _full(self, key: str) -> str:
        return f"{self.prefix}/{key}"

    def _kind(self, key: str) -> str | None:
        return self._kinds(key) if self._kinds is not None else None

    # ------------------------------------------------------------------------------- pub / sub
    def publisher(self, key: str) -> Publisher:
        """The (cached) publisher of ``key``, relative to csaot/{run}/, e.g. "traj/navigation"."""
        self._check_usable()
        check_key(key)
        if key not in self._publishers:
            zpub = self._session.declare_publisher(self._full(key), congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = Publisher(
                key, zpub, self.cfg.max_payload_bytes, self._counters, self._check_usable, self._forget_publisher
            )
        return self._publishers[key]

    def _forget_publisher(self, key: str) -> None:
        self._publishers.pop(key, None)

    def publish(self, key: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, str]) -> int:
        return self.publisher(key).put(arrays, meta)

    def subscribe(
        self, key: str, handler: Callable[[Message], object], on_reject: Callable[[str, Exception], None] | None = None
    ) -> Subscription:
        """Call ``handler`` with every valid message on ``key`` (wildcards * and ** allowed).

        ``on_reject(full_key, error)`` hears about every rejected payload (after it is counted)."""
        self._check_usable()
        check_key(key, pattern=True)
        sub = Subscription(key)
        kind, schema = self._kind(key), self.schema
        counters, limit, strip = self._counters, self.cfg.max_payload_bytes, len(self.prefix) + 1

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            full = str(sample.key_expr)
            with counters.lock:
                counters.bytes_received += len(payload)
            try:
                msg = decode(payload, max_bytes=limit, kind=kind, schema=schema)
            except CodecError as e:
                self._rejected(sub, full, e, on_reject)
                return
            msg.key = full[strip:]
            with counters.lock:
                counters.messages_received += 1
                sub.received += 1
            try:
                handler(msg)
            except Exception as e:  # noqa: BLE001 - logged with its traceback and counted; the next message is heard
                self._handler_failed(sub, full, e)

        sub._zobj = self._session.declare_subscriber(self._full(key), on_sample)
        self._subs.append(sub)
        return sub

    def _rejected(
        self, sub: Subscription, full_key: str, err: CodecError, on_reject: Callable[[str, Exception], None] | None
    ) -> None:
        with self._counters.lock:
            self._counters.rejected[sub.key] += 1
            n = self._counters.rejected[sub.key]
            sub.rejected += 1
        if first_of_each_decade(n):
            log.warning("rejected message #%d on %s: %s", n, full_key, err)
        if on_reject is not None:
            try:
                on_reject(full_key, err)
            except Exception as e:  # noqa: BLE001 - same policy as handlers
                self._handler_failed(sub, full_key, e)

    def _handler_failed(self, sub: Subscription, full_key: str, err: Exception) -> None:
        with self._counters.lock:
            self._counters.handler_errors[sub.key] += 1
            sub.handler_errors += 1
        log.error("handler for %s raised", full_key, exc_info=err)

    # ------------------------------------------------------------------------------- query
    def queryable(self, key: str, provider: Callable[[], Encodable | bytes | None]) -> Subscription:
        """Answer ``get(key)`` with ``provider()``: (arrays, meta), pre-encoded bytes, or None (nothing yet)."""
        self._check_usable()
        check_key(key)
        sub = Subscription(key)

        def on_query(query: zenoh.Query) -> None:
            # A query is answered ("final") when the Query object is dropped; a kept exception's
            # traceback would keep it alive and leave the asker waiting for its timeout, so close it here.
            with query:
                try:
                    current = provider()
                    if current is None:
                        return  # no reply: the asker's get() returns None
                    payload = current if isinstance(current, bytes) else encode(*current)
                except Exception as e:  # noqa: BLE001 - logged and counted; the asker gets an error reply
                    self._handler_failed(sub, str(query.key_expr), e)
                    query.reply_err(f"provider of {key!r} failed: {e!r}".encode())
                    return
                query.reply(query.key_expr, payload)
            self._counters.sent(len(payload))
            with self._counters.lock:
                sub.received += 1

        sub._zobj = self._session.declare_queryable(self._full(key), on_query)
        self._subs.append(sub)
        return sub

    def get(self, key: str, timeout: float) -> Message | None:
        """Query ``key``; the first valid reply, or None when no queryable answers within ``timeout``."""
        self._check_usable()
        check_key(key)
        kind = self._kind(key)
        for reply in self._session.get(self._full(key), timeout=timeout):
            if reply.ok is None:
                why = reply.err.payload.to_bytes()[:500] if reply.err is not None else b"(no reason given)"
                log.warning("query %s answered with an error: %s", self._full(key), why)
                continue
            payload = reply.ok.payload.to_bytes()
            with self._counters.lock:
                self._counters.bytes_received += len(payload)
            try:
                msg = decode(payload, max_bytes=self.cfg.max_payload_bytes, kind=kind, schema=self.schema)
            except CodecError as e:
                with self._counters.lock:
                    self._counters.rejected[key] += 1
                log.warning("rejected reply to query %s: %s", self._full(key), e)
                continue
            msg.key = key
            with self._counters.lock:
                self._counters.messages_received += 1
            return msg
        return None

    # ------------------------------------------------------------------------------- liveliness
    def declare_alive(self, component: str, ident: str) -> zenoh.LivelinessToken:
        """Declare csaot/{run}/alive/{component}/{ident}; it vanishes when undeclared, closed or the process dies."""
        self._check_usable()
        key = f"alive/{check_part(component, 'component')}/{check_part(ident, 'component id')}"
        token = self._session.liveliness().declare_token(self._full(key))
        self._tokens.append(token)
        return token

    def watch_alive(self, callback: Callable[[str, str, bool], None]) -> Subscription:
        """``callback(component, ident, alive)`` for every token of this run, present ones first."""
        self._check_usable()
        sub = Subscription("alive/**")
        strip = len(self.prefix) + len("/alive/")

        def on_sample(sample: zenoh.Sample) -> None:
            parts = str(sample.key_expr)[strip:].split("/")
            if len(parts) != 2:
                log.warning("ignoring liveliness token with unexpected key %s", sample.key_expr)
                return
            try:
                callback(parts[0], parts[1], sample.kind == zenoh.SampleKind.PUT)
            except Exception as e:  # noqa: BLE001 - logged and counted
                self._handler_failed(sub, str(sample.key_expr), e)

        sub._zobj = self._session.liveliness().declare_subscriber(self._full("alive/**"), on_sample, history=True)
        self._subs.append(sub)
        return sub

    def alive(self, timeout: float = 1.0) -> set[tuple[str, str]]:
        """The (component, ident) pairs whose tokens are alive now."""
        self._check_usable()
        strip = len(self.prefix) + len("/alive/")
        out = set()
        for reply in self._session.liveliness().get(self._full("alive/**"), timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr)[strip:].split("/")
                if len(parts) == 2:
                    out.add((parts[0], parts[1]))
        return out

    # ------------------------------------------------------------------------------- state
    @property
    def counts(self) -> BusCounts:
        return self._counters.snapshot()

    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""
        if self._closed:
            return
        self._closed = True
        if os.getpid() != self._pid:
            return  # a forked copy: the session belongs to the parent
        self._session.close()  # undeclares publishers, subscribers, queryables and tokens
        if self._private is not None:
            self._private.remove()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __reduce__(self) -> Any:
        raise TypeError(
            "a Bus holds a zenoh session and cannot be pickled or sent to another process; "
            "pass run_id, the TransportConfig and hub.endpoints instead and open a Bus there"
        )

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"Bus(run={self.run_id!r}, role={self.role!r}, endpoints={self.endpoints}, {state})"
