"""Decode the WOMD `tf.Example` variant (the "motion tf_example" files) into a project `Scenario`.

Schema (ours, proto3): Example{1 features: Features}; Features{1 feature: map<string, Feature>},
each map entry a message {1 key: string, 2 value: Feature}; Feature{oneof 1 bytes_list,
2 float_list, 3 int64_list}, each list {1 value: repeated}, packed or not (both are accepted).

How the scene is built (shapes: N agent slots, T = past + 1 + future steps, P roadgraph samples):
- states from `state/{past,current,future}/{x,y,bbox_yaw,velocity_x,velocity_y,length,width,valid}`,
  each (N * steps,) agent-major; x, y and valid are required for every group that is present
  (`current` must be), the other keys read as 0 when absent;
- slots kept: those with `state/id` > -1 or valid at any step (padding slots have id -1 and are
  never valid); a kept slot without an id gets the id -(slot + 1);
- `state/type` float codes 1 vehicle, 2 pedestrian, 3 cyclist (others: see `agent_types`);
- `state/objects_of_interest`, `state/tracks_to_predict`, `state/is_sdc`: per-slot flags (> 0);
- `dt_s` from `state/*/timestamp_micros` (median step between valid consecutive states);
- map from `roadgraph_samples/{xyz,type,id,valid}`: valid samples, consecutive samples with the
  same (id, type) form one polyline; types 1-3 lane centre, 6-13 road line, 15-16 road edge,
  17 stop sign, 18 crosswalk, 19 speed bump (closed like polygons); others skipped. A polyline id
  seen before gets a fresh id above all others. No lane connectivity in this format;
- traffic lights from `traffic_light_state/{past,current,future}/{id,state,valid,x,y}`, (steps, 16)
  step-major, when their step counts match the tracks'; the union of valid lane ids;
- `scenario/id`.
"""

from __future__ import annotations

import numpy as np

from m2i_sim.scenario.types import DT_S, AgentType, RoadMap, RoadType, Scenario, TrafficLights, Tracks
from m2i_sim.scenario.womd import scene_assembly
from m2i_sim.scenario.womd.wire import (I32, LEN, VARINT, DecodeError, as_int64, expect, float_at,
                                        packed_fixed, packed_varints, read_span, read_tag, scan, text_at)

FeatureValue = np.ndarray | list[bytes]  # float32 (float_list), int64 (int64_list) or raw bytes
_GROUPS = ("past", "current", "future")
_ROADGRAPH_TYPES: dict[int, RoadType] = {
    **{code: RoadType.LANE_CENTER for code in (1, 2, 3)},
    **{code: RoadType.ROAD_LINE for code in range(6, 14)},
    15: RoadType.ROAD_EDGE, 16: RoadType.ROAD_EDGE,
    17: RoadType.STOP_SIGN, 18: RoadType.CROSSWALK, 19: RoadType.SPEED_BUMP,
}
_CLOSED = (RoadType.CROSSWALK, RoadType.SPEED_BUMP)
_MAX_EXACT_FLOAT_ID = 2.0**24  # float32 ids are exact up to here
_MAX_FRESH_ID = 2**62


def looks_like_example(buf: bytes) -> bool:
    """Whether a record is laid out as a tf.Example rather than a Scenario proto.

    Rule: the first top-level field is field 1, length-delimited; the field after it, if any, is
    field 1 too; and its content starts with a map entry (field 1, length-delimited) whose own
    first field is a field-1 string key of valid UTF-8. A Scenario's field 1 is its timestamps
    (doubles: 64-bit, or packed length-delimited) and is followed by tracks (field 2), so it fails.
    """
    try:
        end = len(buf)
        field, wire_type, pos = read_tag(buf, 0, end)
        if (field, wire_type) != (1, LEN):
            return False
        start, stop = read_span(buf, pos, end)
        if stop < end and read_tag(buf, stop, end)[:2] != (1, LEN):
            return False
        field, wire_type, pos = read_tag(buf, start, stop)
        if (field, wire_type) != (1, LEN):
            return False
        entry_start, entry_stop = read_span(buf, pos, stop)
        field, wire_type, pos = read_tag(buf, entry_start, entry_stop)
        if (field, wire_type) != (1, LEN):
            return False
        key_start, key_stop = read_span(buf, pos, entry_stop)
        text_at(buf, key_start, key_stop)
    except DecodeError:
        return False
    return True


