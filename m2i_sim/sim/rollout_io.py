"""Rollouts on disk: a versioned `.npz` file of plain arrays plus one JSON member, no pickle.

    save_rollouts("runs/sweep/variants/v0003.rollouts.npz", {"v0003": result, "v0003-oracle": oracle})
    rollouts = load_rollouts("runs/sweep/variants/v0003.rollouts.npz")  # {label: Rollout}, in order

`save_rollout` / `load_rollout` do the same for a file of one rollout (labelled with its scene's
name). The file is a zip archive that `numpy.load(path, allow_pickle=False)` opens (and `unzip -l`
lists):

    meta.json                      UTF-8 JSON: {"format": "m2i-sim-rollouts", "version": 1,
                                   "rollouts": [one entry per rollout, in order, see below]}
    r<k>/t_s.npy                   (T,) float: rollout k's scene times
    r<k>/x_m, y_m, heading_rad, vx_mps, vy_mps, tracking_error_m .npy   (A, T) float states
    r<k>/valid.npy                 (A, T) bool
    r<k>/length_m, width_m .npy    (A,) float box sizes (the tracks' agent types and track ids are
                                   not stored: they are read back as AgentType.UNSET and 0 .. A - 1)
    r<k>/influencer_plan.npy       (5, P) float64: the scripted plan's rows t_s, x_m, y_m,
                                   heading_rad, speed_mps
    r<k>/replan_plans.npy          (5, sum of P_r) float64: every replan's plan, the same rows,
                                   concatenated in replan order
    r<k>/replan_plan_offsets.npy   (R + 1,) int64: replan r's plan is columns offsets[r]:offsets[r + 1]
    r<k>/replans/<r>/<key>.npy     an array debug value of replan r (e.g. `modes_xy_m`)

A rollout's entry in meta.json: `label`, `scene_name`, `names` (A,), `policies` (A,),
`current_index`, `influencer`, `reactor`, `wall_time_s` (null when not finite), `events` (each
`step`, `kind` (an `EventKind` value), `agents`, `text`) and `replans` (each `step`, `agent`,
`influencer` (null for none), `debug` (its JSON scalar debug values) and `debug_arrays` (the keys of
its array debug values, stored as members)). Arrays keep their dtype; the states are read back as
stored (into a `Tracks`, validated: a non-finite state or a non-positive size is a `FormatError`).

Debug values: only the keys a recording reads (`DEBUG_KEYS`: the learned policies' predicted
modes, their log-probabilities, the chosen mode, the predicted relation and what the plan was
conditioned on) are kept; others (e.g. the oracle's `acceleration_mps2`) are dropped. Of those,
None, bools, ints, finite floats and strings (numpy scalars included) go to the JSON, numeric or
bool arrays to members (a non-finite float to a 0-d float64 member, read back as that array);
values of any other type are dropped.

Members are deflated (level 1) and written atomically (`atomic_write`). Any change to the
members or the JSON fields is a new `ROLLOUTS_VERSION`; a reader refuses versions it does not know.
A damaged or foreign file, or one of another version, raises `FormatError` naming the file and
what is wrong with it (the rollout, replan or member).
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from m2i_sim.atomic_write import write_atomically
from m2i_sim.errors import FormatError, ScenarioError
from m2i_sim.policies.plan import Plan
from m2i_sim.scenario.types import MOTION_FIELDS, SIZE_FIELDS, AgentType, Tracks
from m2i_sim.sim.types import Event, EventKind, Replan, Rollout

ROLLOUTS_FORMAT = "m2i-sim-rollouts"
ROLLOUTS_VERSION = 1
META_MEMBER = "meta.json"
# The debug values a recording reads (`viz.recording`); every other debug value is dropped.
DEBUG_KEYS = ("modes_xy_m", "mode_log_probs", "chosen", "relation", "relation_log_probs", "conditioned_on")
# The (A, T) float members, in the order they are written: the tracks' motion fields, then the tracking error.
FLOAT_MEMBERS = (*MOTION_FIELDS, "tracking_error_m")
PLAN_ROWS = ("t_s", "x_m", "y_m", "heading_rad", "speed_mps")  # the rows of a (5, P) plan array
ARRAY_KINDS = "biuf"  # bool, signed and unsigned int, float: what an array debug value may hold


# ---------------------------------------------------------------------------------------------- writing
def _plan_array(plan: Plan) -> np.ndarray:
    """(5, P) float64: the plan's `PLAN_ROWS`."""
    return np.stack([np.asarray(getattr(plan, row), dtype=np.float64) for row in PLAN_ROWS])


