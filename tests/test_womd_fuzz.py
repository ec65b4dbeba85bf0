"""Fuzzing the WOMD reader: whatever the bytes, the result is a scene or a FormatError / DecodeError.

Random bytes and random mutations of the three real records go through the TFRecord reader, the
record decoders and `iter_womd`; the batch element decoder and the packed-varint decoder are
compared against plain field-by-field references.
"""

from __future__ import annotations

import functools
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from m2i_sim.errors import FormatError, ScenarioError
from m2i_sim.scenario.types import Scenario
from m2i_sim.scenario.womd import decode_record, iter_womd, wire
from m2i_sim.scenario.womd.tfrecord import encode_record, iter_tfrecord

WOMD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "womd"
FILES = ("motion_data_one_scenario.tfrecord", "womd_scenario_input.tfrecord", "motion_data_one_example.tfrecord")
needs_data = pytest.mark.skipif(not all((WOMD_DIR / f).is_file() for f in FILES),
                                reason=f"the shared WOMD test files are not in {WOMD_DIR.resolve()}")
FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.cache
def real_payload(name: str) -> bytes:
    (payload,) = list(iter_tfrecord(WOMD_DIR / name))
    return payload


def decode_or_reject(payload: bytes) -> Scenario | None:
    """The scene, or None when the decoder rejected the bytes with one of its own errors."""
    try:
        return decode_record(payload, "womd/fuzz")
    except (wire.DecodeError, ScenarioError):
        return None


def stream_file(data: bytes) -> list[bytes] | None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.tfrecord"
        path.write_bytes(data)
        try:
            return list(iter_tfrecord(path))
        except FormatError as err:
            assert str(err).startswith(f"{path}: record "), err
            return None


@FUZZ
@given(st.binary(max_size=300))
def test_random_bytes_as_a_tfrecord_file(data: bytes) -> None:
    stream_file(data)


@FUZZ
@given(st.lists(st.binary(max_size=64), max_size=4), st.integers(0, 200), st.integers(0, 255))
def test_damaged_framing_is_always_a_format_error(payloads: list[bytes], where: int, flip: int) -> None:
    data = bytearray(b"".join(encode_record(p) for p in payloads))
    if data and flip:
        data[where % len(data)] ^= flip
    records = stream_file(bytes(data))
    if not payloads:
        assert records is None  # an empty file is a FormatError too
    elif flip:
        # Any one damaged byte lands in a length, a CRC or a payload, and CRC32C catches every error
        # burst up to 32 bits: the reader must say so (FormatError), never return records.
        assert records is None, f"a flip of byte {where % len(data)} by {flip:#x} was not detected"
    else:
        assert records == payloads


@pytest.mark.parametrize("flip", [0x01, 0x80, 0xFF])
def test_every_damaged_byte_of_a_small_file_is_a_format_error(flip: int) -> None:
    """Exhaustively: each byte of a two-record file (headers, CRCs, payloads), damaged in turn."""
    data = encode_record(b"first") + encode_record(b"")
    assert stream_file(data) == [b"first", b""]
    for where in range(len(data)):
        damaged = bytearray(data)
        damaged[where] ^= flip
        assert stream_file(bytes(damaged)) is None, f"byte {where} xor {flip:#x} was not detected"


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_as_a_record(payload: bytes) -> None:
    decode_or_reject(payload)


@FUZZ
@given(st.lists(st.tuples(st.integers(1, 2**29 - 1), st.sampled_from([0, 1, 2, 3, 4, 5]),
                          st.binary(max_size=12)), max_size=12))
def test_random_well_framed_fields_as_a_record(fields: list[tuple[int, int, bytes]]) -> None:
    """Messages made of syntactically plausible fields reach deeper into the decoders."""
    parts = []
    for number, wire_type, body in fields:
        head = _varint(number << 3 | wire_type)
        if wire_type == 2:
            parts.append(head + _varint(len(body)) + body)
        elif wire_type == 1:
            parts.append(head + body[:8].ljust(8, b"\x00"))
        elif wire_type == 5:
            parts.append(head + body[:4].ljust(4, b"\x00"))
        else:
            parts.append(head + body)
    decode_or_reject(b"".join(parts))


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


MUTATION = st.tuples(st.sampled_from(["flip", "set", "delete", "insert", "truncate", "duplicate"]),
                     st.floats(0, 1, allow_nan=False), st.integers(1, 255), st.integers(1, 64))


def mutate(payload: bytes, mutations: list[tuple[str, float, int, int]]) -> bytes:
    data = bytearray(payload)
    for op, where, byte, size in mutations:
        if not data:
            break
        i = min(int(where * len(data)), len(data) - 1)
        if op == "flip":
            data[i] ^= byte
        elif op == "set":
            data[i] = byte
        elif op == "delete":
            del data[i : i + size]
        elif op == "insert":
            data[i:i] = bytes([byte]) * size
        elif op == "truncate":
            del data[i:]
        else:
            data[i:i] = data[i : i + size]
    return bytes(data)


@needs_data
@FUZZ
@given(st.sampled_from(FILES), st.lists(MUTATION, min_size=1, max_size=3))
def test_mutated_real_records_decode_or_raise(name: str, mutations: list[tuple[str, float, int, int]]) -> None:
    scene = decode_or_reject(mutate(real_payload(name), mutations))
    if scene is not None:
        scene.validate()


@needs_data
@FUZZ
@given(st.sampled_from(FILES), st.integers(0, 400), st.integers(1, 255))
def test_mutations_near_the_start_of_real_records(name: str, where: int, flip: int) -> None:
    """The first bytes hold the headers of the biggest fields: flips there shift everything."""
    data = bytearray(real_payload(name))
    data[where] ^= flip
    decode_or_reject(bytes(data))


