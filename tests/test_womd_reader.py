"""WOMD reading without TensorFlow: CRC32C, TFRecord framing, the wire decoder, both record layouts.

The three real files live in ../shared/data/womd (research-only terms: never copied into the
repository); the facts asserted about them are those of docs/womd_format.md.
"""

from __future__ import annotations

import gzip
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import m2i_sim
from m2i_sim.errors import FormatError
from m2i_sim.scenario.types import AgentType, RoadType, Scenario
from m2i_sim.scenario.womd import decode_record, iter_womd
from m2i_sim.scenario.womd import crc32c as crc_module
from m2i_sim.scenario.womd import wire
from m2i_sim.scenario.womd.tf_example import looks_like_example
from m2i_sim.scenario.womd.tfrecord import iter_tfrecord, masked_crc32c, write_tfrecord

WOMD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "womd"
ONE_SCENARIO = WOMD_DIR / "motion_data_one_scenario.tfrecord"
SCENARIO_INPUT = WOMD_DIR / "womd_scenario_input.tfrecord"
ONE_EXAMPLE = WOMD_DIR / "motion_data_one_example.tfrecord"
needs_data = pytest.mark.skipif(
    not all(p.is_file() for p in (ONE_SCENARIO, SCENARIO_INPUT, ONE_EXAMPLE)),
    reason=f"the shared WOMD test files are not in {WOMD_DIR.resolve()}")


# --- tiny protobuf encoders for building test records ---------------------------------------------
def varint(value: int) -> bytes:
    value &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def tag(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


def len_field(field: int, payload: bytes) -> bytes:
    return tag(field, 2) + varint(len(payload)) + payload


def only_payload(path: Path) -> bytes:
    (payload,) = list(iter_tfrecord(path))
    return payload


def load_one(path: Path) -> Scenario:
    (scene,) = list(iter_womd(path))
    return scene


# --- CRC32C ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("data, expected", [
    (b"", 0x00000000),
    (b"a", 0xC1D04330),
    (b"123456789", 0xE3069283),
    (bytes(32), 0x8A9136AA),  # RFC 3720 (iSCSI) test vectors
    (b"\xff" * 32, 0x62A8AB43),
    (bytes(range(32)), 0x46DD794E),
    (bytes(range(31, -1, -1)), 0x113FDB5C),
])
def test_crc32c_known_vectors(data: bytes, expected: int) -> None:
    assert crc_module.crc32c(data) == expected


@pytest.mark.parametrize("size", [4, 511, 512, 513, 4099, 131_075, (1 << 20) + 5])
def test_crc32c_vectorised_path_matches_the_byte_loop(size: int) -> None:
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    expected = crc_module._crc_loop(0xFFFFFFFF, data) ^ 0xFFFFFFFF
    assert crc_module.crc32c(data) == expected
    assert crc_module.crc32c(memoryview(data)) == expected


def test_masked_crc_is_rotate_then_add() -> None:
    crc = crc_module.crc32c(b"123456789")
    assert masked_crc32c(b"123456789") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) % 2**32


# --- TFRecord framing ------------------------------------------------------------------------------
@pytest.mark.parametrize("compress", [False, True])
def test_tfrecord_round_trip(tmp_path: Path, compress: bool) -> None:
    payloads = [b"", b"x", bytes(range(256)) * 9, np.random.default_rng(0).bytes(70_000)]
    path = tmp_path / "r.tfrecord"
    assert write_tfrecord(path, payloads, compress=compress) == len(payloads)
    assert (path.read_bytes()[:2] == b"\x1f\x8b") == compress
    assert list(iter_tfrecord(path)) == payloads
    assert not [p for p in tmp_path.iterdir() if p.name != "r.tfrecord"]  # no temporary left behind


@needs_data
def test_gzip_round_trip_of_a_real_record(tmp_path: Path) -> None:
    payload = only_payload(SCENARIO_INPUT)
    path = tmp_path / "shard.tfrecord.gz"
    write_tfrecord(path, [payload, payload], compress=True)
    scenes = list(iter_womd(path))
    original = load_one(SCENARIO_INPUT)
    assert len(scenes) == 2
    assert all(s.scenario_id == "ee519cf571686d19" for s in scenes)
    np.testing.assert_array_equal(scenes[1].tracks.x_m, original.tracks.x_m)
    assert scenes[0].source == "womd/shard.tfrecord.gz"


