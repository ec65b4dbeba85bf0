"""Datasets on disk: shard round trips, generation, splits, resume, parallel workers, damage."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import m2i_sim
from m2i_sim.errors import DatasetError, SpecError
from m2i_sim.scenario.dataset import (MANIFEST_NAME, Manifest, describe, generate_dataset, iter_dataset,
                                      plan_shards, read_manifest, read_shard, write_shard)
from m2i_sim.scenario.types import (CURRENT_INDEX, NUM_STEPS, Relation, RoadMap, RoadType, Scenario,
                                    TrafficLights, Tracks)

FAMILIES = ("intersection", "merge", "roundabout")
CONFIG = {"preset": "test", "speed_mps": [5.0, 15.0], "agents": 6}
VERSION = "fake-1"


def family_road(family: str) -> RoadMap:
    """The one road of a family: every scene of the family has equal content (a new object each time)."""
    rng = np.random.default_rng(sum(map(ord, family)))
    count = int(rng.integers(2, 5))
    polylines = [rng.normal(size=(int(rng.integers(2, 6)), 2)) * 20.0 for _ in range(count)]
    types = [RoadType.LANE_CENTER] * (count - 1) + [RoadType.ROAD_EDGE]
    return RoadMap.from_polylines(polylines, types, ids=[100 + i for i in range(count)],
                                  lane_successors=np.array([[100, 101]]))


def make_scene(seed: int) -> Scenario:
    """A random but valid scene: 2-6 agents, a family road, a relation (sometimes unknown)."""
    rng = np.random.default_rng(seed)
    family = FAMILIES[seed % len(FAMILIES)]
    num_agents = int(rng.integers(2, 7))
    num_steps = NUM_STEPS if family != "roundabout" else 41  # ragged step counts within a shard
    shape = (num_agents, num_steps)
    tracks = Tracks(
        x_m=rng.normal(size=shape) * 30.0, y_m=rng.normal(size=shape) * 30.0,
        heading_rad=rng.uniform(-np.pi, np.pi, shape), vx_mps=rng.normal(size=shape), vy_mps=rng.normal(size=shape),
        valid=rng.random(shape) > 0.1, length_m=rng.uniform(3.5, 5.5, num_agents),
        width_m=rng.uniform(1.6, 2.2, num_agents), agent_type=rng.integers(1, 4, num_agents),
        track_id=rng.permutation(1000)[:num_agents],
    )
    pair = rng.permutation(num_agents)[:2]
    relation = [Relation(int(pair[0]), int(pair[1])), Relation(int(pair[1]), int(pair[0])), Relation.none(),
                None][int(rng.integers(4))]
    lights = None
    if family == "intersection":
        lanes = int(rng.integers(1, 3))
        lights = TrafficLights(lane_id=np.arange(100, 100 + lanes), state=rng.integers(0, 9, (num_steps, lanes)),
                               stop_point_m=rng.normal(size=(lanes, 2)))
    return Scenario(
        scenario_id=f"fake-{seed}", source=f"synthetic/{family}/{seed}", tracks=tracks, road=family_road(family),
        interacting=pair.astype(np.int64), relation=relation, dt_s=0.1, current_index=CURRENT_INDEX,
        tracks_to_predict=np.sort(rng.permutation(num_agents)[: int(rng.integers(0, num_agents + 1))]),
        traffic_lights=lights,
    )


class FailAt:
    """make_scene that raises at one seed, simulating a crash mid-run."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def __call__(self, seed: int) -> Scenario:
        if seed == self.seed:
            raise RuntimeError(f"simulated crash at seed {seed}")
        return make_scene(seed)