def _list_values(buf: bytes, kind: int, start: int, stop: int) -> FeatureValue:
    """The values of a BytesList (kind 1), FloatList (2) or Int64List (3) message."""
    names = {1: "BytesList", 2: "FloatList", 3: "Int64List"}
    raw: list[bytes] = []
    parts: list[np.ndarray] = []
    singles: list[float | int] = []
    for field, wire_type, a, b in scan(buf, start, stop):
        if field != 1:
            continue
        if kind == 1:
            expect(names[kind], 1, wire_type, LEN)
            raw.append(bytes(buf[a:b]))
        elif kind == 2:
            expect(names[kind], 1, wire_type, LEN, I32)
            if wire_type == LEN:
                parts.append(packed_fixed(buf, a, b, "<f4"))
            else:
                singles.append(float_at(buf, a))
        else:
            expect(names[kind], 1, wire_type, LEN, VARINT)
            if wire_type == LEN:
                parts.append(packed_varints(buf, a, b))
            else:
                singles.append(as_int64(a))
    if kind == 1:
        return raw
    dtype = np.float32 if kind == 2 else np.int64
    if singles:  # keep the order of packed and unpacked pieces only in the all-one-style case
        parts.append(np.asarray(singles, dtype))
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype)


def _feature(buf: bytes, start: int, stop: int) -> FeatureValue:
    value: FeatureValue = np.zeros(0, np.float32)
    for field, wire_type, a, b in scan(buf, start, stop):
        if field in (1, 2, 3):
            expect("Feature", field, wire_type, LEN)
            value = _list_values(buf, field, a, b)  # a oneof: the last wins
    return value


def decode_features(buf: bytes) -> dict[str, FeatureValue]:
    """The feature map of a serialized tf.Example: key -> float32 / int64 array or list of bytes."""
    features: dict[str, FeatureValue] = {}
    for field, wire_type, a, b in scan(buf, 0, len(buf)):
        if field != 1:
            continue
        expect("Example", 1, wire_type, LEN)
        for entry, entry_wire, ea, eb in scan(buf, a, b):
            if entry != 1:
                continue
            expect("Features", 1, entry_wire, LEN)
            key, value = "", np.zeros(0, np.float32)  # a missing value: an empty list
            for inner, inner_wire, ia, ib in scan(buf, ea, eb):
                if inner == 1:
                    expect("Features.feature entry", 1, inner_wire, LEN)
                    key = text_at(buf, ia, ib)
                elif inner == 2:
                    expect("Features.feature entry", 2, inner_wire, LEN)
                    value = _feature(buf, ia, ib)
            features[key] = value
    return features


def _numeric(features: dict[str, FeatureValue], key: str, required: bool = True) -> np.ndarray | None:
    value = features.get(key)
    if value is None:
        if required:
            raise DecodeError(f"tf.Example has no feature {key!r}")
        return None
    if isinstance(value, list):
        raise DecodeError(f"feature {key!r} holds bytes where numbers are expected")
    return value


def _integers(value: np.ndarray, key: str) -> np.ndarray:
    """(n,) int64 of an id / code feature, which may come as a float_list (as `state/id` does)."""
    if value.dtype.kind == "f":
        if not (np.isfinite(value).all() and (np.abs(value) < _MAX_EXACT_FLOAT_ID).all()):
            raise DecodeError(f"feature {key!r} holds a value that is not a usable id or code")
        return np.round(value).astype(np.int64)
    return value.astype(np.int64)


def _grouped(features: dict[str, FeatureValue], name: str, num_slots: int, steps: dict[str, int],
             required: bool) -> np.ndarray:
    """(N, T) float64 values of `state/<group>/<name>` over the present groups, 0 when absent."""
    columns = []
    for group, num_steps in steps.items():
        key = f"state/{group}/{name}"
        value = _numeric(features, key, required)
        if value is None:
            columns.append(np.zeros((num_slots, num_steps)))
            continue
        if value.size != num_slots * num_steps:
            raise DecodeError(f"feature {key!r} has {value.size} values, expected {num_slots} x {num_steps}")
        columns.append(value.reshape(num_slots, num_steps).astype(np.float64))
    return np.concatenate(columns, axis=1)