def _expect_format_error(path: Path, record: int, *words: str) -> str:
    with pytest.raises(FormatError) as info:
        list(iter_womd(path))
    message = str(info.value)
    assert message.startswith(f"{path}: record {record}:"), message
    for word in words:
        assert word in message, message
    return message


@needs_data
def test_flipped_payload_bit_is_a_crc_error(tmp_path: Path) -> None:
    data = bytearray(ONE_SCENARIO.read_bytes())
    data[12 + 5000] ^= 0x10
    path = tmp_path / "flipped_payload.tfrecord"
    path.write_bytes(bytes(data))
    _expect_format_error(path, 0, "payload CRC mismatch")


@needs_data
def test_flipped_length_bit_is_a_crc_error(tmp_path: Path) -> None:
    data = bytearray(ONE_EXAMPLE.read_bytes())
    data[2] ^= 0x01
    path = tmp_path / "flipped_length.tfrecord"
    path.write_bytes(bytes(data))
    _expect_format_error(path, 0, "length CRC mismatch")


@needs_data
def test_truncated_record(tmp_path: Path) -> None:
    data = ONE_SCENARIO.read_bytes()
    path = tmp_path / "truncated.tfrecord"
    path.write_bytes(data[: len(data) // 2])
    _expect_format_error(path, 0, "exceeds")  # a plain file: the length is checked against the size
    gz = tmp_path / "truncated.tfrecord.gz"
    gz.write_bytes(gzip.compress(data)[:-4000])
    _expect_format_error(gz, 0)


@needs_data
def test_appended_partial_record(tmp_path: Path) -> None:
    data = ONE_SCENARIO.read_bytes()
    path = tmp_path / "partial.tfrecord"
    path.write_bytes(data + data[:7])
    _expect_format_error(path, 1, "truncated header")
    path.write_bytes(data + data[:200])
    _expect_format_error(path, 1, "exceeds")
    gz = tmp_path / "partial.tfrecord.gz"
    gz.write_bytes(gzip.compress(data + data[:200]))
    _expect_format_error(gz, 1, "truncated payload")


def test_empty_and_foreign_files(tmp_path: Path) -> None:
    empty = tmp_path / "empty.tfrecord"
    empty.write_bytes(b"")
    _expect_format_error(empty, 0, "empty file")
    text = tmp_path / "notes.txt"
    text.write_text("this is not a TFRecord file, just some words\n" * 3)
    _expect_format_error(text, 0, "length CRC mismatch")
    gz = tmp_path / "junk.gz"
    gz.write_bytes(b"\x1f\x8b" + b"\x00" * 30)
    _expect_format_error(gz, 0, "GZIP")


def test_too_large_length_with_a_valid_length_crc(tmp_path: Path) -> None:
    length = struct.pack("<Q", 1 << 40)
    gz = tmp_path / "huge.tfrecord.gz"
    gz.write_bytes(gzip.compress(length + struct.pack("<I", masked_crc32c(length)) + b"\x00" * 64))
    _expect_format_error(gz, 0, "exceeds the limit")


def test_missing_path_is_a_format_error(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="no such file"):
        list(iter_womd(tmp_path / "nope.tfrecord"))
    with pytest.raises(FormatError, match="no WOMD files"):
        list(iter_womd(tmp_path / "*.nothing"))


# --- wire format -----------------------------------------------------------------------------------
def test_varints_and_their_errors() -> None:
    buf = varint(300) + varint(-1) + varint(-(2**31))
    value, pos = wire.read_varint(buf, 0, len(buf))
    assert (value, pos) == (300, 2)
    value, pos = wire.read_varint(buf, pos, len(buf))
    assert pos == 12 and wire.as_int32(value) == -1 and wire.as_int64(value) == -1  # 10 bytes
    value, _ = wire.read_varint(buf, pos, len(buf))
    assert wire.as_int32(value) == -(2**31)
    with pytest.raises(wire.DecodeError, match="past the end"):
        wire.read_varint(b"\x80\x80", 0, 2)
    with pytest.raises(wire.DecodeError, match="past the end"):
        wire.read_varint(b"\x96\x01", 0, 1)  # the end of the enclosing message comes first
    with pytest.raises(wire.DecodeError, match="longer than 10"):
        wire.read_varint(b"\xff" * 11 + b"\x01", 0, 12)
    with pytest.raises(wire.DecodeError, match="past the end"):
        wire.scan(len_field(3, b"abcdef")[:-1], 0, 7)


def test_packed_values() -> None:
    values = [0, 1, 127, 128, 300, 2**40, -1, -(2**63)]
    payload = b"".join(varint(v) for v in values) * 8  # long enough for the vectorised path
    np.testing.assert_array_equal(wire.packed_varints(payload, 0, len(payload)), values * 8)
    short = b"".join(varint(v) for v in values[:4])
    np.testing.assert_array_equal(wire.packed_varints(short, 0, len(short)), values[:4])
    with pytest.raises(wire.DecodeError):
        wire.packed_varints(payload[:-1], 0, len(payload) - 1)
    doubles = np.asarray([1.5, -2.0, 1e300])
    np.testing.assert_array_equal(wire.packed_fixed(doubles.tobytes(), 0, 24, "<f8"), doubles)
    with pytest.raises(wire.DecodeError, match="multiple of 8"):
        wire.packed_fixed(doubles.tobytes(), 0, 20, "<f8")


def test_unknown_fields_and_groups_are_skipped() -> None:
    group = tag(7, 3) + tag(1, 0) + varint(5) + tag(8, 3) + tag(8, 4) + tag(7, 4)  # nested group inside
    buf = tag(1, 0) + varint(9) + group + tag(2, 5) + b"\x00\x00\x80\x3f" + len_field(3, b"hi")
    fields = wire.scan(buf, 0, len(buf))
    assert [(f, w) for f, w, _, _ in fields] == [(1, 0), (7, 3), (2, 5), (3, 2)]
    assert wire.float_at(buf, fields[2][2]) == 1.0
    with pytest.raises(wire.DecodeError, match="not closed"):
        wire.scan(tag(7, 3) + tag(1, 0) + varint(5), 0, 3)
    with pytest.raises(wire.DecodeError, match="closes group"):
        wire.scan(tag(7, 3) + tag(6, 4), 0, 2)
    with pytest.raises(wire.DecodeError, match="without a start-group"):
        wire.scan(tag(7, 4), 0, 1)


def _state(x: float, valid: bool, order: tuple[int, ...] = (2, 8, 11)) -> bytes:
    parts = {2: tag(2, 1) + struct.pack("<d", x), 8: tag(8, 5) + struct.pack("<f", x / 2),
             11: tag(11, 0) + varint(int(valid))}
    return b"".join(parts[f] for f in order)


def test_decode_elements_mixes_layouts_and_checks_wire_types() -> None:
    schema = {2: "double", 8: "float", 11: "bool"}
    elements = [_state(1.0, True), _state(2.0, False, (11,)), _state(3.0, True, (11, 8, 2)),
                _state(4.0, True), len_field(99, b"unknown") + _state(5.0, True), _state(6.0, True, (2, 2))]
    buf = b"".join(len_field(3, e) for e in elements)
    spans = wire.Spans()
    fields = wire.scan(buf, 0, len(buf), collect={3: spans})
    assert fields == [(3, wire.COLLECTED, 6, 0)]
    out = wire.decode_elements(buf, spans, schema)
    np.testing.assert_array_equal(out[(2,)], [1.0, 0.0, 3.0, 4.0, 5.0, 6.0])
    np.testing.assert_array_equal(out[(8,)], np.float32([0.5, 0.0, 1.5, 2.0, 2.5, 0.0]))
    np.testing.assert_array_equal(out[(11,)], [True, False, True, True, True, False])
    bad = len_field(3, _state(1.0, True)) + len_field(3, tag(2, 0) + varint(1))  # x as a varint
    spans = wire.Spans()
    wire.scan(bad, 0, len(bad), collect={3: spans})
    with pytest.raises(wire.DecodeError, match="field 2: varint value where the schema has 64-bit"):
        wire.decode_elements(bad, spans, schema)


# --- the shared WOMD files -------------------------------------------------------------------------
@needs_data
def test_each_shared_file_holds_one_record() -> None:
    for path in (ONE_SCENARIO, SCENARIO_INPUT, ONE_EXAMPLE):
        assert len(list(iter_tfrecord(path))) == 1


@needs_data
def test_one_scenario_file() -> None:
    scene = load_one(ONE_SCENARIO)
    tracks = scene.tracks
    assert scene.scenario_id == "637f20cafde22ff8"
    assert scene.source == "womd/motion_data_one_scenario.tfrecord"
    assert (tracks.num_steps, scene.current_index, tracks.num_agents) == (91, 10, 83)
    assert scene.dt_s == pytest.approx(0.1)
    counts = np.bincount(tracks.agent_type, minlength=5)
    assert (counts[AgentType.VEHICLE], counts[AgentType.PEDESTRIAN], counts[AgentType.CYCLIST]) == (70, 10, 3)
    assert scene.tracks_to_predict.shape == (3,)
    assert scene.relation is None
    # No objects_of_interest here: the documented fallback takes the first two tracks to predict.
    np.testing.assert_array_equal(scene.interacting, scene.tracks_to_predict[:2])
    road = scene.road
    expected = {RoadType.LANE_CENTER: 199, RoadType.ROAD_LINE: 59, RoadType.ROAD_EDGE: 28,
                RoadType.STOP_SIGN: 8, RoadType.CROSSWALK: 4, RoadType.SPEED_BUMP: 3}
    for road_type, count in expected.items():
        assert int((road.polyline_type == road_type).sum()) == count, road_type
    assert all(len(p) == 1 for p in road.polylines_of_type(RoadType.STOP_SIGN))
    assert all(np.array_equal(p[0], p[-1]) for p in road.polylines_of_type(RoadType.CROSSWALK))
    lanes = set(road.polyline_id[road.polyline_type == RoadType.LANE_CENTER].tolist())
    assert road.lane_successors.shape[0] > 0 and set(road.lane_successors[:, 0].tolist()) <= lanes
    lights = scene.traffic_lights
    assert lights is not None and lights.state.shape == (91, lights.lane_id.shape[0]) and lights.lane_id.size > 0
    assert (lights.state > 0).any() and np.abs(lights.stop_point_m).sum() > 0
    assert tracks.valid[82, 10]  # the sdc (track index 82) is observed now
    for name in ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps"):
        assert np.isfinite(getattr(tracks, name)).all()
    assert not tracks.valid.all()  # some states are invalid, with finite filler


@needs_data
def test_scenario_input_file_interacting_pair() -> None:
    scene = load_one(SCENARIO_INPUT)
    tracks = scene.tracks
    assert scene.scenario_id == "ee519cf571686d19"
    assert (tracks.num_agents, tracks.num_steps) == (257, 91)
    first, second = scene.interacting.tolist()
    assert tracks.track_id[first] == 625 and tracks.agent_type[first] == AgentType.VEHICLE
    assert tracks.track_id[second] == 2694 and tracks.agent_type[second] == AgentType.PEDESTRIAN
    assert tracks.valid[[first, second]].all()
    assert scene.traffic_lights is None  # its 91 dynamic map states report no signal


@needs_data
def test_tf_example_file() -> None:
    scene = load_one(ONE_EXAMPLE)
    tracks = scene.tracks
    assert scene.scenario_id == "a3bb37c25ce56418"
    assert (tracks.num_steps, scene.current_index) == (91, 10)
    assert scene.dt_s == pytest.approx(0.1)
    # Every one of the 128 slots has an id and is valid at some step, so all are kept (the slot
    # rule); 73 of them are valid at the current step.
    assert tracks.num_agents == 128
    assert int(tracks.valid[:, scene.current_index].sum()) == 73
    np.testing.assert_array_equal(scene.interacting, [0, 7])
    assert tracks.agent_type[0] == AgentType.VEHICLE and tracks.agent_type[7] == AgentType.CYCLIST
    assert scene.tracks_to_predict.shape == (8,)
    assert scene.road.num_polylines > 0 and scene.road.points_m.shape[0] <= 20000
    assert scene.traffic_lights is not None and scene.traffic_lights.state.shape[0] == 91
    assert (tracks.length_m > 0).all() and np.isfinite(tracks.x_m).all()


@needs_data
def test_directory_glob_and_top_level_entry_point() -> None:
    assert sorted(s.scenario_id for s in iter_womd(WOMD_DIR)) == \
        ["637f20cafde22ff8", "a3bb37c25ce56418", "ee519cf571686d19"]
    assert len(list(iter_womd(WOMD_DIR / "*scenario*.tfrecord"))) == 2
    assert [s.scenario_id for s in m2i_sim.load_womd(str(ONE_EXAMPLE))] == ["a3bb37c25ce56418"]


# --- layout variants and damaged protos ------------------------------------------------------------
def _rebuild(payload: bytes, keep: Callable[[int], bool], extra: bytes = b"", front: bytes = b"") -> bytes:
    """The payload with only the top-level fields for which keep(field) holds, plus extra bytes."""
    out = [front]
    pos = 0
    while pos < len(payload):
        field, wire_type, after = wire.read_tag(payload, pos, len(payload))
        stop = wire.skip_value(payload, after, len(payload), field, wire_type)
        if keep(field):
            out.append(payload[pos:stop])
        pos = stop
    return b"".join(out) + extra


@needs_data
def test_packed_timestamps_are_still_a_scenario() -> None:
    payload = only_payload(SCENARIO_INPUT)
    stamps = np.arange(91) * 0.1
    packed = _rebuild(payload, lambda f: f != 1, front=len_field(1, stamps.astype("<f8").tobytes()))
    assert not looks_like_example(packed)
    scene = decode_record(packed, "womd/test")
    assert scene.scenario_id == "ee519cf571686d19" and scene.tracks.num_steps == 91


@needs_data
def test_packed_objects_of_interest_and_skipped_unknowns() -> None:
    payload = only_payload(ONE_SCENARIO)
    base = decode_record(payload, "womd/test")
    ids = base.tracks.track_id[[5, 9]].tolist()
    extra = (len_field(4, b"".join(varint(i) for i in ids)) + len_field(99, b"\x01\x02\x03")
             + tag(98, 3) + tag(1, 0) + varint(1) + tag(98, 4) + tag(97, 1) + bytes(8))
    scene = decode_record(payload + extra, "womd/test")
    np.testing.assert_array_equal(scene.interacting, [5, 9])
    np.testing.assert_array_equal(scene.tracks.x_m, base.tracks.x_m)


@needs_data
@pytest.mark.parametrize("source, injected", [
    (ONE_SCENARIO, tag(5, 0) + varint(1)),  # scenario_id (a string) as a varint
    (ONE_SCENARIO, tag(10, 1) + bytes(8)),  # current_time_index (int32) as 64-bit
    (ONE_SCENARIO, len_field(2, len_field(3, tag(11, 1) + bytes(8)))),  # ObjectState.valid as 64-bit
    (ONE_EXAMPLE, len_field(1, len_field(1, len_field(1, b"state/extra") +
                                         len_field(2, len_field(2, tag(1, 0) + varint(3)))))),
])
def test_wrong_wire_type_in_a_known_field(tmp_path: Path, source: Path, injected: bytes) -> None:
    payload = only_payload(source)
    path = tmp_path / "wrong_wire.tfrecord"
    write_tfrecord(path, [payload, payload + injected])
    message = _expect_format_error(path, 1, "where the schema has")
    assert ("tf.Example" in message) == (source == ONE_EXAMPLE)


@needs_data
def test_inconsistent_scenes_are_format_errors(tmp_path: Path) -> None:
    payload = only_payload(ONE_SCENARIO)
    cases = {
        "tracks_to_predict": payload + len_field(11, tag(1, 0) + varint(5000)),
        "current_time_index": payload + tag(10, 0) + varint(91),
        "states for": payload + len_field(2, tag(1, 0) + varint(123456789) + len_field(3, _state(1.0, True))),
        "objects_of_interest": payload + tag(4, 0) + varint(999999),
        "no tracks": _rebuild(payload, lambda f: f != 2),
    }
    for words, broken in cases.items():
        path = tmp_path / "inconsistent.tfrecord"
        write_tfrecord(path, [broken])
        _expect_format_error(path, 0, words)