@needs_data
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(FILES), st.lists(MUTATION, min_size=1, max_size=2))
def test_mutated_records_through_iter_womd(name: str, mutations: list[tuple[str, float, int, int]]) -> None:
    payload = mutate(real_payload(name), mutations)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mutated.tfrecord"
        path.write_bytes(encode_record(payload))
        try:
            scenes = list(iter_womd(path))
        except FormatError as err:
            assert str(err).startswith(f"{path}: record 0: "), err
        else:
            assert len(scenes) == 1


# --- the fast paths against plain references ------------------------------------------------------
SCHEMA = {2: "double", 5: "float", 7: "int32", 9: "int64", 11: "bool"}
FIELD_VALUE = st.one_of(
    st.tuples(st.just(2), st.floats(allow_nan=False, width=64)),
    st.tuples(st.just(5), st.floats(allow_nan=False, width=32)),
    st.tuples(st.just(7), st.integers(-(2**31), 2**31 - 1)),
    st.tuples(st.just(9), st.integers(-(2**63), 2**63 - 1)),
    st.tuples(st.just(11), st.booleans()),
    st.tuples(st.just(12), st.integers(0, 2**64 - 1)),  # unknown varint
    st.tuples(st.just(13), st.binary(max_size=5)),  # unknown length-delimited
)


def _encode_field(number: int, value: object) -> bytes:
    if number == 2:
        return _varint(2 << 3 | 1) + struct.pack("<d", value)
    if number == 5:
        return _varint(5 << 3 | 5) + struct.pack("<f", value)
    if number == 13:
        return _varint(13 << 3 | 2) + _varint(len(value)) + value  # type: ignore[arg-type]
    return _varint(number << 3) + _varint(int(value) & (2**64 - 1))  # type: ignore[call-overload]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(FIELD_VALUE, max_size=6), max_size=30))
def test_decode_elements_matches_a_field_by_field_reference(elements: list[list[tuple[int, object]]]) -> None:
    encoded = [b"".join(_encode_field(n, v) for n, v in fields) for fields in elements]
    buf = b"\x08\x01" + b"".join(_varint(3 << 3 | 2) + _varint(len(e)) + e for e in encoded)
    spans = wire.Spans()
    wire.scan(buf, 0, len(buf), collect={3: spans})
    assert len(spans) == len(elements)
    out = wire.decode_elements(buf, spans, SCHEMA)
    for k, fields in enumerate(elements):
        last = {n: v for n, v in fields}  # proto semantics: the last value wins
        assert out[(2,)][k] == last.get(2, 0.0)
        assert out[(5,)][k] == np.float32(last.get(5, 0.0))
        assert out[(7,)][k] == last.get(7, 0)
        assert out[(9,)][k] == last.get(9, 0)
        assert out[(11,)][k] == last.get(11, False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-(2**63), 2**64 - 1), max_size=40))
def test_packed_varints_match_the_scalar_reader(values: list[int]) -> None:
    payload = b"".join(_varint(v & (2**64 - 1)) for v in values)
    expected = [wire.as_int64(v & (2**64 - 1)) for v in values]
    np.testing.assert_array_equal(wire.packed_varints(payload, 0, len(payload)), np.asarray(expected, np.int64))


# --- structural fuzzing of the tf.Example layout ---------------------------------------------------
def _encode_example(features: dict[str, np.ndarray | list[bytes]]) -> bytes:
    entries = []
    for key, value in features.items():
        if isinstance(value, list):
            body = b"".join(_varint(1 << 3 | 2) + _varint(len(v)) + v for v in value)
            kind = 1
        elif value.dtype.kind == "f":
            packed = value.astype("<f4").tobytes()
            body, kind = _varint(1 << 3 | 2) + _varint(len(packed)) + packed, 2
        else:
            packed = b"".join(_varint(int(v) & (2**64 - 1)) for v in value.tolist())
            body, kind = _varint(1 << 3 | 2) + _varint(len(packed)) + packed, 3
        feature = _varint(kind << 3 | 2) + _varint(len(body)) + body
        name = key.encode()
        entry = _varint(1 << 3 | 2) + _varint(len(name)) + name + _varint(2 << 3 | 2) + _varint(len(feature)) + feature
        entries.append(_varint(1 << 3 | 2) + _varint(len(entry)) + entry)
    inner = b"".join(entries)
    return _varint(1 << 3 | 2) + _varint(len(inner)) + inner


@functools.cache
def real_features() -> dict[str, np.ndarray | list[bytes]]:
    from m2i_sim.scenario.womd.tf_example import decode_features

    return decode_features(real_payload(FILES[2]))


REPLACEMENT = st.one_of(
    st.none(),  # drop the feature
    st.lists(st.floats(width=32), max_size=20).map(lambda v: np.asarray(v, np.float32)),
    st.lists(st.integers(-(2**63), 2**63 - 1), max_size=20).map(lambda v: np.asarray(v, np.int64)),
    st.lists(st.binary(max_size=8), max_size=2),
    st.sampled_from([0, 1, 10, 16, 80, 127, 128, 1280, 20000, 60000]).map(lambda n: np.full(n, -1.0, np.float32)),
)


@needs_data
@FUZZ
@given(st.dictionaries(st.integers(0, 200), REPLACEMENT, max_size=4))
def test_examples_with_replaced_features_decode_or_raise(changes: dict[int, object]) -> None:
    """Drop or replace a few features of the real example (keys picked by index, modulo)."""
    features = dict(real_features())
    keys = sorted(features)
    for index, value in changes.items():
        key = keys[index % len(keys)]
        if value is None:
            features.pop(key, None)
        else:
            features[key] = value  # type: ignore[assignment]
    scene = decode_or_reject(_encode_example(features))
    if scene is not None:
        scene.validate()
