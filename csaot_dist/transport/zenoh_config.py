"""The zenoh config of a bus session, and the endpoint helpers: our defaults merged under a user's
zenoh file, a free port for port 0, and whether a tcp port is already taken."""

from __future__ import annotations

import errno
import json
import logging
import re
import socket
from typing import Any, Literal

import zenoh

from csaot_dist.config import ConfigError, TransportConfig
from csaot_dist.config.runtime import is_loopback
from csaot_dist.transport.errors import TransportError

log = logging.getLogger(__name__)

BLOCK_WAIT_US = 120_000_000  # 2 min before zenoh gives up on a blocked link (its default: 5 s)
# zenoh reassembles a message before handing it over; cap that at our limit plus framing headroom so
# a hostile sender cannot make a receiver buffer zenoh's default of 1 GiB. Payloads between the two
# limits still arrive and are counted as rejected by the codec.
ZENOH_RX_HEADROOM = 1024 * 1024
_TCP_PROTOS = {"tcp", "tls", "ws"}
_UDP_PROTOS = {"udp", "quic"}
_ENDPOINT = re.compile(r"(?P<proto>[A-Za-z0-9-]+)/(?P<host>\[[^\]]*\]|[^:\[\]]*):(?P<port>\d+)(?P<rest>[?#].*)?")


def build_config(
    cfg: TransportConfig,
    role: str,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    security: dict[str, Any] | None = None,
) -> zenoh.Config:
    """The zenoh config of a ``role`` ("hub" or "member") session: our defaults, applied only where the
    user's zenoh file (``transport.zenoh_config``, if any) leaves zenoh's default; explicit
    ``listen=``/``connect=`` arguments and the ``security`` entries (``transport.security``:
    authentication, access control, TLS) always win. A hub or member whose endpoints leave loopback
    refuses to open unless its links are TLS and the hub authenticates, or ``transport.insecure``."""
    hub = role == "hub"
    want_listen = listen if listen is not None else (cfg.listen if hub else [])
    want_connect = connect if connect is not None else cfg.connect
    rx_limit = cfg.max_payload_bytes + ZENOH_RX_HEADROOM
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
        "transport/link/tx/queue/congestion_control/block/wait_before_close": (BLOCK_WAIT_US, False),
        # zenoh's default (on) copies every message over 3 KiB into a 16 MiB pool per sender, which each
        # receiver maps and never unmaps after that sender dies: ~20 MiB per replaced worker per learner.
        "transport/shared_memory/enabled": (cfg.shared_memory, False),
    }
    default = zenoh.Config()
    if cfg.zenoh_config:
        try:
            conf = zenoh.Config.from_file(cfg.zenoh_config)
        except zenoh.ZError as e:
            raise TransportError(f"transport.zenoh_config {cfg.zenoh_config!r} cannot be loaded: {e}") from e
    else:
        conf = zenoh.Config()
    set_in_cfg = {"listen/endpoints": "listen", "connect/endpoints": "connect"}
    for key, (value, forced) in ours.items():
        if forced or conf.get_json(key) == default.get_json(key):
            _insert(conf, key, value)
        elif set_in_cfg.get(key) in cfg.model_fields_set:
            log.warning(
                "transport.%s=%s is ignored: %s sets %s=%s",
                set_in_cfg[key],
                value,
                cfg.zenoh_config,
                key,
                conf.get_json(key),
            )
    for key, value in (security or {}).items():
        _insert(conf, key, value)
    if hub:
        _insert(conf, "listen/endpoints", [resolve_port0(e) for e in endpoints(conf, "listen")])
    elif not endpoints(conf, "connect"):
        raise TransportError(
            "a bus member needs the hub's endpoints: pass connect=hub.endpoints or set transport.connect"
        )
    if not cfg.insecure:
        _refuse_open_links(endpoints(conf, "listen" if hub else "connect"), hub, bool(security))
    return conf


def _refuse_open_links(eps: list[str], hub: bool, authenticated: bool) -> None:
    """Off loopback, the links must be TLS and (on the hub) members must authenticate."""
    open_ = [e for e in eps if not is_loopback(e)]
    plain = [e for e in open_ if not e.lower().startswith("tls/")]
    if plain or (open_ and hub and not authenticated):
        raise TransportError(
            f"{', '.join(plain or open_)} leaves loopback {'without TLS' if plain else 'without authentication'}: "
            "anyone who can reach it could read and inject fragments and weights. Use tls/ endpoints (the "
            "driver makes a per-run CA and certificates; members authenticate with per-run passwords), or on "
            "a trusted private network only set transport.insecure: true"
        )


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        raise TransportError(f"zenoh config {key}={value!r} rejected: {e}") from e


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


def endpoints(conf: zenoh.Config, which: Literal["listen", "connect"]) -> list[str]:
    eps = json.loads(conf.get_json(f"{which}/endpoints"))
    if isinstance(eps, dict):  # zenoh also allows per-mode lists: {router: [...], peer: [...]}
        eps = eps.get(json.loads(conf.get_json("mode")) or "peer", [])
    return list(eps)


def resolve_port0(endpoint: str) -> str:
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
