"""Rollout files: a real m2i rollout survives the round trip (states, replans' plans and the
recording made from it), several rollouts share a file in order, no member needs pickle, and a
damaged or foreign file is a `FormatError` naming the file and what is wrong."""

from __future__ import annotations

import io
import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from m2i_sim.errors import FormatError
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.rollout_io import (
    DEBUG_KEYS,
    META_MEMBER,
    ROLLOUTS_FORMAT,
    load_rollout,
    load_rollouts,
    save_rollout,
    save_rollouts,
)
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.viz.recording import recording_content, write_recording

SPEC = Path(__file__).resolve().parents[1] / "scenarios" / "unprotected_left.toml"
ARRAYS = ("t_s", "tracking_error_m")
TRACK_ARRAYS = ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps", "valid", "length_m", "width_m")
PLAN_ARRAYS = ("t_s", "x_m", "y_m", "heading_rad", "speed_mps")


@pytest.fixture(scope="module")
def scene():
    return load_spec(SPEC)


@pytest.fixture(scope="module")
def runs(scene):
    """An m2i reactor's and the oracle reactor's rollouts of the left turn, 20 steps."""
    config = RolloutConfig(horizon_steps=20)
    predictor = M2IPredictor.from_checkpoints()
    return {"m2i": rollout(scene, make_policies(scene, PolicyKind.M2I, predictor=predictor), config),
            "oracle": rollout(scene, make_policies(scene, PolicyKind.ORACLE), config)}


def _assert_same_plan(a, b):
    for name in PLAN_ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def _assert_same_rollout(original, loaded):
    pairs = [(name, getattr(original, name), getattr(loaded, name)) for name in ARRAYS]
    pairs += [(name, getattr(original.tracks, name), getattr(loaded.tracks, name)) for name in TRACK_ARRAYS]
    for name, a, b in pairs:
        assert b.dtype == a.dtype and b.shape == a.shape, name
        np.testing.assert_array_equal(b, a, err_msg=name)
    # not stored: read back as unknown types and ids 0 .. A - 1
    assert (loaded.tracks.agent_type == 0).all()
    np.testing.assert_array_equal(loaded.tracks.track_id, np.arange(loaded.tracks.num_agents))
    for name in ("scene_name", "names", "policies", "current_index", "influencer", "reactor", "events",
                 "wall_time_s"):
        assert getattr(loaded, name) == getattr(original, name), name
    _assert_same_plan(original.influencer_plan, loaded.influencer_plan)
    assert len(loaded.replans) == len(original.replans)
    for a, b in zip(original.replans, loaded.replans):
        assert (b.step, b.agent, b.influencer) == (a.step, a.agent, a.influencer)
        _assert_same_plan(a.plan, b.plan)
        kept = {k: v for k, v in a.debug.items() if k in DEBUG_KEYS}
        assert set(b.debug) == set(kept)  # the recording's keys only (e.g. the oracle's acceleration goes)
        for key, value in kept.items():
            if isinstance(value, np.ndarray):
                assert b.debug[key].dtype == value.dtype
                np.testing.assert_array_equal(b.debug[key], value)
            else:
                assert b.debug[key] == value and type(b.debug[key]) in (type(None), bool, int, float, str)


def test_an_m2i_rollout_round_trips_with_its_recording(tmp_path, scene, runs):
    original = runs["m2i"]
    reactor_replans = [r for r in original.replans if r.agent == original.reactor]
    assert reactor_replans and all("modes_xy_m" in r.debug for r in reactor_replans)  # a learned reactor
    path = save_rollout(tmp_path / "m2i.rollouts.npz", original)
    assert path == tmp_path / "m2i.rollouts.npz" and not list(tmp_path.glob(".*"))  # no temporary left
    loaded = load_rollout(path)
    _assert_same_rollout(original, loaded)
    before = recording_content(write_recording(tmp_path / "original.rrd", scene.context.road, {"v": original}))
    after = recording_content(write_recording(tmp_path / "loaded.rrd", scene.context.road, {"v": loaded}))
    assert after == before
    assert any("modes" in entity for entity in after) and any(entity.endswith("relation") for entity in after)


