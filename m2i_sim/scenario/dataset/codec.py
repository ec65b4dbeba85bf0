"""Shard files: scenes encoded as one .npz of plain arrays, and decoded back with every array checked.

Shard layout (one .npz, no pickled objects; every array listed in `_SCHEMA`): per-scene
arrays have one row per scene; ragged data is concatenated over scenes (or roads) with an
`*_offsets` array of length count + 1, so that item i is `flat[offsets[i]:offsets[i + 1]]`.
Track arrays are flattened per scene from (A, T) to (A * T,) and concatenated. Float tracks and
map points are stored as float32, `dt_s` as float64. Identical road maps (by content hash) are
stored once per shard; scenes sharing one get the same `RoadMap` object back. Scene ids and
sources are a JSON document stored as a uint8 array. Zip entries carry a fixed timestamp, so the
same scenes always give byte-identical shards (and sha256).
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from m2i_sim.atomic_write import write_atomically
from m2i_sim.errors import DatasetError, ScenarioError, SpecError
from m2i_sim.scenario.types import AGENT_FIELDS, STATE_FIELDS, Relation, RoadMap, Scenario, TrafficLights, Tracks

FORMAT_VERSION = 1  # of the shards and of the manifest (`Manifest.format_version`)

_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)  # fixed, so that equal content gives equal bytes

# ---------------------------------------------------------------------------------------------
# Shard encoding
# ---------------------------------------------------------------------------------------------

_I8, _I64, _F32, _F64, _B, _U8 = (np.dtype(t) for t in ("int8", "int64", "float32", "float64", "bool", "uint8"))

# name -> (dtype, trailing shape). Leading dimension: scenes, roads or a ragged concatenation.
_SCHEMA: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "format_version": (_I64, ()),
    "meta_json": (_U8, ()),
    # per scene (N rows)
    "num_steps": (_I64, ()), "dt_s": (_F64, ()), "current_index": (_I64, ()),
    "interacting": (_I64, (2,)), "relation": (_I64, (2,)), "relation_known": (_B, ()),
    "road_index": (_I64, ()), "has_traffic_lights": (_B, ()),
    # agents, concatenated over scenes
    "agent_offsets": (_I64, ()), "length_m": (_F32, ()), "width_m": (_F32, ()),
    "agent_type": (_I8, ()), "track_id": (_I64, ()),
    # (A, T) tracks flattened per scene, concatenated over scenes
    "track_offsets": (_I64, ()), "x_m": (_F32, ()), "y_m": (_F32, ()), "heading_rad": (_F32, ()),
    "vx_mps": (_F32, ()), "vy_mps": (_F32, ()), "valid": (_B, ()),
    "predict_offsets": (_I64, ()), "tracks_to_predict": (_I64, ()),
    # traffic lights: (S,) lanes and (T, S) states flattened, per scene
    "light_offsets": (_I64, ()), "light_lane_id": (_I64, ()), "light_stop_point_m": (_F32, (2,)),
    "light_state_offsets": (_I64, ()), "light_state": (_I64, ()),
    # distinct road maps of the shard (R of them)
    "road_point_offsets": (_I64, ()), "road_points_m": (_F32, (2,)),
    "road_line_offsets": (_I64, ()), "road_polyline_type": (_I8, ()), "road_polyline_id": (_I64, ()),
    "road_start_offsets": (_I64, ()), "road_polyline_start": (_I64, ()),
    "road_successor_offsets": (_I64, ()), "road_lane_successors": (_I64, (2,)),
}
_PER_SCENE = ("num_steps", "dt_s", "current_index", "interacting", "relation", "relation_known",
              "road_index", "has_traffic_lights")
# offsets array -> (what it counts: "scenes" or "roads", the arrays it indexes)
_GROUPS: dict[str, tuple[str, tuple[str, ...]]] = {
    "agent_offsets": ("scenes", AGENT_FIELDS),
    "track_offsets": ("scenes", STATE_FIELDS),
    "predict_offsets": ("scenes", ("tracks_to_predict",)),
    "light_offsets": ("scenes", ("light_lane_id", "light_stop_point_m")),
    "light_state_offsets": ("scenes", ("light_state",)),
    "road_point_offsets": ("roads", ("road_points_m",)),
    "road_line_offsets": ("roads", ("road_polyline_type", "road_polyline_id")),
    "road_start_offsets": ("roads", ("road_polyline_start",)),
    "road_successor_offsets": ("roads", ("road_lane_successors",)),
}


def _pack(name: str, parts: Sequence[np.ndarray]) -> np.ndarray:
    """Concatenate per-item arrays into the schema dtype of `name`: (sum n_i, *trailing)."""
    dtype, trailing = _SCHEMA[name]
    if not parts:
        return np.zeros((0, *trailing), dtype)
    return np.concatenate([np.asarray(p).astype(dtype, copy=False).reshape(-1, *trailing) for p in parts])


def _offsets(lengths: Sequence[int]) -> np.ndarray:
    """(n + 1,) int64 start offsets of items of the given lengths."""
    return np.concatenate([[0], np.cumsum(np.asarray(lengths, np.int64))]).astype(np.int64)


def _road_arrays(road: RoadMap) -> dict[str, np.ndarray]:
    """A road's arrays in their stored dtypes."""
    return {
        "road_points_m": road.points_m.astype(_F32, copy=False).reshape(-1, 2),
        "road_polyline_start": road.polyline_start.astype(_I64, copy=False),
        "road_polyline_type": road.polyline_type.astype(_I8, copy=False),
        "road_polyline_id": road.polyline_id.astype(_I64, copy=False),
        "road_lane_successors": road.lane_successors.astype(_I64, copy=False).reshape(-1, 2),
    }


