"""Decode a serialized WOMD `Scenario` proto (waymo.open_dataset, proto2) into a project `Scenario`.

The schema is ours: the field numbers below are those of the dataset's scenario.proto / map.proto
(see docs/womd_format.md). Unknown fields are skipped; a known field with the wrong wire type, a
truncated value or inconsistent counts raise `DecodeError`.

What the result holds:
- tracks: every `Track`, (A, T) float32 states; T = number of timestamps. Invalid states keep the
  file's finite filler values (0 where a field is absent) with valid=False;
- `dt_s` from the timestamps (snapped to 0.1 s within 1%), `current_index` from `current_time_index`;
- map: lane centres, road lines, road edges (polylines), stop signs (1 point at `position`),
  crosswalks / speed bumps / driveways (polygons, closed by repeating the first point); features
  without points are skipped. `lane_successors` are the (lane id, exit lane id) pairs as listed;
- traffic lights: the union of signal lanes over all steps (sorted by id), state 0 where a lane is
  not reported at a step, the first reported stop point other than (0, 0) (an absent stop point
  reads as (0, 0)); None when no step reports any lane;
- `interacting`: see `scene_assembly.interacting_pair` (objects_of_interest when exactly two);
- `relation=None`: WOMD carries no relation labels.

All ObjectStates of all tracks, and all MapPoints of the map, are collected while scanning and
decoded in one batch each (see `wire.decode_elements`).
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from m2i_sim.scenario.types import RoadMap, RoadType, Scenario, TrafficLights, Tracks
from m2i_sim.scenario.womd import scene_assembly
from m2i_sim.scenario.womd.wire import (COLLECTED, I64, LEN, VARINT, DecodeError, Field, ScalarKind, Schema, Spans,
                                        as_int32, as_int64, decode_elements, double_at, expect,
                                        packed_fixed, packed_varints, scan, text_at)

# ObjectState: 2/3 center_x/y (double), 5/6 length/width, 8 heading, 9/10 velocity_x/y (float), 11 valid
# (4 center_z and 7 height are listed so that a wrong wire type there is caught too).
_STATE: dict[int, ScalarKind] = {2: "double", 3: "double", 4: "double", 5: "float", 6: "float",
                                 7: "float", 8: "float", 9: "float", 10: "float", 11: "bool"}
# MapPoint: 1/2/3 x/y/z (double).
_POINT: dict[int, ScalarKind] = {1: "double", 2: "double", 3: "double"}
# TrafficSignalLaneState: 1 lane (int64), 2 state (enum), 3 stop_point (MapPoint).
_LANE_STATE: Schema = {1: "int64", 2: "int32", 3: _POINT}
# MapFeature oneof member -> (RoadType, field number of its points inside the member, closed polygon).
_MAP_KINDS: dict[int, tuple[RoadType, int, bool]] = {
    3: (RoadType.LANE_CENTER, 8, False),
    4: (RoadType.ROAD_LINE, 2, False),
    5: (RoadType.ROAD_EDGE, 2, False),
    7: (RoadType.STOP_SIGN, 2, False),  # StopSign.position: one MapPoint
    8: (RoadType.CROSSWALK, 1, True),
    9: (RoadType.SPEED_BUMP, 1, True),
    10: (RoadType.DRIVEWAY, 1, True),
}
_MEMBER_NAMES = {3: "LaneCenter", 4: "RoadLine", 5: "RoadEdge", 7: "StopSign", 8: "Crosswalk", 9: "SpeedBump",
                 10: "Driveway"}
_LANE = 3
_STOP_SIGN = 7
_LANE_EXITS = 10


@dataclasses.dataclass(frozen=True)
class _Track:
    track_id: int
    object_type: int
    num_states: int


@dataclasses.dataclass(frozen=True)
class _Feature:
    feature_id: int
    road_type: RoadType
    closed: bool
    first_point: int  # its points are rows first_point : first_point + num_points of the map's points
    num_points: int
    exits: list[int]  # exit lane ids (lanes only)


def _ints(buf: bytes, entries: list[Field], context: str, field: int, int32: bool) -> list[int]:
    """Values of a repeated integer field given as packed and/or unpacked entries."""
    out: list[int] = []
    for _, wire_type, a, b in entries:
        expect(context, field, wire_type, VARINT, LEN)
        if wire_type == VARINT:
            out.append(as_int32(a) if int32 else as_int64(a))
        else:
            values = packed_varints(buf, a, b)
            out.extend((values.astype(np.int32) if int32 else values).tolist())
    return out


def _collected(context: str, field: int, wire_type: int, count: int) -> int:
    """The number of elements a COLLECTED entry stands for (other wire types are an error)."""
    expect(context, field, wire_type, COLLECTED)
    return count


def _decode_track(buf: bytes, start: int, stop: int, states: Spans) -> _Track:
    track_id, object_type, num_states = 0, 0, 0
    for field, wire_type, a, _ in scan(buf, start, stop, collect={3: states}):
        if field == 1:
            expect("Track", 1, wire_type, VARINT)
            track_id = as_int32(a)
        elif field == 2:
            expect("Track", 2, wire_type, VARINT)
            object_type = as_int32(a)
        elif field == 3:
            num_states += _collected("Track", 3, wire_type, a)
    return _Track(track_id, object_type, num_states)


def _decode_map_feature(buf: bytes, start: int, stop: int, points: Spans) -> _Feature | None:
    feature_id = 0
    member: tuple[int, int, int] | None = None  # (field, start, stop) of the oneof member; last wins
    for field, wire_type, a, b in scan(buf, start, stop):
        if field == 1:
            expect("MapFeature", 1, wire_type, VARINT)
            feature_id = as_int64(a)
        elif field in _MAP_KINDS:
            expect("MapFeature", field, wire_type, LEN)
            member = (field, a, b)
    if member is None:
        return None
    kind, a, b = member
    road_type, points_field, closed = _MAP_KINDS[kind]
    context = _MEMBER_NAMES[kind]
    first = len(points)
    num_points = 0
    exits: list[int] = []
    lane_ids: list[Field] = []
    for field, wire_type, fa, fb in scan(buf, a, b, collect={points_field: points}):
        if field == points_field:
            num_points += _collected(context, field, wire_type, fa)
        elif kind == _LANE and field == _LANE_EXITS:
            lane_ids.append((field, wire_type, fa, fb))
        elif kind == _STOP_SIGN and field == 1:
            expect(context, 1, wire_type, VARINT, LEN)
    if kind == _LANE:
        exits = _ints(buf, lane_ids, context, _LANE_EXITS, int32=False)
    if kind == _STOP_SIGN and num_points > 1:  # a singular message given twice: the last one counts
        first, num_points = first + num_points - 1, 1
    if num_points == 0:
        return None
    return _Feature(feature_id, road_type, closed, first, num_points, exits)


def _road_map(buf: bytes, features: list[_Feature], points: Spans) -> RoadMap:
    columns = decode_elements(buf, points, _POINT)
    xy = scene_assembly.as_float32(np.stack([columns[(1,)], columns[(2,)]], axis=1))  # (P, 2)
    polylines = []
    for feature in features:
        line = xy[feature.first_point : feature.first_point + feature.num_points]
        if not np.isfinite(line).all():
            raise DecodeError(f"MapFeature {feature.feature_id}: map point not finite in float32")
        if feature.closed and line.shape[0] > 1 and not np.array_equal(line[0], line[-1]):
            line = np.concatenate([line, line[:1]], axis=0)
        polylines.append(line)
    ids = [f.feature_id for f in features]
    if len(set(ids)) != len(ids):
        duplicate = collections.Counter(ids).most_common(1)[0][0]
        raise DecodeError(f"map feature id {duplicate} appears more than once")
    successors = [(f.feature_id, e) for f in features for e in f.exits]
    return RoadMap.from_polylines(polylines, [f.road_type for f in features], ids,
                                  np.asarray(successors, np.int64).reshape(-1, 2))


def _traffic_lights(buf: bytes, steps: list[tuple[int, int]], num_steps: int) -> TrafficLights | None:
    """TrafficLights from the spans of the DynamicMapState messages (one per step)."""
    if len(steps) > num_steps:
        raise DecodeError(f"{len(steps)} dynamic map states for {num_steps} timestamps")
    lane_states = Spans()
    step_of: list[int] = []  # (R,) the step of each collected lane state
    for step, (start, stop) in enumerate(steps):
        for field, wire_type, a, _ in scan(buf, start, stop, collect={1: lane_states}):
            if field == 1:
                step_of.extend([step] * _collected("DynamicMapState", 1, wire_type, a))
    if not step_of:
        return None
    reports = decode_elements(buf, lane_states, _LANE_STATE)  # key -> (R,)
    lanes, column = np.unique(reports[(1,)], return_inverse=True)  # (S,), (R,)
    state = np.zeros((num_steps, lanes.size), np.int64)
    state[np.asarray(step_of), column] = reports[(2,)]  # a lane reported twice in a step: the last wins
    stop_xy = scene_assembly.as_float32(np.stack([reports[(3, 1)], reports[(3, 2)]], axis=1))  # (R, 2)
    if not np.isfinite(stop_xy).all():
        raise DecodeError("traffic signal stop point is not finite")
    given = (stop_xy != 0).any(axis=1)  # an absent stop point reads as (0, 0)
    stop_point = np.zeros((lanes.size, 2), np.float32)
    for j in range(lanes.size):
        rows = np.flatnonzero((column == j) & given)
        if rows.size:
            stop_point[j] = stop_xy[rows[0]]
    return TrafficLights(lane_id=lanes.astype(np.int64), state=state, stop_point_m=stop_point)


@dataclasses.dataclass
class _Parts:
    """What one pass over the top-level fields gathers (a local builder, not shared)."""

    timestamps: list[float] = dataclasses.field(default_factory=list)
    tracks: list[_Track] = dataclasses.field(default_factory=list)
    states: Spans = dataclasses.field(default_factory=Spans)
    interest: list[Field] = dataclasses.field(default_factory=list)
    predict: list[int] = dataclasses.field(default_factory=list)
    features: list[_Feature] = dataclasses.field(default_factory=list)
    points: Spans = dataclasses.field(default_factory=Spans)
    dynamic: list[tuple[int, int]] = dataclasses.field(default_factory=list)
    scenario_id: str = ""
    sdc: int | None = None
    current_index: int = 0


def _required_prediction(buf: bytes, start: int, stop: int) -> int:
    index = 0
    for field, wire_type, a, _ in scan(buf, start, stop):
        if field in (1, 2):
            expect("RequiredPrediction", field, wire_type, VARINT)
            if field == 1:
                index = as_int32(a)
    return index


def _gather(buf: bytes) -> _Parts:
    parts = _Parts()
    for field, wire_type, a, b in scan(buf, 0, len(buf)):
        if field == 1:
            expect("Scenario", 1, wire_type, I64, LEN)
            if wire_type == I64:
                parts.timestamps.append(double_at(buf, a))
            else:
                parts.timestamps.extend(packed_fixed(buf, a, b, "<f8").tolist())
        elif field == 2:
            expect("Scenario", 2, wire_type, LEN)
            parts.tracks.append(_decode_track(buf, a, b, parts.states))
        elif field == 4:
            parts.interest.append((field, wire_type, a, b))
        elif field == 5:
            expect("Scenario", 5, wire_type, LEN)
            parts.scenario_id = text_at(buf, a, b)
        elif field == 6:
            expect("Scenario", 6, wire_type, VARINT)
            parts.sdc = as_int32(a)
        elif field == 7:
            expect("Scenario", 7, wire_type, LEN)
            parts.dynamic.append((a, b))
        elif field == 8:
            expect("Scenario", 8, wire_type, LEN)
            feature = _decode_map_feature(buf, a, b, parts.points)
            if feature is not None:
                parts.features.append(feature)
        elif field == 10:
            expect("Scenario", 10, wire_type, VARINT)
            parts.current_index = as_int32(a)
        elif field == 11:
            expect("Scenario", 11, wire_type, LEN)
            parts.predict.append(_required_prediction(buf, a, b))
    return parts


def decode_scenario(buf: bytes, source: str) -> Scenario:
    """The project `Scenario` of one serialized WOMD `Scenario` proto; `DecodeError` if malformed."""
    parts = _gather(buf)
    states = decode_elements(buf, parts.states, _STATE)  # field -> (A * T,); wire damage shows first
    tracks = parts.tracks
    if not tracks:
        raise DecodeError("Scenario has no tracks")
    num_steps = len(parts.timestamps) if parts.timestamps else tracks[0].num_states
    for k, track in enumerate(tracks):
        if track.num_states != num_steps:
            raise DecodeError(f"track {k} (id {track.track_id}) has {track.num_states} states for "
                              f"{num_steps} timestamps")
    if num_steps == 0:
        raise DecodeError("Scenario has no time steps")
    current_index = parts.current_index
    if not 0 <= current_index < num_steps:
        raise DecodeError(f"current_time_index {current_index} is outside the {num_steps} steps")
    num_agents = len(tracks)
    ids = [t.track_id for t in tracks]
    if len(set(ids)) != num_agents:
        raise DecodeError("track ids are not unique")
    bad = [i for i in parts.predict if not 0 <= i < num_agents]
    if bad:
        raise DecodeError(f"tracks_to_predict: track index {bad[0]} is not below {num_agents}")
    index_of = {track_id: i for i, track_id in enumerate(ids)}
    interest_ids = _ints(buf, parts.interest, "Scenario", 4, int32=True)
    missing = [i for i in interest_ids if i not in index_of]
    if missing:
        raise DecodeError(f"objects_of_interest: track id {missing[0]} is not a track of the scene")

    def column(field: int) -> np.ndarray:  # (A, T)
        return states[(field,)].reshape(num_agents, num_steps)

    valid = column(11)
    x = scene_assembly.finite_states("center_x", column(2), valid)
    y = scene_assembly.finite_states("center_y", column(3), valid)
    heading = scene_assembly.finite_states("heading", column(8), valid)
    vx = scene_assembly.finite_states("velocity_x", column(9), valid)
    vy = scene_assembly.finite_states("velocity_y", column(10), valid)
    types = scene_assembly.agent_types(np.asarray([t.object_type for t in tracks]))
    length, width = scene_assembly.box_sizes(column(5), column(6), valid, types, current_index)
    interest = np.asarray([index_of[i] for i in interest_ids], np.int64)
    predict = np.asarray(parts.predict, np.int64)
    sdc = parts.sdc if parts.sdc is not None and 0 <= parts.sdc < num_agents else None
    return Scenario(
        scenario_id=parts.scenario_id,
        source=source,
        tracks=Tracks(x_m=x, y_m=y, heading_rad=heading, vx_mps=vx, vy_mps=vy, valid=valid,
                      length_m=length, width_m=width, agent_type=types, track_id=np.asarray(ids, np.int64)),
        road=_road_map(buf, parts.features, parts.points),
        interacting=scene_assembly.interacting_pair(interest, predict, sdc, x, y, valid, current_index),
        relation=None,
        dt_s=scene_assembly.step_seconds(np.asarray(parts.timestamps)),
        current_index=int(current_index),
        tracks_to_predict=predict,
        traffic_lights=_traffic_lights(buf, parts.dynamic, num_steps),
    )