def scene_arrays(scene: Scenario) -> dict[str, object]:
    """Everything a scene holds, floats cast to float32 as stored."""
    t, road, lights = scene.tracks, scene.road, scene.traffic_lights
    values: dict[str, object] = {
        "scenario_id": scene.scenario_id, "source": scene.source, "relation": scene.relation,
        "dt_s": scene.dt_s, "current_index": scene.current_index,
        "interacting": scene.interacting, "tracks_to_predict": scene.tracks_to_predict,
        "road_points_m": road.points_m, "polyline_start": road.polyline_start, "polyline_type": road.polyline_type,
        "polyline_id": road.polyline_id, "lane_successors": road.lane_successors,
        "has_lights": lights is not None,
    }
    for name in ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps", "valid", "length_m", "width_m", "agent_type",
                 "track_id"):
        values[name] = getattr(t, name)
    if lights is not None:
        values.update(light_lane=lights.lane_id, light_state=lights.state, light_stop=lights.stop_point_m)
    return {k: v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v
            for k, v in values.items()}


def assert_same_scene(got: Scenario, want: Scenario) -> None:
    got_values, want_values = scene_arrays(got), scene_arrays(want)
    assert got_values.keys() == want_values.keys()
    for key, value in want_values.items():
        if isinstance(value, np.ndarray):
            assert got_values[key].shape == value.shape, key
            assert np.array_equal(got_values[key], value), key
        else:
            assert got_values[key] == value, key
    assert got.tracks.x_m.dtype == np.float32 and got.road.points_m.dtype == np.float32


