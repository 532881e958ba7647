"""Codec: round trips, and hostile payloads that must end in CodecError and nothing else."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from csaot_dist.env.truth import PRIVILEGED_DIM, TRUTH_DIM
from csaot_dist.fragment import SCHEMA_VERSION, TEACHER_DIM, Fragment, FragmentError
from csaot_dist.runtime.messages import (
    fragment_message,
    parse_fragment,
    parse_stats,
    parse_weights,
    stats_message,
    weights_message,
)
from csaot_dist.transport import codec
from csaot_dist.transport.codec import CodecError, SchemaMismatch, encode


def decode(payload, **kw):
    """The codec as the runtime's buses use it: this build's wire schema only."""
    return codec.decode(payload, schema=SCHEMA_VERSION, **kw)


LIMIT = 1 << 20


def test_the_codec_knows_no_schema_unless_told() -> None:
    """Bare, the codec moves any well-formed message (the transport knows no message types); told the
    wire schema, it refuses another one as a SchemaMismatch, told apart from damage."""
    foreign = encode({"x": np.ones(2, np.float32)}, {"schema": "99", "kind": "anything"})
    assert codec.decode(foreign, max_bytes=LIMIT).meta["kind"] == "anything"
    with pytest.raises(SchemaMismatch, match="unsupported schema '99'"):
        codec.decode(foreign, max_bytes=LIMIT, schema=SCHEMA_VERSION)


FAST = settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def make_fragment(T: int = 4, hw: tuple[int, int] = (8, 8), seed: int = 0, role: str = "navigation") -> Fragment:
    rng = np.random.default_rng(seed)
    f32 = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    return Fragment(
        role=role,
        worker_id="w0",
        seq=seed,
        frame=rng.integers(0, 256, (T, *hw, 3), dtype=np.uint8),
        vec=f32(T, 3),
        extra=f32(T, 6),
        action=f32(T, 2),
        logprob=f32(T),
        logprob_pi=f32(T),
        value=f32(T),
        reward=f32(T),
        done=np.arange(T) == T - 1,
        terminated=np.zeros(T, bool),
        start=np.arange(T) == 0,
        h0=f32(16),
        c0=f32(16),
        bootstrap_value=f32(1),
        policy_version=np.full(T, 3, np.int64),
        episode_id=np.zeros(T, np.int64),
        truth=f32(T, TRUTH_DIM),
        privileged=f32(T, PRIVILEGED_DIM),
        teacher=f32(T, TEACHER_DIM),
        teacher_drove=np.zeros(T, np.bool_),
        teacher_labelled=np.zeros(T, np.bool_),
        features=f32(T, 0),
    )


def valid_payload() -> bytes:
    return encode(*fragment_message(make_fragment()))


def test_round_trip_dtypes_and_shapes() -> None:
    arrays = {
        "f32": np.arange(12, dtype=np.float32).reshape(3, 4),
        "f64": np.array([1.5, -2.0]),
        "f16": np.ones((2, 2, 2), np.float16),
        "u8": np.arange(256, dtype=np.uint8),
        "i64": np.array([-(2**62), 2**62], np.int64),
        "i32": np.array(-7, np.int32),  # 0-d
        "b": np.array([True, False, True]),
        "empty": np.zeros((5, 0), np.float32),
        "strided": np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2],  # non-contiguous input
    }
    meta = {"schema": SCHEMA_VERSION, "kind": "test", "note": "ünïcode ok"}
    msg = decode(encode(arrays, meta), max_bytes=LIMIT)
    assert msg.meta == meta and msg.kind == "test"
    assert set(msg.arrays) == set(arrays)
    for k, a in arrays.items():
        assert msg.arrays[k].dtype == a.dtype and msg.arrays[k].shape == a.shape
        np.testing.assert_array_equal(msg.arrays[k], a)
    assert msg.arrays["f32"].flags.writeable  # receivers may hand these to torch without copying


def test_fragment_round_trip() -> None:
    frag = make_fragment(T=32, hw=(84, 84))
    payload = encode(*fragment_message(frag))
    back = parse_fragment(decode(payload, max_bytes=LIMIT, kind="fragment"))
    assert (back.role, back.worker_id, back.seq) == (frag.role, frag.worker_id, frag.seq)
    for name in ("frame", "vec", "extra", "action", "done", "h0", "policy_version"):
        np.testing.assert_array_equal(getattr(back, name), getattr(frag, name))


def test_weights_and_stats_round_trip() -> None:
    w = parse_weights(decode(encode(*weights_message("detection", 7, 0.25, {"l.w": np.ones((2, 3))})), max_bytes=LIMIT))
    assert (w.role, w.version, w.epsilon) == ("detection", 7, 0.25) and w.tensors["l.w"].dtype == np.float32
    s = parse_stats(
        decode(
            encode(
                *stats_message("worker/1", {"el": 15, "cr": -3.5, "map": "SingleTurn"}, {"lengths": np.array([15, 12])})
            ),
            max_bytes=LIMIT,
        )
    )
    assert s.source == "worker/1" and s.values == {"el": 15, "cr": -3.5, "map": "SingleTurn"}
    assert list(s.arrays["lengths"]) == [15, 12]


def test_sender_side_errors() -> None:
    with pytest.raises(ValueError, match="kind"):
        encode({}, {"schema": SCHEMA_VERSION})
    with pytest.raises(TypeError, match="dtype object"):
        encode({"o": np.array([object()])}, {"schema": SCHEMA_VERSION, "kind": "x"})
    with pytest.raises(TypeError, match="must be str"):
        encode({}, {"schema": SCHEMA_VERSION, "kind": "x", "n": 3})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="not JSON-safe"):
        stats_message("w", {"cr": float("nan")})
    with pytest.raises(TypeError, match="only floating"):
        weights_message("r", 1, 0.1, {"steps": np.array([1])})


def _framed(header: bytes) -> bytes:
    return len(header).to_bytes(8, "little") + header


def _tamper(header_edit) -> bytes:
    """A valid payload whose JSON header was edited (length prefix recomputed)."""
    p = valid_payload()
    n = int.from_bytes(p[:8], "little")
    header = json.loads(p[8 : 8 + n])
    header_edit(header)
    h = json.dumps(header).encode()
    return len(h).to_bytes(8, "little") + h + p[8 + n :]


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"", "truncated"),
        (b"\xff" * 8 + b"{}", "truncated: header claims"),
        (_framed(b"[]"), "JSON object"),
        (_framed(b"{\xff}"), "not valid JSON"),
        (_framed(b"{}"), "no metadata"),
        (encode({}, {"schema": "99", "kind": "fragment"}), "unsupported schema '99'"),
        (_tamper(lambda h: h["__metadata__"].pop("kind")), "lacks \\['kind'\\]"),
        (_tamper(lambda h: h["action"].update(dtype="BF16")), "dtype 'BF16' not allowed"),
        (_tamper(lambda h: h["action"].update(dtype="O")), "dtype 'O' not allowed"),
        (_tamper(lambda h: h["action"].update(data_offsets=[0, 10**12])), "outside"),
        (_tamper(lambda h: h["action"].update(shape=[-1])), "non-negative"),
        (_tamper(lambda h: h["action"].update(shape=[4, 3])), "do not hold"),
        (_tamper(lambda h: h["__metadata__"].update(seq=5)), "must be strings"),
        (_framed(b"[" * 100_000), "not valid JSON"),  # RecursionError inside json
        (_framed(b'{"__metadata__":{},"__metadata__":1}'), "duplicate keys"),
    ],
)
def test_malformed_rejected_with_clear_message(payload: bytes, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        decode(payload, max_bytes=LIMIT)


def test_oversized_rejected_before_parsing() -> None:
    with pytest.raises(CodecError, match="exceeds the limit of 1024 bytes"):
        decode(b"\x00" * 1025, max_bytes=1024)  # not even safetensors: size is checked first


def test_wrong_kind_and_bad_bools() -> None:
    weights = encode(*weights_message("r", 1, 0.5, {"w": np.ones(2)}))
    with pytest.raises(CodecError, match="expected a 'fragment' message, got 'weights'"):
        decode(weights, max_bytes=LIMIT, kind="fragment")
    with pytest.raises(CodecError, match="expected a 'fragment'"):
        parse_fragment(decode(weights, max_bytes=LIMIT))
    p = bytearray(encode({"b": np.array([True, False])}, {"schema": SCHEMA_VERSION, "kind": "x"}))
    p[-1] = 7  # a "bool" byte that is neither 0 nor 1
    with pytest.raises(CodecError, match="bool"):
        decode(bytes(p), max_bytes=LIMIT)


def test_fragment_that_does_not_fit_is_rejected() -> None:
    """Parsing builds the fragment; its arrays are validated once, at the learner's door (``validate``,
    which ``RoleTrainer.add`` calls and counts as ``invalid``)."""
    arrays, meta = fragment_message(make_fragment())
    arrays["reward"] = arrays["reward"][:2]  # wrong length
    frag = parse_fragment(decode(encode(arrays, meta), max_bytes=LIMIT))
    with pytest.raises(FragmentError, match="reward: length 2"):
        frag.validate()
    arrays.pop("reward")
    with pytest.raises(CodecError, match="invalid fragment: fragment arrays: missing"):
        parse_fragment(decode(encode(arrays, meta), max_bytes=LIMIT))


def test_weights_meta_validated() -> None:
    arrays, meta = weights_message("r", 1, 0.5, {"w": np.ones(2)})
    for bad in ({"version": "x"}, {"version": "-1"}, {"epsilon": "nan"}, {"epsilon": "2"}):
        with pytest.raises(CodecError):
            parse_weights(decode(encode(arrays, {**meta, **bad}), max_bytes=LIMIT))
    with pytest.raises(CodecError, match="NaN"):
        parse_weights(decode(encode({"w": np.array([np.inf], np.float32)}, meta), max_bytes=LIMIT))


# ---------------------------------------------------------------------------- property-based
def _decode_all_ways(payload: bytes, max_bytes: int = LIMIT) -> None:
    """Decode and parse as every kind: the only exception allowed anywhere is CodecError."""
    try:
        msg = decode(payload, max_bytes=max_bytes)
    except CodecError:
        return
    for parse in (parse_fragment, parse_weights, parse_stats):
        try:
            parse(msg)
        except CodecError:
            pass


@FAST
@given(st.binary(max_size=512))
def test_random_bytes(payload: bytes) -> None:
    _decode_all_ways(payload)


@FAST
@given(st.binary(min_size=8, max_size=300))
def test_random_bytes_behind_plausible_length(body: bytes) -> None:
    # A sane length prefix gets the fuzzer past the first check into JSON/offset validation.
    _decode_all_ways(len(body).to_bytes(8, "little") + body)
    _decode_all_ways(len(body).to_bytes(8, "little") + body + b"\x00" * 16)


_VALID = [
    valid_payload(),
    encode(*weights_message("r", 2, 0.1, {"a": np.ones((2, 2)), "b": np.zeros(3)})),
    encode(*stats_message("w/1", {"el": 3}, {"x": np.arange(3)})),
]


@FAST
@given(st.sampled_from(_VALID), st.data())
def test_truncated_valid_payloads(payload: bytes, data: st.DataObject) -> None:
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(CodecError):
        decode(payload[:cut], max_bytes=LIMIT)


@FAST
@given(st.sampled_from(_VALID), st.data())
def test_bit_flipped_payloads(payload: bytes, data: st.DataObject) -> None:
    # Flips in the data section may leave a valid message; flips anywhere must never escape as
    # anything but CodecError. Bias a share of the flips into the header, where parsing happens.
    header_end = 8 + int.from_bytes(payload[:8], "little")
    buf = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.one_of(st.integers(0, header_end - 1), st.integers(0, len(buf) - 1)))
        buf[i] ^= 1 << data.draw(st.integers(0, 7))
    _decode_all_ways(bytes(buf))


@FAST
@given(st.dictionaries(st.text(max_size=8), st.text(max_size=8), max_size=4), st.binary(max_size=64))
def test_wrong_schema_or_kind_meta(meta: dict[str, str], blob: bytes) -> None:
    # Arbitrary (often incomplete) metadata around a real array.
    payload = encode_unchecked({"x": np.frombuffer(blob, np.uint8)}, meta)
    if meta.get("schema") != SCHEMA_VERSION or not meta.get("kind"):
        with pytest.raises(CodecError):
            decode(payload, max_bytes=LIMIT)
    _decode_all_ways(payload)


@FAST
@given(st.integers(1024, 4096), st.integers(1, 4096))
def test_oversized(limit: int, extra: int) -> None:
    payload = valid_payload()[:limit] + b"\x00" * extra
    if len(payload) > limit:
        with pytest.raises(CodecError, match="exceeds the limit"):
            decode(payload, max_bytes=limit)


def encode_unchecked(arrays: dict[str, np.ndarray], meta: dict[str, str]) -> bytes:
    """safetensors without encode()'s sender checks: what a buggy or hostile sender could emit."""
    import safetensors.numpy

    return safetensors.numpy.save(arrays, metadata=meta)


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=6),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
    max_leaves=12,
)
_entry = st.fixed_dictionaries(
    {
        "dtype": st.sampled_from(["F32", "U8", "BOOL", "I64", "BF16", "O", 3]),
        "shape": st.lists(st.integers(-2, 2**40), max_size=3) | _json,
        "data_offsets": st.lists(st.integers(-2, 2**40), max_size=3) | _json,
    }
)


@FAST
@given(st.dictionaries(st.text(max_size=6), _entry | _json, max_size=3), st.binary(max_size=64), st.booleans())
def test_structured_hostile_headers(entries: dict, data: bytes, with_meta: bool) -> None:
    # Well-formed JSON that lies: wrong dtypes, huge or negative shapes, offsets past the buffer.
    if with_meta:
        entries["__metadata__"] = {"schema": SCHEMA_VERSION, "kind": "fragment"}
    _decode_all_ways(_framed(json.dumps(entries).encode()) + data)
