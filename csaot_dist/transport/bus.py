"""The message bus: one small interface over a zenoh 1.x session, opened inside each process.

Topology: hub and members. The driver opens the *hub*, a zenoh **router** listening on
``transport.listen`` (loopback, a free port by default); workers and learners open *members*,
zenoh **clients** that connect to ``hub.endpoints``. All traffic goes through the hub's router.
Why not a peer mesh: on this 2-core machine (docs/benchmarks.md, ``csaot bench transport``) raw
~700 KB payloads move at 1.6-2.9 GB/s member→router→member and 1.6-3.4 GB/s in a peer mesh — the
same within run-to-run noise, and ~10x what the bus reaches once Python encodes and decodes (~350
MB/s, ~500 fragments/s, itself far above what rollout workers produce). So the simpler topology
wins: members need no listening port (no firewall hole, no port allocation per worker), no gossip
or scouting; there is one endpoint to secure (TLS/ACL through ``transport.zenoh_config``); and every
member's liveliness token hangs on one link, so the driver sees a dead process as soon as its TCP
connection drops. The price: members cannot talk while the hub (driver) is down.

Keys are always ``csaot/{run}/{key}`` (docs/design.md, "Transport"): the run id scopes everything, so two
runs on one network never mix. Every received payload is decoded with the size limit and the kind
the key implies (``traj/obs/`` → observations, other ``traj/`` → fragment, ``weights/`` → weights; ``stats/``
takes any kind); a payload that
fails is counted in ``bus.rejected[key]``, reported to ``on_reject`` and dropped — it never reaches
the handler nor crashes the receiver. A handler that raises is logged, counted and kept; ``check()``
re-raises it in the caller's thread.

Handlers run on zenoh's receive thread: keep them short (decode-and-enqueue). Publishers use
congestion control BLOCK, so a slow receiver slows its senders instead of losing data.

A session cannot be pickled or survive a fork: pass ``run_id``, the ``TransportConfig`` and
``hub.endpoints`` to a child process and open a new member there. Set ``RUST_LOG=warn`` to see
zenoh's own log (e.g. messages zenoh drops above its own size limit).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import socket
import threading
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import zenoh

from csaot_dist.config import ConfigError, TransportConfig
from csaot_dist.transport.codec import CodecError, Message, decode, encode

__all__ = [
    "Bus",
    "BusStats",
    "HandlerError",
    "Publisher",
    "Subscription",
    "TransportError",
    "traj_key",
    "obs_key",
    "OBS_ALL",
    "weights_key",
    "stats_key",
    "STATS_ALL",
]

log = logging.getLogger(__name__)

_PART = re.compile(r"[A-Za-z0-9_.:+=,-]+")  # no zenoh specials (* $ # ? /), no '@' (admin/verbatim chunks)
# The one message kind each key family carries (the longest matching prefix decides); stats/** is a
# namespace of several kinds.
_KIND_OF_KEY = {"traj": "fragment", "traj/obs": "observations", "weights": "weights"}
_BLOCK_WAIT_US = 120_000_000  # 2 min before zenoh gives up on a blocked link (its default: 5 s)
# zenoh reassembles a message before handing it over; cap that at our limit plus framing headroom so
# a hostile sender cannot make a receiver buffer zenoh's default of 1 GiB. Payloads between the two
# limits still arrive and are counted as rejected by the codec.
_ZENOH_RX_HEADROOM = 1024 * 1024
Encodable = tuple[Mapping[str, np.ndarray], Mapping[str, str]]  # (arrays, meta), what encode() takes
_TCP_PROTOS = {"tcp", "tls", "ws"}
_UDP_PROTOS = {"udp", "quic"}
_ENDPOINT = re.compile(r"(?P<proto>[A-Za-z0-9-]+)/(?P<host>\[[^\]]*\]|[^:\[\]]*):(?P<port>\d+)(?P<rest>[?#].*)?")


class TransportError(RuntimeError):
    """The bus cannot do what was asked: endpoint in use, hub unreachable, closed bus, bad zenoh config."""


class HandlerError(RuntimeError):
    """A subscription handler (or queryable provider) raised; re-raised by ``check()``."""


def traj_key(role: str) -> str:
    return f"traj/{role}"


def obs_key(worker_id: str) -> str:
    """A worker's observations, sent once per env window for all its roles' fragments (``OBS_ALL``)."""
    return f"traj/obs/{worker_id}"


OBS_ALL = "traj/obs/*"


def weights_key(role: str) -> str:
    return f"weights/{role}"


def stats_key(*parts: str) -> str:
    return "/".join(("stats", *parts))


STATS_ALL = "stats/**"


def _check_part(part: str, what: str) -> str:
    if not isinstance(part, str) or not _PART.fullmatch(part):
        raise ValueError(
            f"invalid {what} {part!r}: must be non-empty and use only letters, digits and "
            "_ . : + = , - (no '*', '$', '/', '#', '?', '@' or spaces)"
        )
    return part


def _kind_of_key(key: str) -> str | None:
    """The message kind that ``key`` carries (``_KIND_OF_KEY``), or None where several may."""
    parts = key.split("/")
    for n in range(len(parts), 0, -1):
        if (kind := _KIND_OF_KEY.get("/".join(parts[:n]))) is not None:
            return kind
    return None


def _check_key(key: str, *, pattern: bool = False) -> str:
    """A key relative to csaot/{run}/; ``pattern`` also allows whole-chunk wildcards * and **."""
    if not isinstance(key, str) or not key:
        raise ValueError(f"invalid key {key!r}: must be a non-empty string like 'traj/navigation'")
    for part in key.split("/"):
        if not (pattern and part in ("*", "**")):
            _check_part(part, f"key part of {key!r}")
    return key


@dataclass(frozen=True)
class BusStats:
    bytes_sent: int
    bytes_received: int
    messages_sent: int
    messages_received: int  # valid messages handed to handlers
    rejected: dict[str, int]  # per subscribed key
    handler_errors: dict[str, int]


class _Counters:
    """Counters touched from zenoh's threads and the caller's; one lock keeps ``+=`` exact."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.bytes_sent = self.bytes_received = self.messages_sent = self.messages_received = 0
        self.rejected: Counter[str] = Counter()
        self.handler_errors: Counter[str] = Counter()

    def sent(self, n: int) -> None:
        with self.lock:
            self.bytes_sent += n
            self.messages_sent += 1

    def snapshot(self) -> BusStats:
        with self.lock:
            return BusStats(
                self.bytes_sent,
                self.bytes_received,
                self.messages_sent,
                self.messages_received,
                dict(self.rejected),
                dict(self.handler_errors),
            )