def road_content_hash(road: RoadMap) -> str:
    """sha256 hex digest of a road's stored content (dtypes, shapes and values after the cast)."""
    digest = hashlib.sha256()
    for name, array in _road_arrays(road).items():
        digest.update(f"{name}:{array.dtype.str}:{array.shape};".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def encode_shard(scenes: Sequence[Scenario]) -> dict[str, np.ndarray]:
    """The arrays of one shard (see the module docstring and `_SCHEMA`)."""
    if not scenes:
        raise SpecError("write_shard: scenes: a shard holds at least one scene")
    for i, scene in enumerate(scenes):
        if not isinstance(scene, Scenario):
            raise SpecError(f"write_shard: scenes[{i}]: expected Scenario, got {type(scene).__name__}")
    road_index_of: dict[str, int] = {}
    roads: list[RoadMap] = []
    scene_road: list[int] = []
    for scene in scenes:
        key = road_content_hash(scene.road)
        if key not in road_index_of:
            road_index_of[key] = len(roads)
            roads.append(scene.road)
        scene_road.append(road_index_of[key])

    tracks = [scene.tracks for scene in scenes]
    lights = [scene.traffic_lights for scene in scenes]
    no_lanes = np.zeros(0, np.int64)
    relations = [scene.relation if scene.relation is not None else Relation.none() for scene in scenes]
    meta = {"scenario_id": [s.scenario_id for s in scenes], "source": [s.source for s in scenes]}
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array([FORMAT_VERSION], np.int64),
        "meta_json": np.frombuffer(json.dumps(meta).encode("utf-8"), np.uint8).copy(),
        "num_steps": np.array([t.num_steps for t in tracks], np.int64),
        "dt_s": np.array([float(s.dt_s) for s in scenes], np.float64),
        "current_index": np.array([int(s.current_index) for s in scenes], np.int64),
        "interacting": _pack("interacting", [s.interacting for s in scenes]),
        "relation": np.array([[r.influencer, r.reactor] for r in relations], np.int64).reshape(-1, 2),
        "relation_known": np.array([s.relation is not None for s in scenes], bool),
        "road_index": np.array(scene_road, np.int64),
        "has_traffic_lights": np.array([tl is not None for tl in lights], bool),
        "agent_offsets": _offsets([t.num_agents for t in tracks]),
        "track_offsets": _offsets([t.num_agents * t.num_steps for t in tracks]),
        "predict_offsets": _offsets([len(s.tracks_to_predict) for s in scenes]),
        "tracks_to_predict": _pack("tracks_to_predict", [s.tracks_to_predict for s in scenes]),
        "light_offsets": _offsets([0 if tl is None else len(tl.lane_id) for tl in lights]),
        "light_lane_id": _pack("light_lane_id", [no_lanes if tl is None else tl.lane_id for tl in lights]),
        "light_stop_point_m": _pack("light_stop_point_m", [np.zeros((0, 2)) if tl is None else tl.stop_point_m
                                                           for tl in lights]),
        "light_state_offsets": _offsets([0 if tl is None else tl.state.size for tl in lights]),
        "light_state": _pack("light_state", [no_lanes if tl is None else tl.state.ravel() for tl in lights]),
    }
    for name in AGENT_FIELDS:
        arrays[name] = _pack(name, [getattr(t, name) for t in tracks])
    for name in STATE_FIELDS:
        arrays[name] = _pack(name, [getattr(t, name).ravel() for t in tracks])
    road_parts = [_road_arrays(road) for road in roads]
    for name in ("road_points_m", "road_polyline_type", "road_polyline_id", "road_polyline_start",
                 "road_lane_successors"):
        arrays[name] = _pack(name, [part[name] for part in road_parts])
    arrays["road_point_offsets"] = _offsets([len(r.points_m) for r in roads])
    arrays["road_line_offsets"] = _offsets([r.num_polylines for r in roads])
    arrays["road_start_offsets"] = _offsets([r.num_polylines + 1 for r in roads])
    arrays["road_successor_offsets"] = _offsets([len(r.lane_successors) for r in roads])
    return arrays


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An .npz archive (readable by `np.load`) with fixed zip timestamps: same arrays, same bytes."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
    return buffer.getvalue()


