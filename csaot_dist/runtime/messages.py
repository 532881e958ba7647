"""Every message of the system and every key it travels on, in one place; the transport below only
moves bytes (``transport/codec.py``: named arrays + string metadata, validated; ``transport/bus.py``:
zenoh sessions).

Keys, relative to ``csaot/{run}/`` (docs/design.md, "Transport"):

| key | kind | from -> to |
| --- | --- | --- |
| ``traj/{role}`` | ``fragment`` (whole, or stripped with ``obs_ref``) | worker -> that role's learner |
| ``traj/obs/{worker}`` | ``observations`` (one env window's shared arrays) | worker -> every learner |
| ``weights/{role}`` (+ queryable) | ``weights`` | the role's learner -> workers |
| ``stats/episode/{worker}``, ``stats/steps/{worker}`` | ``stats`` | worker -> driver |
| ``stats/learner/{role}``, ``stats/worker/{worker}`` | ``stats`` | learner, worker -> driver |
| ``alive/{component}/{id}`` | liveliness token (the bus's own) | every member -> driver |

Who may do what is ``ACCESS``, next to the keys: the hub admits only members with the run's credentials
(per-run passwords, TLS off loopback) and lets each kind do only what its rule names (zenoh access
control, default deny), so a key family added here without a rule is closed to every member.

Stats travel as JSON scalars in the safetensors metadata (``kind: stats``); ``source`` says what they
are (``episode/<worker>``, ``steps/<worker>``, ``learner/<role>``, ``worker/<worker>``). Decoders raise
``CodecError`` on anything that does not fit, so a receiver counts and skips it. Every message carries
the wire schema ``SCHEMA_VERSION``; ``open_bus`` opens a bus that refuses any other, and the kind each
key carries.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from csaot_dist.config import TransportConfig
from csaot_dist.fragment import SCHEMA_VERSION, Fragment, FragmentError, observations_payload, stripped_payload
from csaot_dist.runtime.records import EpisodeRecord
from csaot_dist.transport.bus import Bus
from csaot_dist.transport.codec import CodecError, Message
from csaot_dist.transport.security import AccessRule, Credentials, hub_hosts, make_secrets

log = logging.getLogger(__name__)

# -------------------------------------------------------------------------------------------- keys
OBS_ALL = "traj/obs/*"
STATS_ALL = "stats/**"
STATS_KINDS = ("episode", "steps", "learner", "worker")
# The one message kind each key family carries (the longest matching prefix decides); on stats/** the
# receiver checks the kind itself (parse_stats), so a stray message there is logged by the driver.
_KIND_OF_KEY = {"traj": "fragment", "traj/obs": "observations", "weights": "weights"}


MEMBER_KINDS = ("worker", "learner")
ACCESS = (
    AccessRule(
        "worker",
        publishes=("traj/**", "stats/episode/*", "stats/steps/*", "stats/worker/*"),
        subscribes=("weights/*",),
        queries=("weights/*",),
        announces=("alive/worker/*",),
    ),
    AccessRule(
        "learner",
        publishes=("weights/*", "stats/learner/*"),
        subscribes=("traj/**",),
        serves=("weights/*",),
        announces=("alive/learner/*",),
    ),
)


def traj_key(role: str) -> str:
    return f"traj/{role}"


def obs_key(worker_id: str) -> str:
    """A worker's observations, sent once per env window for all its roles' fragments (``OBS_ALL``)."""
    return f"traj/obs/{worker_id}"


def weights_key(role: str) -> str:
    return f"weights/{role}"


def stats_key(kind: str, source: str) -> str:
    """``stats/{kind}/{source}``: ``kind`` one of ``STATS_KINDS``; ``source`` a worker id, a role, or ``*``."""
    if kind not in STATS_KINDS:
        raise ValueError(f"unknown stats kind {kind!r}; kinds are {', '.join(STATS_KINDS)}")
    return f"stats/{kind}/{source}"


def kind_of_key(key: str) -> str | None:
    """The message kind the bus accepts on ``key``, or None where it leaves the check to the receiver."""
    parts = key.split("/")
    for n in range(len(parts), 0, -1):
        if (kind := _KIND_OF_KEY.get("/".join(parts[:n]))) is not None:
            return kind
    return None


def open_bus(
    run_id: str,
    cfg: TransportConfig,
    *,
    role: Literal["hub", "member"],
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    credentials: Credentials | None = None,
) -> Bus:
    """A bus of this run that accepts only this build's wire schema and, on each key, its kind. The hub
    makes the run's secrets (``hub.secrets``; not with ``transport.insecure`` or external routers) and
    admits only members with their ``credentials`` (``hub.secrets.credentials(kind)``), each kind to its
    ``ACCESS`` rule."""
    kw: dict[str, Any] = {}
    if cfg.insecure and role == "hub":
        log.warning(
            "transport.insecure is on: the bus has no authentication, encryption or access control; anyone who "
            "can reach %s can read and inject this run's fragments and weights",
            ", ".join(listen if listen is not None else cfg.listen),
        )
    # With external routers (transport.connect) the routers' own zenoh configs secure the bus
    # (cluster/zenoh/router.json5); transport.insecure turns security off.
    if not cfg.insecure and not cfg.connect:
        if role == "hub":
            eps = [*(listen if listen is not None else cfg.listen), *cfg.advertise, *cfg.connect]
            tls = any(e.lower().startswith("tls/") for e in eps)
            kw = {"secrets": make_secrets(MEMBER_KINDS, hub_hosts(eps) if tls else None, cfg.tls), "rules": ACCESS}
        elif credentials is None:
            raise ValueError("a member of a run's bus needs its credentials: hub.secrets.credentials(kind)")
        else:
            kw = {"credentials": credentials}
    return Bus(run_id, cfg, role=role, listen=listen, connect=connect, schema=SCHEMA_VERSION, kinds=kind_of_key, **kw)


# ---------------------------------------------------------------------------------------- weights
@dataclass
class Weights:
    role: str
    version: int
    epsilon: float
    tensors: dict[str, np.ndarray]


def weights_message(
    role: str, version: int, epsilon: float, tensors: Mapping[str, np.ndarray]
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Arrays + meta of a role's weights; floating tensors are sent as float32."""
    arrays = {}
    for name, t in tensors.items():
        t = np.asarray(t)
        if t.dtype.kind != "f":
            raise TypeError(f"weights tensor {name!r} has dtype {t.dtype}; only floating tensors are sent")
        arrays[name] = t.astype(np.float32, copy=False)
    meta = {
        "schema": SCHEMA_VERSION,
        "kind": "weights",
        "role": role,
        "version": str(int(version)),
        "epsilon": repr(float(epsilon)),
    }
    return arrays, meta


