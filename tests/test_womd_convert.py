"""WOMD files -> the project's dataset format: `convert_womd`, `write_dataset` and `m2i-sim convert-womd`.

The three real files live in ../shared/data/womd (research-only terms: never copied into the
repository); the facts asserted about them are those of docs/womd_format.md.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import m2i_sim
from m2i_sim.cli import main
from m2i_sim.errors import DatasetError, FormatError, SpecError
from m2i_sim.scenario import dataset
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.types import AgentType, Scenario
from m2i_sim.scenario.womd import convert
from m2i_sim.scenario.womd.convert import convert_womd
from m2i_sim.scenario.womd.tfrecord import iter_tfrecord, write_tfrecord

WOMD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "womd"
ONE_SCENARIO = WOMD_DIR / "motion_data_one_scenario.tfrecord"
SCENARIO_INPUT = WOMD_DIR / "womd_scenario_input.tfrecord"
ONE_EXAMPLE = WOMD_DIR / "motion_data_one_example.tfrecord"
FILES = (ONE_SCENARIO, SCENARIO_INPUT, ONE_EXAMPLE)
SHA256_PREFIX = {ONE_EXAMPLE.name: "f0cf2e8f0eeccaf6", ONE_SCENARIO.name: "953f907b38e009ed",
                 SCENARIO_INPUT.name: "a0a714e107038c20"}
pytestmark = pytest.mark.skipif(not all(p.is_file() for p in FILES),
                                reason=f"the shared WOMD test files are not in {WOMD_DIR.resolve()}")


def by_id(scenes: list[Scenario]) -> dict[str, Scenario]:
    return {s.scenario_id: s for s in scenes}


def pair_ids(scene: Scenario) -> set[int]:
    return set(scene.tracks.track_id[scene.interacting].tolist())


def no_leftovers(parent: Path) -> list[str]:
    """Names of staging directories left in `parent`."""
    return [p.name for p in parent.iterdir() if ".partial-" in p.name]


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("convert") / "womd"
    convert_womd([ONE_SCENARIO, SCENARIO_INPUT, ONE_EXAMPLE], out, shard_size=2, progress=False)
    return out


@pytest.fixture(scope="module")
def scenes(converted: Path) -> dict[str, Scenario]:
    return by_id(list(m2i_sim.load_dataset(converted)))


def test_counts_splits_and_provenance(converted: Path) -> None:
    manifest = dataset.read_manifest(converted)
    assert manifest.complete and manifest.num_scenes == 3
    assert manifest.generator_version == convert.CONVERTER_VERSION
    assert [s.num_scenes for s in manifest.shards] == [2, 1]
    assert manifest.split_counts() == {"train": 0, "val": 0, "test": 3}
    assert manifest.family_counts == {"womd": 3}
    config = manifest.config
    counts = (config["num_records"], config["num_scenes"], config["num_skipped"], config["num_interactive"])
    assert counts == (3, 3, 0, 2)
    assert config["skipped"] == {convert.SKIP_NOT_INTERACTIVE: 0, convert.SKIP_DUPLICATE: 0}
    assert [Path(i["path"]).name for i in config["inputs"]] == [f.name for f in FILES]
    for entry in config["inputs"]:
        assert entry["sha256"].startswith(SHA256_PREFIX[entry["name"]])
        assert entry["size_bytes"] == (WOMD_DIR / entry["name"]).stat().st_size
        assert (entry["records"], entry["kept"], entry["compressed"]) == (1, 1, False)
    layouts = {i["name"]: i["layouts"] for i in config["inputs"]}
    assert layouts[ONE_EXAMPLE.name] == {"scenario_proto": 0, "tf_example": 1}
    text = dataset.describe(manifest)
    assert "3 of 3 scenes" in text and "test 3" in text and "source: WOMD, 3 input file(s)" in text
    assert sorted(p.name for p in converted.iterdir()) == ["manifest.json", "shard-00000.npz", "shard-00001.npz"]
    assert no_leftovers(converted.parent) == []


def test_scenes_match_the_reader_and_are_labelled(scenes: dict[str, Scenario]) -> None:
    read = by_id([s for f in FILES for s in m2i_sim.load_womd(f)])
    assert set(scenes) == set(read) == {"637f20cafde22ff8", "ee519cf571686d19", "a3bb37c25ce56418"}
    for scenario_id, scene in scenes.items():
        original = read[scenario_id]
        assert scene.source == original.source and scene.family == "womd"
        np.testing.assert_array_equal(scene.interacting, original.interacting)
        for field in ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps", "valid", "track_id", "agent_type"):
            np.testing.assert_array_equal(getattr(scene.tracks, field), getattr(original.tracks, field))
        np.testing.assert_array_equal(scene.road.points_m, original.road.points_m)
        first, second = scene.interacting.tolist()
        assert scene.relation == label_pair(original.tracks, first, second, original.current_index)


def test_interacting_pairs(scenes: dict[str, Scenario]) -> None:
    interactive = scenes["ee519cf571686d19"]
    assert pair_ids(interactive) == {625, 2694}
    assert sorted(interactive.tracks.agent_type[interactive.interacting].tolist()) == [AgentType.VEHICLE,
                                                                                      AgentType.PEDESTRIAN]
    example = scenes["a3bb37c25ce56418"]  # objects_of_interest at slots 0 (vehicle) and 7 (cyclist)
    assert example.interacting.tolist() == [0, 7]
    assert example.tracks.agent_type[[0, 7]].tolist() == [AgentType.VEHICLE, AgentType.CYCLIST]
    # no objects_of_interest: the readers' fallback (first two tracks_to_predict)
    fallback = scenes["637f20cafde22ff8"]
    assert fallback.interacting.tolist() == fallback.tracks_to_predict[:2].tolist()


def test_objects_of_interest_ids() -> None:
    payloads = {f.name: next(iter(iter_tfrecord(f))) for f in FILES}
    assert set(convert.objects_of_interest_ids(payloads[SCENARIO_INPUT.name])) == {625, 2694}
    assert convert.objects_of_interest_ids(payloads[ONE_SCENARIO.name]) == ()
    assert len(convert.objects_of_interest_ids(payloads[ONE_EXAMPLE.name])) == 2


def test_interactive_only(tmp_path: Path) -> None:
    manifest = convert_womd([WOMD_DIR], tmp_path / "ds", interactive_only=True, progress=False)
    kept = by_id(list(dataset.iter_dataset(tmp_path / "ds")))
    assert set(kept) == {"ee519cf571686d19", "a3bb37c25ce56418"}
    assert pair_ids(kept["ee519cf571686d19"]) == {625, 2694}
    assert manifest.config["skipped"] == {convert.SKIP_NOT_INTERACTIVE: 1, convert.SKIP_DUPLICATE: 0}
    skipped = {i["name"]: i["skipped"][convert.SKIP_NOT_INTERACTIVE] for i in manifest.config["inputs"]}
    assert skipped == {ONE_EXAMPLE.name: 0, ONE_SCENARIO.name: 1, SCENARIO_INPUT.name: 0}


def test_duplicates_and_gzip_inputs(tmp_path: Path) -> None:
    gz = tmp_path / "in" / "copy.tfrecord.gz"
    gz.parent.mkdir()
    write_tfrecord(gz, iter_tfrecord(SCENARIO_INPUT), compress=True)
    manifest = convert_womd([SCENARIO_INPUT, gz], tmp_path / "dedup", progress=False)
    assert manifest.num_scenes == 1 and manifest.config["skipped"][convert.SKIP_DUPLICATE] == 1
    assert [i["compressed"] for i in manifest.config["inputs"]] == [False, True]
    kept = convert_womd([SCENARIO_INPUT, gz, SCENARIO_INPUT], tmp_path / "all", keep_duplicates=True, progress=False)
    assert kept.num_scenes == 2  # the same file named twice is read once
    first, second = dataset.iter_dataset(tmp_path / "all")
    np.testing.assert_array_equal(first.tracks.x_m, second.tracks.x_m)


def test_damaged_input_leaves_no_output(tmp_path: Path) -> None:
    damaged = tmp_path / "in" / "damaged.tfrecord"
    damaged.parent.mkdir()
    data = bytearray(SCENARIO_INPUT.read_bytes())
    data[len(data) // 2] ^= 0x10  # one flipped bit in the payload
    damaged.write_bytes(bytes(data))
    out = tmp_path / "out"
    with pytest.raises(FormatError, match=r"damaged\.tfrecord: record 0: payload CRC mismatch"):
        convert_womd([ONE_SCENARIO, damaged], out, shard_size=1, progress=False)  # a shard was written first
    assert not out.exists() and no_leftovers(tmp_path) == []
    out.mkdir()  # an empty target directory stays empty
    with pytest.raises(FormatError, match="damaged.tfrecord: record 0"):
        convert_womd([damaged], out, progress=False)
    assert list(out.iterdir()) == [] and no_leftovers(tmp_path) == []
    garbage = tmp_path / "in" / "garbage.tfrecord"  # framing and CRCs fine, the payload is no scene
    write_tfrecord(garbage, [b"\x08\x01 not a scenario"])
    with pytest.raises(FormatError, match=r"garbage\.tfrecord: record 0: bad Scenario proto"):
        convert_womd([garbage], out, progress=False)
    assert list(out.iterdir()) == []


def test_bad_targets_and_nothing_kept(tmp_path: Path) -> None:
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match=r"not empty \(holds notes.txt\)"):
        convert_womd([ONE_SCENARIO], full, progress=False)
    with pytest.raises(SpecError, match="no scenes to write.*1 not_interactive"):
        convert_womd([ONE_SCENARIO], tmp_path / "none", interactive_only=True, progress=False)
    assert not (tmp_path / "none").exists() and no_leftovers(tmp_path) == []
    with pytest.raises(FormatError, match="no such file"):
        convert_womd([tmp_path / "missing.tfrecord"], tmp_path / "x", progress=False)
    with pytest.raises(SpecError, match="split"):
        convert_womd([ONE_SCENARIO], tmp_path / "y", split="", progress=False)


def test_stale_staging_of_a_dead_process_is_removed(tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    stale = tmp_path / f".ds.partial-{int(dead.stdout)}"
    stale.mkdir()
    (stale / "shard-00000.npz").write_bytes(b"half")
    convert_womd([ONE_SCENARIO], tmp_path / "ds", progress=False)
    assert not stale.exists() and no_leftovers(tmp_path) == []


def test_write_dataset_of_any_scenes_in_a_train_split(tmp_path: Path) -> None:
    womd = [s for f in FILES for s in m2i_sim.load_womd(f)]
    manifest = dataset.write_dataset(tmp_path / "ds", iter(womd), config={"description": "three"},
                                     generator_version="test/1", shard_size=2, split="train", progress=False)
    assert manifest.splits == dataset.single_split("train") == (("train", 1.0), ("val", 0.0), ("test", 0.0))
    assert manifest.label_histogram["unknown"] == 3  # relations as given: None
    assert [s.scenario_id for s in dataset.iter_dataset(tmp_path / "ds", "train")] == [s.scenario_id for s in womd]
    assert list(dataset.iter_dataset(tmp_path / "ds", "val")) == []
    assert list(dataset.iter_dataset(tmp_path / "ds", "test")) == []
    assert dataset.single_split("womd")[-1] == ("womd", 1.0)


def test_cli_round_trip_and_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    assert main(["convert-womd", str(ONE_SCENARIO), str(SCENARIO_INPUT), str(ONE_EXAMPLE), "--out", str(out),
                 "--shard-size", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "3 of 3 scenes" in printed and f"dataset written to {out}" in printed
    assert main(["describe", str(out)]) == 0
    assert "source: WOMD" in capsys.readouterr().out
    assert len(list(m2i_sim.load_dataset(out, "test"))) == 3
    assert main(["convert-womd", str(WOMD_DIR), "--out", str(tmp_path / "ia"), "--interactive-only", "--split",
                 "train", "--quiet"]) == 0
    assert dataset.read_manifest(tmp_path / "ia").split_counts() == {"train": 2, "val": 0, "test": 0}
    assert main(["convert-womd", str(tmp_path / "nothing*.tfrecord"), "--out", str(tmp_path / "z"), "--quiet"]) == 2
    assert "no WOMD files found" in capsys.readouterr().err

    metrics = tmp_path / "metrics.json"  # evaluate reads the converted dataset as it is (split test)
    assert main(["evaluate", "--data", str(out), "--json", str(metrics), "--quiet"]) == 0
    assert "relation accuracy" in capsys.readouterr().out
    result = json.loads(metrics.read_text())
    assert result["num_scenes"] + result["num_skipped"] == 3 and result["split"] == "test"


def test_two_workers_write_identical_shards(converted: Path, tmp_path: Path) -> None:
    convert_womd([ONE_SCENARIO, SCENARIO_INPUT, ONE_EXAMPLE], tmp_path / "ds", shard_size=2, workers=2,
                 progress=False)
    for shard in ("shard-00000.npz", "shard-00001.npz"):
        assert (tmp_path / "ds" / shard).read_bytes() == (converted / shard).read_bytes()
