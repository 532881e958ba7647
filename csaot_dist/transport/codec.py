"""Message codec: safetensors arrays plus a small string metadata header, validated before use.

Wire format (docs/design.md, "Transport"): one safetensors buffer whose ``__metadata__`` carries at least
``schema`` (the wire schema version) and ``kind`` (``fragment``, ``weights``, ``stats``, ...). Nothing
is ever pickled. ``decode`` treats its input as hostile: every way a payload can be wrong (too big,
truncated, not safetensors, a dtype numpy cannot hold, a header that lies about offsets, a missing or
foreign schema) ends in :class:`CodecError` and in nothing else, so a receiver can count and drop it.

The codec knows no message types: the system's (fragments, observations, weights, stats) and their
keys are ``runtime/messages.py``'s, which passes its wire ``schema`` and the ``kind`` a key carries.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import safetensors
import safetensors.numpy

__all__ = ["CodecError", "Message", "SchemaMismatch", "decode", "encode"]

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


def decode(
    payload: bytes | bytearray | memoryview, *, max_bytes: int, kind: str | None = None, schema: str | None = None
) -> Message:
    """Validate and decode a payload from the network; raises CodecError for anything unusable.

    ``kind``, when given, is the only message kind accepted (a weights message on a trajectory key
    is as wrong as garbage); ``schema``, the only wire schema (``SchemaMismatch`` otherwise).
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise CodecError(f"payload must be bytes, got {type(payload).__name__}")
    payload = bytes(payload)
    n = len(payload)
    if n > max_bytes:  # before touching the content: an oversized message costs nothing to reject
        raise CodecError(f"payload of {n} bytes exceeds the limit of {max_bytes} bytes")
    meta = _check_header(payload)
    if schema is not None and meta["schema"] != schema:
        raise SchemaMismatch(f"unsupported schema {meta['schema']!r} (this build speaks {schema!r})")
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
