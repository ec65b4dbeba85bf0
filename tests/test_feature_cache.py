"""The memory-mapped feature cache: cached samples are the built ones bit for bit, training on them is
the same run, a second run reuses the cache, a mismatched or damaged cache is an error naming what is
wrong, and a build that dies leaves nothing that looks complete."""

from __future__ import annotations

import dataclasses
import fcntl
import mmap
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from m2i_sim.cli import main
from m2i_sim.errors import DatasetError
from m2i_sim.features.builder import AgentSample
from m2i_sim.features.pair import PairSample
from m2i_sim.scenario.dataset import generate_dataset, iter_dataset
from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes
from m2i_sim.training import feature_cache
from m2i_sim.training.config import TrainConfig
from m2i_sim.training.feature_cache import CacheKey, build_cache, cached_split_samples, open_cache
from m2i_sim.training.samples import feature_config_for, iter_sample_chunks, load_split_samples
from m2i_sim.training.train import train_kind


def make_dataset(out: Path, episodes: int, seed: int) -> Path:
    maker = SyntheticEpisodes()
    generate_dataset(out, episodes, seed, maker, config=maker.config(), generator_version=GENERATOR_VERSION,
                     progress=False)
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("cache") / "data", 10, 0)


def assert_same_sample(built: AgentSample, cached: AgentSample) -> None:
    for field in dataclasses.fields(AgentSample):
        a, b = getattr(built, field.name), getattr(cached, field.name)
        if isinstance(a, np.ndarray):
            assert (a.dtype, a.shape) == (b.dtype, b.shape), field.name
            assert a.tobytes() == b.tobytes(), field.name
        else:
            assert type(a) is type(b) and a == b, (field.name, a, b)


@pytest.mark.parametrize("kind, both_orders", [("relation", True), ("conditional", False), ("joint", False)])
def test_cached_samples_equal_built_ones_bit_for_bit(tmp_path, dataset, kind, both_orders):
    features = feature_config_for(kind)
    built = load_split_samples(dataset, "train", kind, features, progress=False, relation_both_orders=both_orders)
    cached = cached_split_samples(dataset, "train", kind, features, tmp_path, progress=False,
                                  relation_both_orders=both_orders)
    assert len(built) == len(cached) > 0
    for a, b in zip(built, cached, strict=True):
        if kind == "joint":
            assert isinstance(b, PairSample)
            assert_same_sample(a.first, b.first)
            assert_same_sample(a.second, b.second)
        else:
            assert_same_sample(a, b)
    # indexing as fit does it (numpy ints), from the end, slices; nothing is held in memory but the maps
    first, got = built[-1], cached[np.int64(len(cached) - 1)]
    assert_same_sample(first.first if kind == "joint" else first, got.first if kind == "joint" else got)
    assert len(cached[1:3]) == 2 and len(cached[::2]) == len(built[::2])
    last = cached[::2][-1]
    assert (last.first if kind == "joint" else last).scenario_id == \
        (built[::2][-1].first if kind == "joint" else built[::2][-1]).scenario_id
    with pytest.raises(IndexError):
        cached[len(cached)]
    assert all(mapped(a) for a in cached.arrays.values() if a.size)


def mapped(array: np.ndarray) -> bool:
    """Whether `array` is a view of a memory-mapped file (not a copy in memory)."""
    base = array
    while isinstance(base, np.ndarray):
        base = base.base
    return isinstance(base, mmap.mmap) and not array.flags.writeable


