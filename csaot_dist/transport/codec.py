"""Message codec: safetensors arrays plus a small string metadata header, validated before use.

Wire format (docs/design.md, "Transport"): one safetensors buffer whose ``__metadata__`` carries at least
``schema`` (the wire schema version) and ``kind`` (``fragment``, ``weights``, ``stats``, ...). Nothing
is ever pickled. ``decode`` treats its input as hostile: every way a payload can be wrong (too big,
truncated, not safetensors, a dtype numpy cannot hold, a header that lies about offsets, a missing or
foreign schema) ends in :class:`CodecError` and in nothing else, so a receiver can count and drop it.

The typed helpers build and check the three message kinds of the system:

- ``fragment``: :class:`~csaot_dist.fragment.Fragment` via ``to_arrays``/``from_arrays``;
- ``weights``: a role's float32 tensors with their policy ``version`` and exploration ``epsilon``;
- ``stats``: a few JSON scalars (episode length, reward, map, ...) in ``meta["values"]``, plus
  optional small arrays.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import safetensors
import safetensors.numpy

from csaot_dist.fragment import SCHEMA_VERSION, Fragment, FragmentError

__all__ = [
    "SCHEMA_VERSION",
    "CodecError",
    "SchemaMismatch",
    "Message",
    "Weights",
    "Stats",
    "encode",
    "decode",
    "weights_message",
    "parse_weights",
    "stats_message",
    "parse_stats",
    "fragment_message",
    "parse_fragment",
]

# safetensors dtype codes that numpy holds natively. bfloat16/float8 have no numpy dtype and numpy
# object arrays cannot be in safetensors at all, so anything outside this table is rejected.
_DTYPES: dict[str, np.dtype] = {
    "BOOL": np.dtype(np.bool_),
    "U8": np.dtype(np.uint8),
    "I8": np.dtype(np.int8),
    "U16": np.dtype(np.uint16),
    "I16": np.dtype(np.int16),
    "U32": np.dtype(np.uint32),
    "I32": np.dtype(np.int32),
    "U64": np.dtype(np.uint64),
    "I64": np.dtype(np.int64),
    "F16": np.dtype(np.float16),
    "F32": np.dtype(np.float32),
    "F64": np.dtype(np.float64),
}
_NUMPY_OK = frozenset(_DTYPES.values())
# The JSON header of our largest message (a few hundred weight tensors) is tens of KB; a cap keeps
# a hostile header from costing more than a bounded parse.
MAX_HEADER_BYTES = 4 * 1024 * 1024
REQUIRED_META = ("schema", "kind")


class CodecError(ValueError):
    """A payload that cannot be used: malformed, truncated, oversized or of the wrong schema/kind."""


class SchemaMismatch(CodecError):
    """A well-formed message of another wire schema: its sender runs another version of this package."""


@dataclass
class Message:
    arrays: dict[str, np.ndarray]
    meta: dict[str, str]
    key: str = ""  # the bus key it arrived on, relative to csaot/{run}/ ("" when decoded directly)
    nbytes: int = 0  # size of the encoded payload

    @property
    def kind(self) -> str:
        return self.meta["kind"]


# -------------------------------------------------------------------------------------- generic
def encode(arrays: Mapping[str, np.ndarray], meta: Mapping[str, str]) -> bytes:
    """Serialise arrays + string metadata. Raises ValueError/TypeError for inputs we would not accept
    on the other side (so a sender learns of its bug instead of every receiver rejecting it)."""
    for k in REQUIRED_META:
        if not meta.get(k):
            raise ValueError(f"message meta needs a non-empty {k!r}, got {dict(meta)!r}")
    bad_meta = {k: type(v).__name__ for k, v in meta.items() if not isinstance(k, str) or not isinstance(v, str)}
    if bad_meta:
        raise TypeError(f"message meta keys and values must be str, got {bad_meta}")
    if "__metadata__" in arrays:
        raise ValueError("'__metadata__' is reserved by safetensors and cannot name an array")
    out: dict[str, np.ndarray] = {}
    for name, a in arrays.items():
        if not isinstance(a, np.ndarray):
            raise TypeError(f"array {name!r} must be a numpy array, got {type(a).__name__}")
        if a.dtype not in _NUMPY_OK:
            allowed = sorted(str(d) for d in _NUMPY_OK)
            raise TypeError(f"array {name!r}: dtype {a.dtype} cannot be sent (allowed: {allowed})")
        out[name] = a if a.flags.c_contiguous else a.copy(order="C")  # ascontiguousarray would make 0-d 1-d
    return safetensors.numpy.save(out, metadata=dict(meta))


def decode(payload: bytes | bytearray | memoryview, *, max_bytes: int, kind: str | None = None) -> Message:
    """Validate and decode a payload from the network; raises CodecError for anything unusable.

    ``kind``, when given, is the only message kind accepted (a weights message on a trajectory key
    is as wrong as garbage).
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise CodecError(f"payload must be bytes, got {type(payload).__name__}")
    payload = bytes(payload)
    n = len(payload)
    if n > max_bytes:  # before touching the content: an oversized message costs nothing to reject
        raise CodecError(f"payload of {n} bytes exceeds the limit of {max_bytes} bytes")
    meta = _check_header(payload)
    if meta["schema"] != SCHEMA_VERSION:
        raise SchemaMismatch(f"unsupported schema {meta['schema']!r} (this build speaks {SCHEMA_VERSION!r})")
    if kind is not None and meta["kind"] != kind:
        raise CodecError(f"expected a {kind!r} message, got {meta['kind']!r}")
    try:
        arrays = safetensors.numpy.load(payload)
    except (safetensors.SafetensorError, ValueError, TypeError, OverflowError, MemoryError) as e:
        raise CodecError(f"payload is not valid safetensors: {e}") from e
    for name, a in arrays.items():
        # safetensors copies raw bytes into numpy bools; anything but 0/1 is not a bool.
        if a.dtype == np.bool_ and a.size and a.view(np.uint8).max() > 1:
            raise CodecError(f"array {name!r}: bool array holds bytes other than 0 and 1")
    return Message(arrays=arrays, meta=meta, nbytes=n)


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        raise CodecError("safetensors header has duplicate keys")
    return d