def write_shard(path: str | Path, scenes: list[Scenario]) -> str:
    """Write `scenes` as one shard file at `path`, atomically.

    Returns:
      the sha256 hex digest of the written file.
    """
    data = _npz_bytes(encode_shard(scenes))
    write_atomically(Path(path), lambda handle: handle.write(data))
    return hashlib.sha256(data).hexdigest()


# ---------------------------------------------------------------------------------------------
# Shard decoding
# ---------------------------------------------------------------------------------------------


def _load_arrays(data: bytes, name: str) -> dict[str, np.ndarray]:
    """Every schema array of an .npz held in `data`, dtype and trailing shape checked."""
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise DatasetError(f"{name}: damaged shard or not a shard: not a readable zip (.npz) archive "
                           f"(truncated or foreign content)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            missing = sorted(set(_SCHEMA) - set(archive.files))
            if missing:
                raise DatasetError(f"{name}: damaged shard: missing arrays {', '.join(missing)}")
            arrays = {key: archive[key] for key in _SCHEMA}
    except DatasetError:
        raise
    except Exception as error:  # noqa: BLE001 - any failure decoding untrusted bytes means a damaged file
        raise DatasetError(f"{name}: damaged shard: cannot read ({type(error).__name__}: {error})") from error
    for key, (dtype, trailing) in _SCHEMA.items():
        array = arrays[key]
        if array.dtype != dtype or array.ndim != 1 + len(trailing) or array.shape[1:] != trailing:
            want = "(*" + "".join(f", {d}" for d in trailing) + ")"
            raise DatasetError(f"{name}: damaged shard: array {key} is {array.dtype}{array.shape}, "
                               f"expected {dtype}{want}")
    return arrays


def _check_offsets(name: str, arrays: Mapping[str, np.ndarray], counts: Mapping[str, int]) -> None:
    for key, (counted, members) in _GROUPS.items():
        offsets = arrays[key]
        if offsets.shape != (counts[counted] + 1,):
            raise DatasetError(f"{name}: inconsistent offsets: {key} has {len(offsets)} entries, "
                               f"expected {counts[counted] + 1} ({counted} + 1)")
        if offsets[0] != 0 or (np.diff(offsets) < 0).any():
            raise DatasetError(f"{name}: inconsistent offsets: {key} must start at 0 and never decrease")
        for member in members:
            if offsets[-1] != len(arrays[member]):
                raise DatasetError(f"{name}: inconsistent offsets: {key} ends at {int(offsets[-1])} "
                                   f"but {member} has {len(arrays[member])} rows")


def _cut(arrays: Mapping[str, np.ndarray], key: str, offsets: str, index: int) -> np.ndarray:
    """Item `index` of the ragged array `key`, copied."""
    start, end = arrays[offsets][index], arrays[offsets][index + 1]
    return arrays[key][start:end].copy()


def _decode_roads(arrays: Mapping[str, np.ndarray], num_roads: int) -> list[RoadMap]:
    roads = []
    for r in range(num_roads):
        roads.append(RoadMap(
            points_m=_cut(arrays, "road_points_m", "road_point_offsets", r),
            polyline_start=_cut(arrays, "road_polyline_start", "road_start_offsets", r),
            polyline_type=_cut(arrays, "road_polyline_type", "road_line_offsets", r),
            polyline_id=_cut(arrays, "road_polyline_id", "road_line_offsets", r),
            lane_successors=_cut(arrays, "road_lane_successors", "road_successor_offsets", r),
        ))
    return roads


def _decode_scene(arrays: Mapping[str, np.ndarray], meta: Mapping[str, list[str]], roads: Sequence[RoadMap],
                  i: int, name: str) -> Scenario:
    num_agents = int(arrays["agent_offsets"][i + 1] - arrays["agent_offsets"][i])
    num_steps = int(arrays["num_steps"][i])
    if num_steps < 1 or arrays["track_offsets"][i + 1] - arrays["track_offsets"][i] != num_agents * num_steps:
        raise DatasetError(f"{name}: inconsistent offsets: scene {i} has {num_agents} agents x {num_steps} steps "
                           f"but track_offsets give {int(arrays['track_offsets'][i + 1] - arrays['track_offsets'][i])}")
    road_index = int(arrays["road_index"][i])
    if not 0 <= road_index < len(roads):
        raise DatasetError(f"{name}: scene {i}: road_index {road_index} out of range for {len(roads)} roads")
    lights = None
    num_lanes = int(arrays["light_offsets"][i + 1] - arrays["light_offsets"][i])
    num_states = int(arrays["light_state_offsets"][i + 1] - arrays["light_state_offsets"][i])
    if bool(arrays["has_traffic_lights"][i]):
        if num_states != num_lanes * num_steps:
            raise DatasetError(f"{name}: inconsistent offsets: scene {i} has {num_lanes} signal lanes x "
                               f"{num_steps} steps but light_state_offsets give {num_states}")
        lights = TrafficLights(
            lane_id=_cut(arrays, "light_lane_id", "light_offsets", i),
            state=_cut(arrays, "light_state", "light_state_offsets", i).reshape(num_steps, num_lanes),
            stop_point_m=_cut(arrays, "light_stop_point_m", "light_offsets", i),
        )
    elif num_lanes or num_states:
        raise DatasetError(f"{name}: inconsistent offsets: scene {i} has no traffic lights but light data")
    tracks = Tracks(
        **{field: _cut(arrays, field, "track_offsets", i).reshape(num_agents, num_steps) for field in STATE_FIELDS},
        **{field: _cut(arrays, field, "agent_offsets", i) for field in AGENT_FIELDS},
    )
    influencer, reactor = arrays["relation"][i].tolist()
    return Scenario(
        scenario_id=meta["scenario_id"][i],
        source=meta["source"][i],
        tracks=tracks,
        road=roads[road_index],
        interacting=arrays["interacting"][i].copy(),
        relation=Relation(influencer, reactor) if bool(arrays["relation_known"][i]) else None,
        dt_s=float(arrays["dt_s"][i]),
        current_index=int(arrays["current_index"][i]),
        tracks_to_predict=_cut(arrays, "tracks_to_predict", "predict_offsets", i),
        traffic_lights=lights,
    )


def _decode_meta(arrays: Mapping[str, np.ndarray], num_scenes: int, name: str) -> dict[str, list[str]]:
    try:
        meta = json.loads(arrays["meta_json"].tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(f"{name}: damaged shard: meta_json is not valid JSON ({error})") from error
    for key in ("scenario_id", "source"):
        values = meta.get(key) if isinstance(meta, dict) else None
        if not (isinstance(values, list) and len(values) == num_scenes and all(isinstance(v, str) for v in values)):
            raise DatasetError(f"{name}: damaged shard: meta_json.{key} must be a list of {num_scenes} strings")
    return meta


def decode_shard(data: bytes, name: str) -> list[Scenario]:
    """The scenes of a shard held in memory; `name` (the file) appears in every error."""
    arrays = _load_arrays(data, name)
    version = arrays["format_version"].tolist()
    if version != [FORMAT_VERSION]:
        raise DatasetError(f"{name}: shard format version {version}, this build reads [{FORMAT_VERSION}]")
    num_scenes = len(arrays["num_steps"])
    for key in _PER_SCENE:
        if len(arrays[key]) != num_scenes:
            raise DatasetError(f"{name}: inconsistent offsets: {key} has {len(arrays[key])} rows "
                               f"for {num_scenes} scenes")
    num_roads = len(arrays["road_point_offsets"]) - 1
    if num_roads < 0:
        raise DatasetError(f"{name}: inconsistent offsets: road_point_offsets is empty")
    _check_offsets(name, arrays, {"scenes": num_scenes, "roads": num_roads})
    meta = _decode_meta(arrays, num_scenes, name)
    try:
        roads = _decode_roads(arrays, num_roads)
    except ScenarioError as error:
        raise DatasetError(f"{name}: damaged shard: road map: {error}") from error
    scenes = []
    for i in range(num_scenes):
        try:
            scenes.append(_decode_scene(arrays, meta, roads, i, name))
        except ScenarioError as error:
            raise DatasetError(f"{name}: damaged shard: scene {i}: {error}") from error
    return scenes


def read_shard_bytes(path: Path) -> bytes:
    """The bytes of a file; a `DatasetError` naming it when it cannot be read."""
    try:
        return path.read_bytes()
    except OSError as error:
        raise DatasetError(f"{path}: cannot read ({error.strerror or error})") from error


def read_shard(path: str | Path) -> list[Scenario]:
    """The scenes of one shard file, structure checked (use `iter_dataset` to check sha256 too)."""
    path = Path(path)
    return decode_shard(read_shard_bytes(path), str(path))