def parse_weights(msg: Message) -> Weights:
    _expect_kind(msg, "weights")
    try:
        version, epsilon = int(msg.meta["version"]), float(msg.meta["epsilon"])
        role = msg.meta["role"]
    except (KeyError, ValueError) as e:
        raise CodecError(f"weights meta invalid ({e}): {msg.meta!r}") from e
    if version < 0 or not (0.0 <= epsilon <= 1.0):
        raise CodecError(f"weights meta out of range: version={version}, epsilon={epsilon}")
    for name, t in msg.arrays.items():
        if t.dtype != np.float32:
            raise CodecError(f"weights tensor {name!r}: expected float32, got {t.dtype}")
        if not np.all(np.isfinite(t)):
            raise CodecError(f"weights tensor {name!r}: contains NaN or inf")
    return Weights(role=role, version=version, epsilon=epsilon, tensors=msg.arrays)


# ------------------------------------------------------------------------------------------ stats
_JSON_SCALARS = (int, float, str, bool, type(None))


@dataclass
class Stats:
    source: str  # who sent it, e.g. "worker/3" or "learner/navigation"
    values: dict[str, int | float | str | bool | None]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def stats_message(
    source: str, values: Mapping[str, Any], arrays: Mapping[str, np.ndarray] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    bad = {k: type(v).__name__ for k, v in values.items() if not isinstance(v, _JSON_SCALARS)}
    if bad:
        raise TypeError(f"stats values must be JSON scalars, got {bad}")
    try:  # NaN/inf are not JSON; better to fail at the sender than to poison the driver's metrics
        text = json.dumps(dict(values), allow_nan=False, separators=(",", ":"))
    except ValueError as e:
        raise ValueError(f"stats values from {source!r} are not JSON-safe: {e}") from e
    meta = {"schema": SCHEMA_VERSION, "kind": "stats", "source": source, "values": text}
    return dict(arrays or {}), meta


def _no_constants(name: str) -> None:
    raise CodecError(f"stats values hold {name}, which is not JSON")


def parse_stats(msg: Message) -> Stats:
    _expect_kind(msg, "stats")
    try:
        values = json.loads(msg.meta["values"], parse_constant=_no_constants)
        source = msg.meta["source"]
    except (KeyError, json.JSONDecodeError, RecursionError) as e:
        raise CodecError(f"stats meta invalid: {e}") from e
    if not isinstance(values, dict) or not all(isinstance(v, _JSON_SCALARS) for v in values.values()):
        raise CodecError("stats values must be a JSON object of scalars")
    return Stats(source=source, values=values, arrays=msg.arrays)


# --------------------------------------------------------------------------------------- fragments
def fragment_message(frag: Fragment) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    return frag.to_arrays()


def parse_fragment(msg: Message) -> Fragment:
    _expect_kind(msg, "fragment")
    try:
        return Fragment.from_arrays(msg.arrays, msg.meta)
    except FragmentError as e:
        raise CodecError(f"invalid fragment: {e}") from e


def _expect_kind(msg: Message, kind: str) -> None:
    if msg.meta.get("kind") != kind:
        raise CodecError(f"expected a {kind!r} message, got {msg.meta.get('kind')!r}")


MAX_NAME = 200


def _parse(msg: Message, kind: str) -> tuple[str, dict]:
    """(sender id, values) of a ``{kind}/<id>`` stats message."""
    stats = parse_stats(msg)
    prefix, _, ident = stats.source.partition("/")
    if prefix != kind or not ident or len(ident) > MAX_NAME:
        raise CodecError(f"expected a {kind}/<id> stats message, got source {stats.source!r}")
    return ident, stats.values


def _number(values: dict, name: str, *, integer: bool = False) -> float:
    v = values.get(name)
    if (
        isinstance(v, bool)
        or not isinstance(v, (int, float))
        or (integer and not isinstance(v, int))
        or not math.isfinite(v)
    ):
        raise CodecError(f"stats value {name!r}: expected a finite {'integer' if integer else 'number'}, got {v!r}")
    return v


# ---------------------------------------------------------------------------------- trajectories
def window_messages(window: list[Fragment], ref: int, share: bool, compress: bool = True):
    """(key, arrays, meta) of one env window's messages, in sending order. ``share``: the window's
    observations once on ``traj/obs/{worker}`` (``ref`` numbers the window; ``compress``: frames as
    zlib), then every role's fragment without them on ``traj/{role}``; else every role's whole fragment."""
    if not share:
        return [(traj_key(f.role), *fragment_message(f)) for f in window]
    return [
        (obs_key(window[0].worker_id), *observations_payload(window[0], ref, compress=compress)),
        *((traj_key(f.role), *stripped_payload(f, ref)) for f in window),
    ]


# ------------------------------------------------------------------------------------- weights
def encode_weights(role: str, version: int, epsilon: float, tensors: dict[str, torch.Tensor]):
    return weights_message(role, version, epsilon, {k: t.detach().cpu().numpy() for k, t in tensors.items()})


def decode_weights(msg: Message) -> tuple[str, int, float, dict[str, torch.Tensor]]:
    w = parse_weights(msg)
    return w.role, w.version, w.epsilon, {k: torch.from_numpy(np.ascontiguousarray(a)) for k, a in w.tensors.items()}


# ---------------------------------------------------------------------------------------- stats
def encode_episode(ep: EpisodeRecord):
    values = {
        "map": ep.map,
        "length": int(ep.length),
        "cumulative_reward": float(ep.cumulative_reward),
        "terminated": bool(ep.terminated),
        "collision": bool(ep.collision),
        **{f"return/{r}": float(v) for r, v in ep.role_returns.items()},
    }
    return stats_message(f"episode/{ep.worker_id}", values)


def decode_episode(msg: Message) -> EpisodeRecord:
    worker, v = _parse(msg, "episode")
    name = v.get("map")
    if not isinstance(name, str) or not 0 < len(name) <= MAX_NAME:
        raise CodecError(f"episode map name invalid: {name!r}")
    length = int(_number(v, "length", integer=True))
    if length < 0:
        raise CodecError(f"episode length negative: {length}")
    if not isinstance(v.get("terminated"), bool) or not isinstance(v.get("collision"), bool):
        raise CodecError("episode terminated/collision must be booleans")
    roles = {k.split("/", 1)[1]: float(_number(v, k)) for k in v if k.startswith("return/")}
    return EpisodeRecord(
        map=name,
        length=length,
        cumulative_reward=float(_number(v, "cumulative_reward")),
        terminated=v["terminated"],
        collision=v["collision"],
        worker_id=worker,
        role_returns=roles,
    )


def encode_steps(worker_id: str, seq: int, steps: int):
    return stats_message(f"steps/{worker_id}", {"seq": int(seq), "steps": int(steps)})


def decode_steps(msg: Message) -> tuple[str, int, int]:
    worker, v = _parse(msg, "steps")
    seq, steps = int(_number(v, "seq", integer=True)), int(_number(v, "steps", integer=True))
    if not 0 <= steps <= 10_000_000:
        raise CodecError(f"steps out of range: {steps}")
    return worker, seq, steps


def encode_scalars(kind: str, source: str, values: dict[str, float]):
    return stats_message(f"{kind}/{source}", {k: float(v) for k, v in values.items() if math.isfinite(v)})


def decode_scalars(msg: Message, kind: str) -> tuple[str, dict[str, float]]:
    source, v = _parse(msg, kind)
    return source, {k: float(_number(v, k)) for k in v}