def _json_scalar(value: Any) -> tuple[bool, Any]:
    """(True, the value as JSON) for None, bool, int, finite float, str (numpy scalars too)."""
    if value is None or isinstance(value, str):
        return True, value
    if isinstance(value, bool | np.bool_):
        return True, bool(value)
    if isinstance(value, int | np.integer):
        return True, int(value)
    if isinstance(value, float | np.floating) and math.isfinite(value):
        return True, float(value)
    return False, None


def _split_debug(debug: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A replan's kept debug values (see the module docstring): JSON scalars and arrays."""
    scalars: dict[str, Any] = {}
    arrays: dict[str, np.ndarray] = {}
    for key in DEBUG_KEYS:
        if key not in debug:
            continue
        value = debug[key]
        ok, plain = _json_scalar(value)
        if ok:
            scalars[key] = plain
        elif isinstance(value, float | np.floating):  # a non-finite float: not JSON
            arrays[key] = np.asarray(value, dtype=np.float64)
        elif isinstance(value, np.ndarray) and value.dtype.kind in ARRAY_KINDS:
            arrays[key] = value
    return scalars, arrays


def _rollout_entry(label: str, rollout: Rollout, prefix: str,
                   arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Rollout `rollout`'s meta.json entry; its arrays go into `arrays` under `prefix`."""
    arrays[f"{prefix}/t_s"] = np.asarray(rollout.t_s)
    members = {**{name: getattr(rollout.tracks, name) for name in MOTION_FIELDS},
               "tracking_error_m": rollout.tracking_error_m, "valid": rollout.tracks.valid,
               **{name: getattr(rollout.tracks, name) for name in SIZE_FIELDS}}
    for name, array in members.items():
        arrays[f"{prefix}/{name}"] = np.asarray(array)
    arrays[f"{prefix}/influencer_plan"] = _plan_array(rollout.influencer_plan)
    plans = [_plan_array(r.plan) for r in rollout.replans]
    arrays[f"{prefix}/replan_plans"] = (np.concatenate(plans, axis=1) if plans
                                        else np.zeros((len(PLAN_ROWS), 0), np.float64))
    arrays[f"{prefix}/replan_plan_offsets"] = np.cumsum([0] + [p.shape[1] for p in plans], dtype=np.int64)
    replans = []
    for r, replan in enumerate(rollout.replans):
        scalars, debug_arrays = _split_debug(replan.debug)
        for key, value in debug_arrays.items():
            arrays[f"{prefix}/replans/{r}/{key}"] = value
        replans.append({"step": int(replan.step), "agent": int(replan.agent),
                        "influencer": None if replan.influencer is None else int(replan.influencer),
                        "debug": scalars, "debug_arrays": list(debug_arrays)})
    wall_time_s = float(rollout.wall_time_s)
    return {
        "label": label, "scene_name": str(rollout.scene_name), "names": [str(n) for n in rollout.names],
        "policies": [str(p) for p in rollout.policies], "current_index": int(rollout.current_index),
        "influencer": int(rollout.influencer), "reactor": int(rollout.reactor),
        "wall_time_s": wall_time_s if math.isfinite(wall_time_s) else None,
        "events": [{"step": int(e.step), "kind": e.kind.value, "agents": [int(a) for a in e.agents], "text": e.text}
                   for e in rollout.events],
        "replans": replans,
    }


def save_rollouts(path: str | Path, rollouts: Mapping[str, Rollout]) -> Path:
    """Write rollouts (label -> Rollout, order kept) to one file, atomically; returns its path."""
    arrays: dict[str, np.ndarray] = {}
    entries = [_rollout_entry(str(label), result, f"r{k}", arrays)
               for k, (label, result) in enumerate(rollouts.items())]
    meta = json.dumps({"format": ROLLOUTS_FORMAT, "version": ROLLOUTS_VERSION, "rollouts": entries},
                      allow_nan=False, separators=(",", ":")).encode("utf-8")

    def write(handle: IO[bytes]) -> None:
        with zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
            archive.writestr(META_MEMBER, meta)
            for name, array in arrays.items():
                with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asarray(array), allow_pickle=False)

    return write_atomically(path, write)


def save_rollout(path: str | Path, rollout: Rollout) -> Path:
    """Write one rollout (labelled with its scene's name) to a file, atomically."""
    return save_rollouts(path, {rollout.scene_name: rollout})


# ---------------------------------------------------------------------------------------------- reading
class _Reader:
    """Reads one file's members and checks them, each failure a `FormatError` naming the file and where."""

    def __init__(self, path: Path, archive: Any) -> None:
        self.path = path
        self.archive = archive
        self.members = set(archive.files)

    def fail(self, where: str, what: str) -> FormatError:
        return FormatError(f"{self.path}: {where}: {what}")

    def member(self, name: str, where: str | None = None) -> Any:
        """A member's content (an array for .npy members, else bytes); damage is a `FormatError`."""
        try:
            return self.archive[name]
        except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as err:
            raise self.fail(where or name, f"member {name} is unreadable ({type(err).__name__}: {err})") from None

    def array(self, name: str, where: str, kinds: str, ndim: int | None = None) -> np.ndarray:
        if name not in self.members:
            raise self.fail(where, f"member {name}.npy is missing")
        array = self.member(name, where)
        if not isinstance(array, np.ndarray) or array.dtype.kind not in kinds:
            raise self.fail(where, f"member {name}.npy is not a {'/'.join(kinds)} array")
        if ndim is not None and array.ndim != ndim:
            raise self.fail(where, f"member {name}.npy has {array.ndim} dimensions, expected {ndim}")
        return array

    def plan(self, columns: np.ndarray, where: str) -> Plan:
        if columns.ndim != 2 or columns.shape[0] != len(PLAN_ROWS):
            raise self.fail(where, f"a plan array of shape {columns.shape}, expected ({len(PLAN_ROWS)}, P)")
        try:
            return Plan(*columns)
        except ValueError as err:
            raise self.fail(where, f"not a valid plan ({err})") from None


def _field(entry: Mapping[str, Any], key: str, types: type | tuple[type, ...], reader: _Reader, where: str) -> Any:
    if key not in entry:
        raise reader.fail(where, f"{key!r} is missing")
    value = entry[key]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise reader.fail(where, f"{key!r} is {value!r}, of the wrong type")
    if not isinstance(value, types):
        raise reader.fail(where, f"{key!r} is {value!r}, of the wrong type")
    return value


def _index(entry: Mapping[str, Any], key: str, size: int, reader: _Reader, where: str,
           optional: bool = False) -> int | None:
    value = _field(entry, key, (int, type(None)) if optional else int, reader, where)
    if value is not None and not 0 <= value < size:
        raise reader.fail(where, f"{key!r} is {value}, outside 0..{size - 1}")
    return value


def _strings(entry: Mapping[str, Any], key: str, size: int, reader: _Reader, where: str) -> tuple[str, ...]:
    values = _field(entry, key, list, reader, where)
    if len(values) != size or not all(isinstance(v, str) for v in values):
        raise reader.fail(where, f"{key!r} is not a list of {size} strings")
    return tuple(values)


def _read_events(entry: Mapping[str, Any], num_agents: int, reader: _Reader, where: str) -> tuple[Event, ...]:
    events = []
    for e, item in enumerate(_field(entry, "events", list, reader, where)):
        at = f"{where}, event {e}"
        if not isinstance(item, dict):
            raise reader.fail(at, "not an object")
        kind = _field(item, "kind", str, reader, at)
        try:
            event_kind = EventKind(kind)
        except ValueError:
            raise reader.fail(at, f"unknown kind {kind!r}") from None
        agents = _field(item, "agents", list, reader, at)
        if not all(isinstance(a, int) and not isinstance(a, bool) and 0 <= a < num_agents for a in agents):
            raise reader.fail(at, f"'agents' {agents!r} are not agent indices")
        events.append(Event(_field(item, "step", int, reader, at), event_kind, tuple(agents),
                            _field(item, "text", str, reader, at)))
    return tuple(events)


def _read_replans(entry: Mapping[str, Any], prefix: str, num_agents: int, reader: _Reader,
                  where: str) -> tuple[Replan, ...]:
    items = _field(entry, "replans", list, reader, where)
    columns = reader.array(f"{prefix}/replan_plans", where, "f", ndim=2)
    offsets = reader.array(f"{prefix}/replan_plan_offsets", where, "iu", ndim=1)
    if (offsets.shape[0] != len(items) + 1 or offsets[0] != 0 or (np.diff(offsets) < 0).any()
            or offsets[-1] != columns.shape[1]):
        raise reader.fail(where, f"replan_plan_offsets do not split {columns.shape[1]} plan columns into "
                                 f"{len(items)} plans")
    replans = []
    for r, item in enumerate(items):
        at = f"{where}, replan {r}"
        if not isinstance(item, dict):
            raise reader.fail(at, "not an object")
        debug: dict[str, Any] = dict(_field(item, "debug", dict, reader, at))
        for key in _field(item, "debug_arrays", list, reader, at):
            if not isinstance(key, str):
                raise reader.fail(at, f"debug array key {key!r} is not a string")
            debug[key] = reader.array(f"{prefix}/replans/{r}/{key}", at, ARRAY_KINDS)
        plan = reader.plan(columns[:, int(offsets[r]):int(offsets[r + 1])], at)
        replans.append(Replan(_field(item, "step", int, reader, at), _index(item, "agent", num_agents, reader, at),
                              plan, _index(item, "influencer", num_agents, reader, at, optional=True), debug))
    return tuple(replans)


def _read_rollout(entry: Any, k: int, reader: _Reader) -> tuple[str, Rollout]:
    prefix, where = f"r{k}", f"rollout {k}"
    if not isinstance(entry, dict):
        raise reader.fail(where, "not an object")
    label = _field(entry, "label", str, reader, where)
    where = f"rollout {k} ({label!r})"
    t_s = reader.array(f"{prefix}/t_s", where, "f", ndim=1)
    states = {name: reader.array(f"{prefix}/{name}", where, "f", ndim=2) for name in FLOAT_MEMBERS}
    states["valid"] = reader.array(f"{prefix}/valid", where, "b", ndim=2)
    num_agents, num_steps = states["x_m"].shape
    for name, array in states.items():
        if array.shape != (num_agents, num_steps) or num_steps != t_s.shape[0]:
            raise reader.fail(where, f"{name} has shape {array.shape}, expected ({num_agents}, {t_s.shape[0]})")
    sizes = {name: reader.array(f"{prefix}/{name}", where, "f", ndim=1) for name in SIZE_FIELDS}
    for name, array in sizes.items():
        if array.shape != (num_agents,):
            raise reader.fail(where, f"{name} has shape {array.shape}, expected ({num_agents},)")
    tracking_error_m = states.pop("tracking_error_m")
    try:
        tracks = Tracks(**states, **sizes, agent_type=np.full(num_agents, int(AgentType.UNSET), np.int8),
                        track_id=np.arange(num_agents, dtype=np.int64))
    except ScenarioError as err:
        raise reader.fail(where, f"not valid tracks ({err})") from None
    wall_time_s = _field(entry, "wall_time_s", (int, float, type(None)), reader, where)
    result = Rollout(
        scene_name=_field(entry, "scene_name", str, reader, where),
        names=_strings(entry, "names", num_agents, reader, where),
        policies=_strings(entry, "policies", num_agents, reader, where),
        t_s=t_s, tracks=tracks, tracking_error_m=tracking_error_m,
        current_index=_index(entry, "current_index", num_steps, reader, where),
        influencer=_index(entry, "influencer", num_agents, reader, where),
        reactor=_index(entry, "reactor", num_agents, reader, where),
        influencer_plan=reader.plan(reader.array(f"{prefix}/influencer_plan", where, "f"), f"{where}, influencer plan"),
        replans=_read_replans(entry, prefix, num_agents, reader, where),
        events=_read_events(entry, num_agents, reader, where),
        wall_time_s=float("nan") if wall_time_s is None else float(wall_time_s),
    )
    return label, result


def _read(path: Path, archive: Any) -> dict[str, Rollout]:
    reader = _Reader(path, archive)
    if META_MEMBER not in reader.members:
        raise FormatError(f"{path}: no {META_MEMBER} member: not a rollouts file ({ROLLOUTS_FORMAT})")
    text = reader.member(META_MEMBER)
    if not isinstance(text, bytes):
        raise FormatError(f"{path}: {META_MEMBER}: an array, not JSON text")
    try:
        meta = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FormatError(f"{path}: {META_MEMBER}: not readable JSON ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != ROLLOUTS_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise FormatError(f"{path}: {META_MEMBER}: format {found!r}, not a rollouts file ({ROLLOUTS_FORMAT!r})")
    if meta.get("version") != ROLLOUTS_VERSION:
        raise FormatError(f"{path}: {META_MEMBER}: version {meta.get('version')!r}; this build reads version "
                          f"{ROLLOUTS_VERSION}")
    entries = meta.get("rollouts")
    if not isinstance(entries, list):
        raise FormatError(f"{path}: {META_MEMBER}: 'rollouts' is not a list")
    out: dict[str, Rollout] = {}
    for k, entry in enumerate(entries):
        label, result = _read_rollout(entry, k, reader)
        if label in out:
            raise FormatError(f"{path}: rollout {k}: label {label!r} is used twice")
        out[label] = result
    return out


def load_rollouts(path: str | Path) -> dict[str, Rollout]:
    """The rollouts of a file written by `save_rollouts` (label -> Rollout, in the file's order).

    Raises `FormatError` naming the file (and the rollout, replan or member) when it is damaged,
    foreign or of another version; a file that is not there is a `FileNotFoundError`."""
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as err:
        raise FormatError(f"{path}: not a rollouts file ({ROLLOUTS_FORMAT}): {type(err).__name__}: {err}") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise FormatError(f"{path}: a single .npy array, not a rollouts file ({ROLLOUTS_FORMAT})")
    with archive:
        return _read(path, archive)


def load_rollout(path: str | Path) -> Rollout:
    """The one rollout of a file written by `save_rollout` (`FormatError` if it holds another number)."""
    rollouts = load_rollouts(path)
    if len(rollouts) != 1:
        raise FormatError(f"{path}: holds {len(rollouts)} rollouts, expected one (read it with load_rollouts)")
    return next(iter(rollouts.values()))