def test_raster_is_bit_packed_and_sizes_follow_the_layout(tmp_path, dataset):
    features = feature_config_for("relation")
    cached = cached_split_samples(dataset, "train", "relation", features, tmp_path, progress=False)
    bits = cached.arrays["raster_bits"]
    assert bits.shape == (len(cached), features.raster_channels, features.raster_size_px, features.raster_size_px // 8)
    polylines = int(cached.arrays["polyline_offsets"][-1])
    assert polylines == sum(len(cached[i].vectors) for i in range(len(cached)))
    assert os.path.getsize(cached.directory / "vectors.bin") == polylines * features.max_vectors * 29 * 4


def tiny(**overrides) -> TrainConfig:
    values = dict(epochs=2, batch_size=4, num_workers=1, lr_decay_every_epochs=1, max_samples=8)
    values.update(overrides)
    return TrainConfig.cpu(**values)


def test_training_on_the_cache_is_the_same_run_and_a_second_run_reuses_it(tmp_path, dataset, monkeypatch):
    cache = tmp_path / "cache"
    plain = train_kind("relation", dataset, tmp_path / "plain", train_config=tiny(), progress=False)
    cached = train_kind("relation", dataset, tmp_path / "cached", train_config=tiny(), progress=False,
                        feature_cache=cache)
    assert [h["train"] for h in plain.history] == [h["train"] for h in cached.history]
    assert [h["val"] for h in plain.history] == [h["val"] for h in cached.history]
    a = torch.load(plain.last, weights_only=True)["model"]
    b = torch.load(cached.last, weights_only=True)["model"]
    assert all(torch.equal(a[name], b[name]) for name in a)
    assert (cached.num_train_samples, cached.num_val_samples) == (plain.num_train_samples, plain.num_val_samples)

    manifest = cache / "relation-train" / feature_cache.MANIFEST_NAME
    stamp = os.stat(manifest).st_mtime_ns, os.stat(manifest).st_ino

    def no_rebuild(*args, **kwargs):
        raise AssertionError("the cache was rebuilt")

    monkeypatch.setattr(feature_cache, "write_cache", no_rebuild)
    assert main(["train", "relation", "--data", str(dataset), "--out", str(tmp_path / "cli"), "--epochs", "1",
                 "--max-samples", "4", "--workers", "1", "--feature-cache", str(cache), "--quiet"]) == 0
    assert (os.stat(manifest).st_mtime_ns, os.stat(manifest).st_ino) == stamp
    assert sorted(p.name for p in cache.iterdir() if not p.name.startswith(".")) == ["relation-train", "relation-val"]


def test_a_cache_of_another_dataset_or_feature_config_is_an_error(tmp_path, dataset):
    features = feature_config_for("relation")
    cached_split_samples(dataset, "train", "relation", features, tmp_path, progress=False)
    other = make_dataset(tmp_path / "other", 2, 100)
    with pytest.raises(DatasetError, match=r"cache\.json: dataset_manifest_sha256: the cache holds"):
        cached_split_samples(other, "train", "relation", features, tmp_path, progress=False)
    bigger = dataclasses.replace(features, max_goals=features.max_goals + 1)
    with pytest.raises(DatasetError, match=r"cache\.json: feature_config\.max_goals: the cache holds 1600"):
        cached_split_samples(dataset, "train", "relation", bigger, tmp_path, progress=False)
    key = CacheKey.for_dataset(dataset, "train", "relation", features)
    with pytest.raises(DatasetError, match="features_source_sha256"):
        open_cache(tmp_path / "relation-train", dataclasses.replace(key, features_source_sha256="0" * 64))
    assert len(open_cache(tmp_path / "relation-train", key)) > 0


def test_a_damaged_cache_is_an_error_naming_the_file(tmp_path, dataset):
    features = feature_config_for("relation")
    directory = cached_split_samples(dataset, "train", "relation", features, tmp_path, progress=False).directory
    key = CacheKey.for_dataset(dataset, "train", "relation", features)
    raster = directory / "raster_bits.bin"
    data = bytearray(raster.read_bytes())
    data[len(data) // 2] ^= 0x10
    raster.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"raster_bits\.bin: sha256 does not match"):
        open_cache(directory, key)
    vectors = directory / "vectors.bin"
    vectors.write_bytes(vectors.read_bytes()[:-4])
    with pytest.raises(DatasetError, match=r"vectors\.bin: \d+ bytes, expected \d+ \(truncated"):
        open_cache(directory, key, verify=False)
    (directory / "cache.json").write_text("{")
    with pytest.raises(DatasetError, match=r"cache\.json: not a readable feature-cache manifest"):
        cached_split_samples(dataset, "train", "relation", features, tmp_path, progress=False)
    (directory / "cache.json").unlink()
    with pytest.raises(DatasetError, match=r"cache\.json: missing"):
        open_cache(directory, key)


def test_a_failed_build_leaves_nothing_behind(tmp_path, dataset):
    features = feature_config_for("relation")
    key = CacheKey.for_dataset(dataset, "train", "relation", features)

    def failing():
        yield from iter_sample_chunks(list(iter_dataset(dataset, "train"))[:2], "relation", features)
        raise RuntimeError("worker died")

    with pytest.raises(RuntimeError, match="worker died"):
        build_cache(tmp_path / "relation-train", key, failing(), progress=False)
    assert list(tmp_path.iterdir()) == []


KILLED_BUILD = """
import sys, time
from pathlib import Path
from m2i_sim.training import feature_cache
from m2i_sim.training.samples import feature_config_for

real = feature_cache.iter_sample_chunks
marker = Path(sys.argv[3])

def stalling(*args, **kwargs):
    yield from real(*args, **kwargs)
    marker.write_text("written")  # every chunk is on disk, cache.json is not
    time.sleep(120)

feature_cache.iter_sample_chunks = stalling
feature_cache.cached_split_samples(sys.argv[1], "train", "relation", feature_config_for("relation"), sys.argv[2],
                                   progress=False)
"""


def test_a_killed_build_leaves_no_complete_cache_and_is_rebuilt(tmp_path, dataset):
    cache, marker = tmp_path / "cache", tmp_path / "marker"
    child = subprocess.Popen([sys.executable, "-c", KILLED_BUILD, str(dataset), str(cache), str(marker)])
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert child.poll() is None and time.monotonic() < deadline, "the build did not get going"
            time.sleep(0.05)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert not (cache / "relation-train").exists()
    strays = [p for p in cache.iterdir() if p.name.startswith(".relation-train.tmp-")]
    assert len(strays) == 1 and (strays[0] / "vectors.bin").stat().st_size > 0
    features = feature_config_for("relation")
    cached = cached_split_samples(dataset, "train", "relation", features, cache, progress=False)
    assert not strays[0].exists()
    built = load_split_samples(dataset, "train", "relation", features, progress=False)
    assert len(cached) == len(built)
    assert_same_sample(built[-1], cached[-1])


WAITING_READER = """
import sys
from m2i_sim.training import feature_cache
from m2i_sim.training.samples import feature_config_for

def no_build(*args, **kwargs):
    raise SystemExit("built the cache instead of waiting for the lock")

feature_cache.write_cache = no_build
samples = feature_cache.cached_split_samples(sys.argv[1], "train", "relation", feature_config_for("relation"),
                                             sys.argv[2], progress=False)
print(len(samples), samples[0].scenario_id)
"""


def waiting_for_a_lock(pid: int) -> bool:
    """Whether process `pid` is blocked on a file lock (Linux lists waiters as "-> " in /proc/locks)."""
    return any(line.split()[1] == "->" and line.split()[5] == str(pid)
               for line in Path("/proc/locks").read_text().splitlines())


def test_a_second_process_waits_for_the_builder_and_reuses_its_cache(tmp_path, dataset):
    features = feature_config_for("relation")
    key = CacheKey.for_dataset(dataset, "train", "relation", features)
    tmp_path.mkdir(exist_ok=True)
    with open(tmp_path / ".relation-train.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # as a builder holds it
        child = subprocess.Popen([sys.executable, "-c", WAITING_READER, str(dataset), str(tmp_path)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while not waiting_for_a_lock(child.pid):  # the cache is built only once the child waits for it
            assert child.poll() is None and time.monotonic() < deadline, "the reader did not wait for the lock"
            time.sleep(0.05)
        chunks = iter_sample_chunks(iter_dataset(dataset, "train"), "relation", features)
        build_cache(tmp_path / "relation-train", key, chunks, progress=False)
    out, err = child.communicate(timeout=60)
    assert child.returncode == 0, err
    built = load_split_samples(dataset, "train", "relation", features, progress=False)
    assert out.split() == [str(len(built)), built[0].scenario_id]