def _every_power_of_ten(n: int) -> bool:
    """Log the 1st, 10th, 100th ... occurrence: a flood of bad messages stays visible but cheap."""
    return n == 10 ** (len(str(n)) - 1)


class Publisher:
    """A declared zenoh publisher on one key (BLOCK congestion control, reliable)."""

    def __init__(self, bus: Bus, key: str, zpub: zenoh.Publisher) -> None:
        self.key = key
        self._bus = bus
        self._zpub = zpub

    def put(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, str]) -> int:
        """Encode and send; returns the bytes sent."""
        return self.put_encoded(encode(arrays, meta))

    def put_encoded(self, payload: bytes) -> int:
        """Send an already encoded payload (e.g. weights encoded once for publisher and queryable)."""
        limit = self._bus.cfg.max_payload_bytes
        if len(payload) > limit:
            raise ValueError(
                f"message of {len(payload)} bytes on {self.key!r} exceeds "
                f"transport.max_payload_bytes={limit}; receivers would reject it"
            )
        self._bus._check_usable()
        self._zpub.put(payload)
        self._bus._counters.sent(len(payload))
        return len(payload)

    def has_subscribers(self) -> bool:
        return bool(self._zpub.matching_status)

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until some subscriber matches (declarations propagate asynchronously); True if one does."""
        ev = threading.Event()
        listener = self._zpub.declare_matching_listener(lambda status: status.matching and ev.set())
        try:
            return self.has_subscribers() or ev.wait(timeout)
        finally:
            listener.undeclare()

    def close(self) -> None:
        self._bus._publishers.pop(self.key, None)
        self._zpub.undeclare()


class Subscription:
    """A subscriber (or queryable) of the bus; counts what it received, rejected and failed on."""

    MAX_KEPT_ERRORS = 16

    def __init__(self, key: str) -> None:
        self.key = key
        self.received = 0
        self.rejected = 0
        self.errors: list[BaseException] = []  # first handler exceptions, for check()
        self._zobj: Any = None

    def check(self) -> None:
        """Raise HandlerError if the handler has raised since the subscription was declared."""
        if self.errors:
            raise HandlerError(
                f"{len(self.errors)} handler error(s) on {self.key!r}; first: {self.errors[0]!r}"
            ) from self.errors[0]

    def close(self) -> None:
        if self._zobj is not None:
            self._zobj.undeclare()
            self._zobj = None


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
    ) -> None:
        if role not in ("hub", "member"):
            raise ValueError(f"Bus role must be 'hub' or 'member', got {role!r}")
        self.run_id = _check_part(run_id, "run id")
        self.cfg = cfg
        self.role = role
        self.prefix = f"csaot/{run_id}"
        self._pid = os.getpid()
        self._counters = _Counters()
        self._publishers: dict[str, Publisher] = {}
        self._subs: list[Subscription] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._closed = False
        zenoh.try_init_log_from_env()  # only acts when RUST_LOG is set
        self._zconfig = self._build_config(listen, connect)
        # hub: where members connect; member: where it connected
        self.endpoints: list[str] = _endpoints(self._zconfig, "listen" if role == "hub" else "connect")
        self._session = self._open()

    # ------------------------------------------------------------------------------- config/open
    def _build_config(self, listen: list[str] | None, connect: list[str] | None) -> zenoh.Config:
        """Our defaults, applied only where the user's zenoh file (if any) leaves zenoh's default;
        explicit ``listen=``/``connect=`` arguments always win."""
        hub = self.role == "hub"
        want_listen = listen if listen is not None else (self.cfg.listen if hub else [])
        want_connect = connect if connect is not None else self.cfg.connect
        rx_limit = self.cfg.max_payload_bytes + _ZENOH_RX_HEADROOM
        ours: dict[str, tuple[Any, bool]] = {  # key -> (value, forced)
            "mode": ("router" if hub else "client", False),
            "listen/endpoints": (want_listen, listen is not None),
            "connect/endpoints": (want_connect, connect is not None),
            "scouting/multicast/enabled": (False, False),
            # zenoh waits this long in open() for scouting replies; with multicast off none come (0.5 s saved)
            "scouting/delay": (0, False),
            "transport/link/rx/max_message_size": (rx_limit, False),
            # With BLOCK, zenoh closes the whole link (losing everything queued) once one put has waited
            # 5 s for a slow receiver. A learner busy in an update or a flood of hostile messages can
            # stall its receive thread that long; waiting keeps backpressure lossless.
            "transport/link/tx/queue/congestion_control/block/wait_before_close": (_BLOCK_WAIT_US, False),
        }
        default = zenoh.Config()
        if self.cfg.zenoh_config:
            try:
                conf = zenoh.Config.from_file(self.cfg.zenoh_config)
            except zenoh.ZError as e:
                raise TransportError(f"transport.zenoh_config {self.cfg.zenoh_config!r} cannot be loaded: {e}") from e
        else:
            conf = zenoh.Config()
        set_in_cfg = {"listen/endpoints": "listen", "connect/endpoints": "connect"}
        for key, (value, forced) in ours.items():
            if forced or conf.get_json(key) == default.get_json(key):
                self._insert(conf, key, value)
            elif set_in_cfg.get(key) in self.cfg.model_fields_set:
                log.warning(
                    "transport.%s=%s is ignored: %s sets %s=%s",
                    set_in_cfg[key],
                    value,
                    self.cfg.zenoh_config,
                    key,
                    conf.get_json(key),
                )
        if hub:
            self._insert(conf, "listen/endpoints", [_resolve_port0(e) for e in _endpoints(conf, "listen")])
        elif not _endpoints(conf, "connect"):
            raise TransportError(
                "a bus member needs the hub's endpoints: pass connect=hub.endpoints or set transport.connect"
            )
        return conf

    @staticmethod
    def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            raise TransportError(f"zenoh config {key}={value!r} rejected: {e}") from e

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

    # ------------------------------------------------------------------------------- pub / sub
    def publisher(self, key: str) -> Publisher:
        """The (cached) publisher of ``key``, relative to csaot/{run}/, e.g. "traj/navigation"."""
        self._check_usable()
        _check_key(key)
        if key not in self._publishers:
            zpub = self._session.declare_publisher(self._full(key), congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = Publisher(self, key, zpub)
        return self._publishers[key]

    def publish(self, key: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, str]) -> int:
        return self.publisher(key).put(arrays, meta)

    def subscribe(
        self, key: str, handler: Callable[[Message], None], on_reject: Callable[[str, Exception], None] | None = None
    ) -> Subscription:
        """Call ``handler`` with every valid message on ``key`` (wildcards * and ** allowed).

        ``on_reject(full_key, error)`` hears about every rejected payload (after it is counted)."""
        self._check_usable()
        _check_key(key, pattern=True)
        sub = Subscription(key)
        kind = _kind_of_key(key)
        counters, limit, strip = self._counters, self.cfg.max_payload_bytes, len(self.prefix) + 1

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            full = str(sample.key_expr)
            with counters.lock:
                counters.bytes_received += len(payload)
            try:
                msg = decode(payload, max_bytes=limit, kind=kind)
            except CodecError as e:
                self._rejected(sub, full, e, on_reject)
                return
            msg.key = full[strip:]
            with counters.lock:
                counters.messages_received += 1
                sub.received += 1
            try:
                handler(msg)
            except Exception as e:  # noqa: BLE001 - kept and re-raised by check(), never lost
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
        if _every_power_of_ten(n):
            log.warning("rejected message #%d on %s: %s", n, full_key, err)
        if on_reject is not None:
            try:
                on_reject(full_key, err)
            except Exception as e:  # noqa: BLE001 - same policy as handlers
                self._handler_failed(sub, full_key, e)

    def _handler_failed(self, sub: Subscription, full_key: str, err: Exception) -> None:
        with self._counters.lock:
            self._counters.handler_errors[sub.key] += 1
            if len(sub.errors) < Subscription.MAX_KEPT_ERRORS:
                sub.errors.append(err)
        log.error("handler for %s raised", full_key, exc_info=err)

    # ------------------------------------------------------------------------------- query
    def queryable(self, key: str, provider: Callable[[], Encodable | bytes | None]) -> Subscription:
        """Answer ``get(key)`` with ``provider()``: (arrays, meta), pre-encoded bytes, or None (nothing yet)."""
        self._check_usable()
        _check_key(key)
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
                except Exception as e:  # noqa: BLE001 - kept for check(); the asker gets an error reply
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
        _check_key(key)
        kind = _kind_of_key(key)
        for reply in self._session.get(self._full(key), timeout=timeout):
            if reply.ok is None:
                log.warning("query %s answered with an error: %s", self._full(key), reply.err.payload.to_bytes()[:500])
                continue
            payload = reply.ok.payload.to_bytes()
            with self._counters.lock:
                self._counters.bytes_received += len(payload)
            try:
                msg = decode(payload, max_bytes=self.cfg.max_payload_bytes, kind=kind)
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
        key = f"alive/{_check_part(component, 'component')}/{_check_part(ident, 'component id')}"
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
            except Exception as e:  # noqa: BLE001 - kept for check()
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
    def stats(self) -> BusStats:
        return self._counters.snapshot()

    @property
    def rejected(self) -> dict[str, int]:
        return self._counters.snapshot().rejected

    @property
    def bytes_sent(self) -> int:
        return self._counters.bytes_sent

    @property
    def bytes_received(self) -> int:
        return self._counters.bytes_received

    @property
    def messages_sent(self) -> int:
        return self._counters.messages_sent

    @property
    def messages_received(self) -> int:
        return self._counters.messages_received

    def check(self) -> None:
        """Raise HandlerError if any handler, provider or liveliness callback of this bus has raised."""
        for sub in self._subs:
            sub.check()

    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""
        if self._closed:
            return
        self._closed = True
        if os.getpid() != self._pid:
            return  # a forked copy: the session belongs to the parent
        self._session.close()  # undeclares publishers, subscribers, queryables and tokens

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


def endpoint_in_use(endpoint: str) -> bool:
    """True when a tcp endpoint with an explicit port cannot be bound (someone listens there): the
    driver asks before it opens its MLflow run, so a busy port fails before anything is recorded."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or not port.isdigit() or int(port) == 0:
        return False  # port 0 is picked free; other protocols are zenoh's to check
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # Like a listener would: a port in TIME_WAIT after a previous run is free to listen on again.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                return True
            raise ConfigError(f"transport.listen: cannot listen on {endpoint}: {e.strerror}") from None
    return False