def test_several_rollouts_share_a_file_in_order(tmp_path, runs):
    labelled = {"v0007-oracle": runs["oracle"], "v0007": runs["m2i"]}
    path = save_rollouts(tmp_path / "v0007.rollouts.npz", labelled)
    loaded = load_rollouts(path)
    assert list(loaded) == list(labelled)
    for label, original in labelled.items():
        _assert_same_rollout(original, loaded[label])
    with pytest.raises(FormatError, match="holds 2 rollouts, expected one"):
        load_rollout(path)


def test_the_file_is_plain_arrays_and_json(tmp_path, runs):
    path = save_rollouts(tmp_path / "r.npz", runs)
    with np.load(path, allow_pickle=False) as archive:  # every member loads without pickle
        members = {name: archive[name] for name in archive.files}
    meta = json.loads(members.pop(META_MEMBER))
    assert (meta["format"], meta["version"]) == (ROLLOUTS_FORMAT, 1)
    assert [entry["label"] for entry in meta["rollouts"]] == ["m2i", "oracle"]
    assert all(isinstance(v, np.ndarray) and v.dtype.kind in "biuf" for v in members.values())
    assert members["r0/x_m"].shape == runs["m2i"].tracks.x_m.shape


def _rewrite(source: Path, target: Path, drop: str | None = None, meta: dict | None = None,
             replace: tuple[str, np.ndarray] | None = None) -> Path:
    """A copy of a rollouts file without member `drop`, with another meta.json, or with member
    `replace[0]` holding the array `replace[1]`."""
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(target, "w") as dst:
        for info in src.infolist():
            if info.filename == drop:
                continue
            data = json.dumps(meta).encode() if meta is not None and info.filename == META_MEMBER else src.read(info)
            if replace is not None and info.filename == replace[0]:
                buffer = io.BytesIO()
                np.lib.format.write_array(buffer, replace[1], allow_pickle=False)
                data = buffer.getvalue()
            dst.writestr(info.filename, data)
    return target


def test_damaged_or_foreign_files_are_format_errors(tmp_path, runs):
    good = save_rollouts(tmp_path / "good.npz", {"v0001": runs["m2i"]})
    with zipfile.ZipFile(good) as archive:
        meta = json.loads(archive.read(META_MEMBER))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    pickled = tmp_path / "pickled.npz"
    pickled.write_bytes(pickle.dumps({"v0001": "not arrays"}))
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.arange(3))
    newer = _rewrite(good, tmp_path / "newer.npz", meta={**meta, "version": 99})
    missing = _rewrite(good, tmp_path / "missing.npz", drop="r0/valid.npy")
    broken_meta = dict(meta, rollouts=[dict(meta["rollouts"][0], reactor=17)])
    bad_index = _rewrite(good, tmp_path / "bad_index.npz", meta=broken_meta)
    x = runs["m2i"].tracks.x_m.copy()
    x[1, 4] = np.nan
    non_finite = _rewrite(good, tmp_path / "non_finite.npz", replace=("r0/x_m.npy", x))
    cases = [(truncated, "not a rollouts file"), (pickled, "not a rollouts file"),
             (foreign, "no meta.json member"), (newer, "version 99"),
             (missing, r"rollout 0 \('v0001'\): member r0/valid.npy is missing"),
             (bad_index, r"rollout 0 \('v0001'\): 'reactor' is 17, outside 0.."),
             (non_finite, r"rollout 0 \('v0001'\): not valid tracks \(Tracks.x_m: non-finite value at index \(1, 4\)")]
    for path, message in cases:
        with pytest.raises(FormatError, match=message) as caught:
            load_rollouts(path)
        assert str(path) in str(caught.value)
    with pytest.raises(FileNotFoundError):
        load_rollouts(tmp_path / "absent.npz")