def _road_map(features: dict[str, FeatureValue]) -> RoadMap:
    xyz = _numeric(features, "roadgraph_samples/xyz", required=False)
    if xyz is None or xyz.size == 0:
        return RoadMap.from_polylines([], [])
    if xyz.size % 3:
        raise DecodeError(f"roadgraph_samples/xyz has {xyz.size} values, not a multiple of 3")
    num_points = xyz.size // 3
    codes = _numeric(features, "roadgraph_samples/type")
    ids = _numeric(features, "roadgraph_samples/id")
    given = _numeric(features, "roadgraph_samples/valid", required=False)
    valid = np.ones(num_points, bool) if given is None else given
    assert codes is not None and ids is not None  # required above
    for key, value in (("type", codes), ("id", ids), ("valid", valid)):
        if value.size != num_points:
            raise DecodeError(f"roadgraph_samples/{key} has {value.size} values for {num_points} samples")
    keep = valid.reshape(-1) > 0
    points = scene_assembly.as_float32(xyz.reshape(num_points, 3)[keep, :2])  # (P, 2)
    codes = _integers(np.asarray(codes).reshape(-1)[keep], "roadgraph_samples/type")
    ids = _integers(np.asarray(ids).reshape(-1)[keep], "roadgraph_samples/id")
    if not np.isfinite(points).all():
        raise DecodeError("roadgraph_samples/xyz holds a valid sample that is not finite in float32")
    if points.shape[0] == 0:
        return RoadMap.from_polylines([], [])
    breaks = np.flatnonzero((np.diff(ids) != 0) | (np.diff(codes) != 0)) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [points.shape[0]]])
    polylines, types, line_ids = [], [], []
    used: set[int] = set()
    fresh = int(ids.max()) + 1
    if fresh > _MAX_FRESH_ID:
        raise DecodeError("roadgraph_samples/id values are out of range")
    for a, b in zip(starts.tolist(), stops.tolist()):
        road_type = _ROADGRAPH_TYPES.get(int(codes[a]))
        if road_type is None:
            continue
        line = points[a:b]
        if road_type in _CLOSED and line.shape[0] > 1 and not np.array_equal(line[0], line[-1]):
            line = np.concatenate([line, line[:1]], axis=0)
        line_id = int(ids[a])
        if line_id in used:
            line_id, fresh = fresh, fresh + 1
        used.add(line_id)
        polylines.append(line)
        types.append(road_type)
        line_ids.append(line_id)
    return RoadMap.from_polylines(polylines, types, line_ids)


def _traffic_lights(features: dict[str, FeatureValue], steps: dict[str, int]) -> TrafficLights | None:
    """Lights when every track group has light arrays of matching step count, else None."""
    per_key: dict[str, list[np.ndarray]] = {name: [] for name in ("id", "state", "valid", "x", "y")}
    for group, num_steps in steps.items():
        for name, parts in per_key.items():
            value = _numeric(features, f"traffic_light_state/{group}/{name}", required=False)
            if value is None or num_steps == 0 or value.size % num_steps:
                return None
            parts.append(value.reshape(num_steps, -1))
    try:
        arrays = {name: np.concatenate(parts, axis=0) for name, parts in per_key.items()}  # (T, 16)
    except ValueError:
        return None  # groups disagree on the number of signals
    if len({a.shape for a in arrays.values()}) != 1:
        return None
    valid = arrays["valid"] > 0
    arrays["id"] = _integers(np.where(valid, arrays["id"], 0), "traffic_light_state/*/id")
    arrays["state"] = _integers(np.where(valid, arrays["state"], 0), "traffic_light_state/*/state")
    lanes = np.unique(arrays["id"][valid])
    if lanes.size == 0:
        return None
    state = np.zeros((valid.shape[0], lanes.size), np.int64)
    stop_point = np.zeros((lanes.size, 2), np.float32)
    steps_, slots = np.nonzero(valid)
    columns = np.searchsorted(lanes, arrays["id"][steps_, slots])
    state[steps_, columns] = arrays["state"][steps_, slots]
    xy = scene_assembly.as_float32(np.stack([arrays["x"][steps_, slots], arrays["y"][steps_, slots]], axis=1))
    if not np.isfinite(xy).all():
        raise DecodeError("traffic_light_state holds a non-finite valid stop point")
    first = np.unique(columns, return_index=True)[1]  # first report of each lane
    stop_point[columns[first]] = xy[first]
    return TrafficLights(lane_id=lanes, state=state, stop_point_m=stop_point)