def _check_header(payload: bytes) -> dict[str, str]:
    """Check the safetensors header (length prefix, JSON, dtypes, offsets) and return its metadata."""
    if len(payload) < 8:
        raise CodecError(f"payload truncated: {len(payload)} bytes, a safetensors header needs at least 8")
    hlen = int.from_bytes(payload[:8], "little")
    if hlen > len(payload) - 8:
        raise CodecError(f"payload truncated: header claims {hlen} bytes, only {len(payload) - 8} follow")
    if hlen > MAX_HEADER_BYTES:
        raise CodecError(f"safetensors header of {hlen} bytes exceeds {MAX_HEADER_BYTES}")
    try:
        header = json.loads(payload[8 : 8 + hlen].decode("utf-8"), object_pairs_hook=_reject_duplicates)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise CodecError(f"safetensors header is not valid JSON: {e}") from e
    if not isinstance(header, dict):
        raise CodecError(f"safetensors header must be a JSON object, got {type(header).__name__}")
    meta = header.pop("__metadata__", None)
    if not isinstance(meta, dict):
        raise CodecError("message has no metadata (schema, kind)")
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise CodecError("message metadata keys and values must be strings")
    missing = [k for k in REQUIRED_META if not meta.get(k)]
    if missing:
        raise CodecError(f"message metadata lacks {missing}")
    data_len = len(payload) - 8 - hlen
    spans = []
    for name, info in header.items():
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise CodecError(f"array {name!r}: header entry must hold exactly dtype, shape, data_offsets")
        dtype, shape, offsets = info["dtype"], info["shape"], info["data_offsets"]
        if dtype not in _DTYPES:
            raise CodecError(f"array {name!r}: dtype {dtype!r} not allowed (allowed: {sorted(_DTYPES)})")
        if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
            raise CodecError(f"array {name!r}: shape must be a list of non-negative ints, got {shape!r}")
        if not (
            isinstance(offsets, list)
            and len(offsets) == 2
            and all(type(o) is int for o in offsets)
            and 0 <= offsets[0] <= offsets[1] <= data_len
        ):
            raise CodecError(f"array {name!r}: data_offsets {offsets!r} outside the {data_len}-byte data section")
        if offsets[1] - offsets[0] != math.prod(shape) * _DTYPES[dtype].itemsize:
            raise CodecError(f"array {name!r}: {offsets[1] - offsets[0]} bytes do not hold {dtype}{shape}")
        spans.append(offsets)
    spans.sort()
    end = 0
    for begin, stop in spans:  # safetensors requires the arrays to tile the data section exactly
        if begin != end:
            raise CodecError(f"safetensors data section has a gap or overlap at byte {begin}")
        end = stop
    if end != data_len:
        raise CodecError(f"safetensors data section is {data_len} bytes, arrays cover {end}")
    return meta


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


# --------------------------------------------------------------------------------------- fragment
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