def _endpoints(conf: zenoh.Config, which: Literal["listen", "connect"]) -> list[str]:
    eps = json.loads(conf.get_json(f"{which}/endpoints"))
    if isinstance(eps, dict):  # zenoh also allows per-mode lists: {router: [...], peer: [...]}
        eps = eps.get(json.loads(conf.get_json("mode")) or "peer", [])
    return list(eps)


def _resolve_port0(endpoint: str) -> str:
    """Replace port 0 by a concrete free port, so members know where to connect.

    zenoh binds port 0 itself but reports the port only through its admin space (off by default,
    and readable by every member when on), so we bind a throwaway socket to learn a free port.
    """
    m = _ENDPOINT.fullmatch(endpoint)
    if not m or m["port"] != "0":
        return endpoint
    proto = m["proto"].lower()
    if proto not in _TCP_PROTOS | _UDP_PROTOS:
        raise TransportError(f"cannot pick a free port for {endpoint!r}: give a concrete port for {proto}")
    host = m["host"].strip("[]")
    kind = socket.SOCK_STREAM if proto in _TCP_PROTOS else socket.SOCK_DGRAM
    try:
        family, _, _, _, addr = socket.getaddrinfo(host, 0, type=kind)[0]
        with socket.socket(family, kind) as s:
            s.bind(addr)
            port = s.getsockname()[1]
    except OSError as e:
        raise TransportError(f"cannot pick a free port for {endpoint!r}: {e}") from e
    return f"{m['proto']}/{m['host']}:{port}{m['rest'] or ''}"