def _step_seconds(features: dict[str, FeatureValue], num_slots: int, steps: dict[str, int],
                  valid: np.ndarray) -> float:
    if any(f"state/{g}/timestamp_micros" not in features for g in steps):
        return DT_S
    micros = _grouped(features, "timestamp_micros", num_slots, steps, required=True)  # (N, T)
    both = valid[:, 1:] & valid[:, :-1]
    if not both.any():
        return DT_S
    return scene_assembly.snap_step(float(np.median(np.diff(micros, axis=1)[both])) * 1e-6)


def decode_example(buf: bytes, source: str) -> Scenario:
    """The project `Scenario` of one serialized WOMD tf.Example; `DecodeError` if malformed."""
    features = decode_features(buf)
    current_x = _numeric(features, "state/current/x")
    slot_ids = _numeric(features, "state/id", required=False)
    num_slots = current_x.size if slot_ids is None else slot_ids.size  # type: ignore[union-attr]
    if num_slots == 0:
        raise DecodeError("tf.Example has no agent slots")
    steps: dict[str, int] = {}
    for group in _GROUPS:
        x = _numeric(features, f"state/{group}/x", required=group == "current")
        if x is not None:
            if x.size % num_slots:
                raise DecodeError(f"state/{group}/x has {x.size} values for {num_slots} slots")
            steps[group] = x.size // num_slots
    valid_all = _grouped(features, "valid", num_slots, steps, required=True) > 0  # (N, T)
    ids_all = np.full(num_slots, -1, np.int64) if slot_ids is None else _integers(slot_ids, "state/id")
    keep = (ids_all > -1) | valid_all.any(axis=1)  # (N,) the slot rule of the module docstring
    slots = np.flatnonzero(keep)
    valid = valid_all[slots]
    current_index = steps.get("past", 0)

    def states(name: str, required: bool) -> np.ndarray:  # (A, T) float32, filler made finite
        values = _grouped(features, name, num_slots, steps, required)[slots]
        return scene_assembly.finite_states(f"state/*/{name}", values, valid)

    x, y = states("x", True), states("y", True)
    track_ids = np.where(ids_all[slots] > -1, ids_all[slots], -(slots + 1)).astype(np.int64)
    if np.unique(track_ids).size != track_ids.size:
        raise DecodeError("state/id: agent ids are not unique")

    def flags(key: str) -> np.ndarray:  # (A,) bool per kept slot, all False when absent
        value = _numeric(features, key, required=False)
        if value is None:
            return np.zeros(slots.size, bool)
        if value.size != num_slots:
            raise DecodeError(f"{key} has {value.size} values for {num_slots} slots")
        return value.reshape(-1)[slots] > 0

    type_codes = _numeric(features, "state/type", required=False)
    if type_codes is None:
        types = np.full(slots.size, AgentType.UNSET, np.int8)
    else:
        if type_codes.size != num_slots:
            raise DecodeError(f"state/type has {type_codes.size} values for {num_slots} slots")
        codes = np.nan_to_num(type_codes.reshape(-1)[slots].astype(np.float64), nan=0.0)  # -1: padding
        types = scene_assembly.agent_types(np.round(codes).clip(0, 99).astype(np.int64))
    length, width = scene_assembly.box_sizes(states("length", False), states("width", False), valid, types,
                                             current_index)
    predict = np.flatnonzero(flags("state/tracks_to_predict"))
    sdc_flags = np.flatnonzero(flags("state/is_sdc"))
    scenario_id = features.get("scenario/id")
    if isinstance(scenario_id, list) and scenario_id:
        try:
            name = scenario_id[0].decode("utf-8")
        except UnicodeDecodeError:
            raise DecodeError("scenario/id is not valid UTF-8") from None
    else:
        name = ""
    return Scenario(
        scenario_id=name,
        source=source,
        tracks=Tracks(x_m=x, y_m=y, heading_rad=states("bbox_yaw", False),
                      vx_mps=states("velocity_x", False), vy_mps=states("velocity_y", False), valid=valid,
                      length_m=length, width_m=width, agent_type=types, track_id=track_ids),
        road=_road_map(features),
        interacting=scene_assembly.interacting_pair(np.flatnonzero(flags("state/objects_of_interest")), predict,
                                                    int(sdc_flags[0]) if sdc_flags.size else None,
                                                    x, y, valid, current_index),
        relation=None,
        dt_s=_step_seconds(features, num_slots, steps, valid_all),
        current_index=current_index,
        tracks_to_predict=predict.astype(np.int64),
        traffic_lights=_traffic_lights(features, steps),
    )