def generate(out: Path, episodes: int = 30, **overrides: object) -> Manifest:
    kwargs: dict[str, object] = dict(seed=100, make_scene=make_scene, shard_size=8, config=CONFIG,
                                     generator_version=VERSION, progress=False)
    kwargs.update(overrides)
    return generate_dataset(out, episodes, **kwargs)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished dataset of 30 episodes (seeds 100..129), shards of 8; do not modify, copy it."""
    out = tmp_path_factory.mktemp("data") / "dataset"
    generate(out)
    return out


@pytest.fixture
def dataset_copy(dataset: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    return copy


def shard_bytes(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.glob("shard-*.npz"))}


# ---------------------------------------------------------------------------------------------
# Shards


def test_shard_round_trip(tmp_path: Path) -> None:
    scenes = [make_scene(seed) for seed in range(12)]
    path = tmp_path / "shard-00000.npz"
    digest = write_shard(path, scenes)
    back = read_shard(path)
    assert len(back) == len(scenes) and len(digest) == 64
    for got, want in zip(back, scenes):
        assert_same_scene(got, want)
    # One road per family is stored, and scenes of a family share one RoadMap object.
    with np.load(path, allow_pickle=False) as archive:
        assert archive["road_line_offsets"].shape == (len(FAMILIES) + 1,)
    assert len({id(scene.road) for scene in back}) == len(FAMILIES)
    assert [p.name for p in tmp_path.iterdir()] == ["shard-00000.npz"]  # no tmp file left behind


def test_shard_bytes_are_deterministic(tmp_path: Path) -> None:
    scenes = [make_scene(seed) for seed in range(5)]
    assert write_shard(tmp_path / "a.npz", scenes) == write_shard(tmp_path / "b.npz", scenes)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


# ---------------------------------------------------------------------------------------------
# Generation and reading


def test_generate_and_iterate(dataset: Path) -> None:
    manifest = read_manifest(dataset)
    assert manifest.complete and manifest.num_scenes == 30
    scenes = list(iter_dataset(dataset))
    assert [s.scenario_id for s in scenes] == [f"fake-{seed}" for seed in range(100, 130)]
    for seed, scene in zip(range(100, 130), scenes):
        assert_same_scene(scene, make_scene(seed))
    assert [s.scenario_id for s in m2i_sim.load_dataset(str(dataset), split="val")] == \
        [f"fake-{seed}" for seed in range(124, 127)]

    want_labels = {"FIRST_INFLUENCES": 0, "SECOND_INFLUENCES": 0, "NONE": 0, "unknown": 0}
    for seed in range(100, 130):
        label = make_scene(seed).relation_label
        want_labels["unknown" if label is None else label.name] += 1
    assert manifest.label_histogram == want_labels
    assert manifest.family_counts == {"intersection": 10, "merge": 10, "roundabout": 10}
    assert manifest.split_counts() == {"train": 24, "val": 3, "test": 3}
    document = json.loads((dataset / MANIFEST_NAME).read_text())
    assert document["status"] == "complete" and document["summary"]["label_histogram"] == want_labels
    assert all(len(s["sha256"]) == 64 for s in document["shards"])

    text = describe(manifest)
    assert "30 of 30 scenes" in text and "train 24 [100, 124)" in text and "intersection 10 (33.3%)" in text


def test_same_seed_gives_identical_shards(dataset: Path, tmp_path: Path) -> None:
    again = generate(tmp_path / "again")
    assert shard_bytes(tmp_path / "again") == shard_bytes(dataset)
    assert again == read_manifest(dataset)


@pytest.mark.parametrize(
    ("episodes", "shard_size", "splits"),
    [
        (30, 8, (("train", 0.8), ("val", 0.1), ("test", 0.1))),
        (1000, 256, (("train", 0.8), ("val", 0.1), ("test", 0.1))),
        (7, 3, (("train", 0.5), ("test", 0.5))),
        (5, 100, (("all", 1.0),)),
        (10, 4, (("a", 0.0), ("b", 0.55), ("c", 0.45))),
    ],
)
def test_splits_are_disjoint_and_cover(episodes: int, shard_size: int, splits: tuple[tuple[str, float], ...]) -> None:
    seed = 40
    ranges, shards = plan_shards(episodes, seed, shard_size, splits)
    assert [r.name for r in ranges] == [name for name, _ in splits]
    assert ranges[0].first_seed == seed and ranges[-1].end_seed == seed + episodes
    for before, after in zip(ranges[:-1], ranges[1:]):
        assert before.end_seed == after.first_seed  # contiguous, hence disjoint and covering
    for (_, fraction), split in zip(splits, ranges):
        assert abs(split.num_scenes - fraction * episodes) <= 1
    assert shards[0].first_seed == seed and shards[-1].end_seed == seed + episodes
    by_name = {r.name: r for r in ranges}
    for k, shard in enumerate(shards):
        assert shard.index == k and shard.file == f"shard-{k:05d}.npz" and shard.num_scenes > 0
        assert by_name[shard.split].first_seed <= shard.first_seed < shard.end_seed <= by_name[shard.split].end_seed
        assert (shard.first_seed - seed) // shard_size == (shard.end_seed - 1 - seed) // shard_size  # on the grid
        if k:
            assert shards[k - 1].end_seed == shard.first_seed


def test_split_filter(dataset: Path) -> None:
    seen = {split: [s.scenario_id for s in iter_dataset(dataset, split)] for split in ("train", "val", "test")}
    assert sum(seen.values(), []) == [s.scenario_id for s in iter_dataset(dataset)]
    with pytest.raises(SpecError, match="'nope'"):
        iter_dataset(dataset, "nope")


# ---------------------------------------------------------------------------------------------
# Resume


def test_resume_after_crash(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "crashed"
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate(out, make_scene=FailAt(100 + 13))  # shard 0 finishes, shard 1 (108..115) crashes
    partial = read_manifest(out)
    assert partial.status == "in_progress" and [s.done for s in partial.shards] == [True, False, False, False, False]
    (out / ".shard-00001.npz.tmp-4242").write_bytes(b"half")  # what a killed writer leaves behind
    first_inode = (out / "shard-00000.npz").stat().st_ino
    with pytest.raises(DatasetError, match="in_progress"):
        iter_dataset(out)

    resumed = generate(out, resume=True)
    assert resumed.complete and (out / "shard-00000.npz").stat().st_ino == first_inode  # kept, not rewritten
    assert shard_bytes(out) == shard_bytes(dataset) and resumed == read_manifest(dataset)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in dataset.iterdir())
    ids = [s.scenario_id for s in iter_dataset(out)]
    assert ids == [f"fake-{seed}" for seed in range(100, 130)]  # nothing duplicated, nothing lost


def test_resume_regenerates_a_lost_shard(dataset_copy: Path, dataset: Path) -> None:
    document = json.loads((dataset_copy / MANIFEST_NAME).read_text())
    document["status"] = "in_progress"
    document["shards"][2]["sha256"] = None
    (dataset_copy / MANIFEST_NAME).write_text(json.dumps(document))
    (dataset_copy / "shard-00002.npz").unlink()
    inodes = {p.name: p.stat().st_ino for p in dataset_copy.glob("shard-*.npz")}

    generate(dataset_copy, resume=True)
    assert shard_bytes(dataset_copy) == shard_bytes(dataset)
    assert all((dataset_copy / name).stat().st_ino == inode for name, inode in inodes.items())
    assert read_manifest(dataset_copy) == read_manifest(dataset)


def test_resume_regenerates_a_damaged_shard(dataset_copy: Path, dataset: Path) -> None:
    _flip_bit(dataset_copy / "shard-00004.npz")
    with pytest.warns(UserWarning, match="regenerating shard-00004.npz"):
        generate(dataset_copy, resume=True)
    assert shard_bytes(dataset_copy) == shard_bytes(dataset)


def test_resume_of_a_finished_dataset_changes_nothing(dataset_copy: Path, dataset: Path) -> None:
    before = {p.name: p.stat().st_mtime_ns for p in dataset_copy.iterdir()}
    assert generate(dataset_copy, resume=True) == read_manifest(dataset)
    assert {p.name: p.stat().st_mtime_ns for p in dataset_copy.iterdir()} == before


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"episodes": 31}, "episodes"),
        ({"seed": 101}, "seed"),
        ({"shard_size": 9}, "shard_size"),
        ({"splits": (("train", 0.5), ("val", 0.25), ("test", 0.25))}, "splits"),
        ({"generator_version": "fake-2"}, "generator_version"),
        ({"config": {**CONFIG, "agents": 7}}, "config"),
    ],
)
def test_resume_with_other_settings_fails(dataset_copy: Path, override: dict[str, object], field: str) -> None:
    with pytest.raises(DatasetError, match=f"{field} differs") as caught:
        generate(dataset_copy, resume=True, **override)
    assert MANIFEST_NAME in str(caught.value)
    if field == "config":
        assert "agents" in str(caught.value)


def test_non_empty_directory_needs_resume(dataset_copy: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="resume"):
        generate(dataset_copy)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="notes.txt"):
        generate(other, resume=True)


# ---------------------------------------------------------------------------------------------
# Parallel workers


def test_two_workers_match_one(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "parallel"
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate(out, workers=2, make_scene=FailAt(100 + 20))
    assert not read_manifest(out).shards[2].done
    parallel = generate(out, workers=2, resume=True, progress=True)
    assert "30/30" in capsys.readouterr().err  # the tqdm bar, counted in scenes
    assert shard_bytes(out) == shard_bytes(dataset)
    assert parallel == read_manifest(dataset)


def test_workers_need_a_picklable_make_scene(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="picklable"):
        generate(tmp_path / "out", workers=2, make_scene=lambda seed: make_scene(seed))


# ---------------------------------------------------------------------------------------------
# Damage


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_bit(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x10
    path.write_bytes(bytes(data))


def _garbage(path: Path) -> None:
    path.write_bytes(b"this is not a zip archive at all")


@pytest.mark.parametrize("damage", [_truncate, _flip_bit, _garbage])
def test_damaged_shard_is_reported(dataset_copy: Path, damage) -> None:  # noqa: ANN001
    damage(dataset_copy / "shard-00001.npz")
    scenes = iter_dataset(dataset_copy)
    with pytest.raises(DatasetError, match="shard-00001.npz"):
        list(scenes)


@pytest.mark.parametrize("damage", [_truncate, _garbage])
def test_read_shard_reports_unreadable_files(dataset_copy: Path, damage) -> None:  # noqa: ANN001
    damage(dataset_copy / "shard-00001.npz")
    with pytest.raises(DatasetError, match="shard-00001.npz"):
        read_shard(dataset_copy / "shard-00001.npz")


def _rewrite(path: Path, change) -> None:  # noqa: ANN001
    with np.load(path, allow_pickle=False) as archive:
        arrays = {key: archive[key] for key in archive.files}
    change(arrays)
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.pop("valid"), "missing arrays valid"),
        (lambda a: a.update(track_offsets=a["track_offsets"] + 1), "track_offsets"),
        (lambda a: a.update(agent_offsets=a["agent_offsets"][:-1]), "agent_offsets"),
        (lambda a: a.update(road_index=a["road_index"] + 50), "road_index"),
        (lambda a: a.update(x_m=a["x_m"].astype(np.float64)), "x_m"),
        (lambda a: a.update(meta_json=a["meta_json"][:-3]), "meta_json"),
        (lambda a: a.update(format_version=np.array([9])), "format version"),
    ],
)
def test_inconsistent_shard_is_reported(dataset_copy: Path, change, message: str) -> None:  # noqa: ANN001
    path = dataset_copy / "shard-00000.npz"
    _rewrite(path, change)
    with pytest.raises(DatasetError, match=message) as caught:
        read_shard(path)
    assert "shard-00000.npz" in str(caught.value)


@pytest.mark.parametrize("name", ["notes.txt", "shard-7.npz", "shard-00099.npz", "subdir"])
def test_foreign_file_is_reported(dataset_copy: Path, name: str) -> None:
    if name == "subdir":
        (dataset_copy / name).mkdir()
    else:
        (dataset_copy / name).write_text("x")
    with pytest.raises(DatasetError, match=name):
        iter_dataset(dataset_copy)
    with pytest.raises(DatasetError, match=name):
        generate(dataset_copy, resume=True)


def test_stray_tmp_file_is_ignored_on_read(dataset_copy: Path) -> None:
    (dataset_copy / f".manifest.json.tmp-{os.getpid()}").write_text("{")
    assert len(list(iter_dataset(dataset_copy))) == 30


def test_missing_shard_is_reported(dataset_copy: Path) -> None:
    (dataset_copy / "shard-00003.npz").unlink()
    with pytest.raises(DatasetError, match="shard-00003.npz"):
        iter_dataset(dataset_copy)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda text: text[:-20], "malformed JSON"),
        (lambda text: text.replace('"format_version": 1', '"format_version": 2'), "format_version"),
        (lambda text: text.replace('"episodes": 30', '"episodes": "30"'), "episodes"),
        (lambda text: text.replace('"first_seed": 108', '"first_seed": 107'), r"shards\[1\]"),
    ],
)
def test_bad_manifest_is_reported(dataset_copy: Path, edit, message: str) -> None:  # noqa: ANN001
    path = dataset_copy / MANIFEST_NAME
    path.write_text(edit(path.read_text()))
    with pytest.raises(DatasetError, match=message) as caught:
        iter_dataset(dataset_copy)
    assert MANIFEST_NAME in str(caught.value)


def test_bad_arguments_are_spec_errors(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="splits"):
        generate(tmp_path / "a", splits=(("train", 0.5), ("val", 0.1)))
    with pytest.raises(SpecError, match="episodes"):
        generate(tmp_path / "b", episodes=0)
    with pytest.raises(SpecError, match="config"):
        generate(tmp_path / "c", config={"bad": object()})
    with pytest.raises(SpecError, match="make_scene"):
        generate(tmp_path / "d", make_scene=lambda seed: "not a scene")
