"""Kill and resume for real: `m2i-sim generate`, `sweep` and `train` run as subprocesses, are SIGKILLed once
part of their output is on disk, then resumed; the result must equal an uninterrupted run's (the same
dataset bytes; the same sweep rows, none lost or repeated; training from the last finished epoch on)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

import m2i_sim.training.loop as loop
from m2i_sim.cli import main
from m2i_sim.models import load_checkpoint
from m2i_sim.scenario.dataset import iter_dataset
from m2i_sim.studies.sweep import TIMING_KEYS
from m2i_sim.training import (TrainConfig, build_samples, collate_fn_for, feature_config_for, feature_config_to_dict,
                              fit, model_config_for, new_model)

SPEC = Path(__file__).resolve().parents[1] / "scenarios" / "unprotected_left.toml"
EPISODES, SEED, SHARD_SIZE = 24, 5, 4  # 8 shards (a shard never spans two splits)
SWEEP_GRID = ("delay=0:2.75:0.25",)  # 12 variants
POLL_S = 0.005


def _kill_once(args: list[str], ready: Callable[[], bool], log: Path, timeout_s: float = 120.0) -> None:
    """Run `m2i-sim ARGS` in a new process group and SIGKILL the group as soon as `ready()` holds."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    with open(log, "w") as out:
        process = subprocess.Popen([sys.executable, "-m", "m2i_sim.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                                   env=env, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    try:
        while not ready():
            if process.poll() is not None:
                pytest.fail(f"m2i-sim {args[0]} ended (exit {process.returncode}) before it could be killed:\n"
                            f"{log.read_text()}")
            if time.monotonic() > deadline:
                pytest.fail(f"m2i-sim {args[0]}: no partial output after {timeout_s} s:\n{log.read_text()}")
            time.sleep(POLL_S)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)
    assert process.returncode == -signal.SIGKILL, log.read_text()


# ---------------------------------------------------------------------------------------------- generate


def _generate_args(out: Path) -> list[str]:
    return ["generate", "--episodes", str(EPISODES), "--seed", str(SEED), "--out", str(out),
            "--shard-size", str(SHARD_SIZE), "--quiet"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The uninterrupted run."""
    out = tmp_path_factory.mktemp("kill") / "data"
    assert main(_generate_args(out)) == 0
    return out


def _shards(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.glob("shard-*.npz"))}


def _recorded_shards(directory: Path) -> list[str]:
    """The shards the manifest records as finished (with their sha256)."""
    try:
        manifest = json.loads((directory / "manifest.json").read_text())
    except (OSError, ValueError):  # not written yet (it is replaced atomically, never half-written)
        return []
    return [shard["file"] for shard in manifest["shards"] if shard.get("sha256")]


@pytest.mark.slow
def test_generate_killed_midway_resumes_to_the_same_dataset(tmp_path, dataset, capsys):
    out = tmp_path / "data"
    _kill_once(_generate_args(out), lambda: bool(_recorded_shards(out)), tmp_path / "generate.log")
    recorded = _recorded_shards(out)
    assert 1 <= len(recorded) < len(_shards(dataset))  # killed midway
    assert json.loads((out / "manifest.json").read_text())["status"] != "complete"
    inodes = {name: (out / name).stat().st_ino for name in recorded}

    assert main(_generate_args(out) + ["--resume"]) == 0
    assert f"{EPISODES} of {EPISODES} scenes" in capsys.readouterr().out
    assert _shards(out) == _shards(dataset)
    assert (out / "manifest.json").read_bytes() == (dataset / "manifest.json").read_bytes()
    assert {name: (out / name).stat().st_ino for name in recorded} == inodes  # finished shards were kept
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temporary file left


# ---------------------------------------------------------------------------------------------- sweep


def _sweep_args(out: Path) -> list[str]:
    return ["sweep", str(SPEC), *[a for axis in SWEEP_GRID for a in ("--grid", axis)], "--policy", "cv", "--oracle",
            "--workers", "1", "--batch-size", "1", "--no-rrd", "--out", str(out), "--quiet"]


def _results(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as handle:
        return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in csv.DictReader(handle)]


@pytest.mark.slow
def test_sweep_killed_midway_resumes_without_losing_or_repeating_a_row(tmp_path, capsys):
    straight = tmp_path / "straight"
    assert main(_sweep_args(straight)) == 0
    expected = _results(straight)
    assert len(expected) == 12

    out = tmp_path / "killed"
    variants = out / "variants"
    _kill_once(_sweep_args(out), lambda: variants.is_dir() and any(variants.glob("v*.json")), tmp_path / "sweep.log")
    finished = {p.name: p.stat().st_mtime_ns for p in variants.glob("v*.json")}
    assert 1 <= len(finished) < len(expected) and not (out / "results.csv").exists()
    capsys.readouterr()

    assert main(_sweep_args(out) + ["--resume"]) == 0
    printed = capsys.readouterr().out
    assert f"computed {len(expected) - len(finished)}, reused {len(finished)}" in printed
    assert {name: (variants / name).stat().st_mtime_ns for name in finished} == finished  # not recomputed
    rows = _results(out)
    assert [r["variant"] for r in rows] == [f"v{i:04d}" for i in range(12)]  # each once, in order
    assert rows == expected
    assert not list(variants.glob(".*"))


# ---------------------------------------------------------------------------------------------- train


def _train_args(data: Path, out: Path) -> list[str]:
    return ["train", "marginal", "--data", str(data), "--out", str(out), "--epochs", "3", "--max-samples", "8",
            "--workers", "1", "--quiet"]


def _state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


@pytest.mark.slow
def test_train_killed_after_an_epoch_resumes_from_it(tmp_path, dataset):
    straight = tmp_path / "straight"
    assert main(_train_args(dataset, straight)) == 0

    out = tmp_path / "killed"
    _kill_once(_train_args(dataset, out), lambda: (out / "last.pt").exists(), tmp_path / "train.log")
    killed = _state(out / "last.pt")
    finished = int(killed["epoch"])
    assert 1 <= finished < 3 and [h["epoch"] for h in killed["history"]] == list(range(1, finished + 1))

    assert main(_train_args(dataset, out) + ["--resume"]) == 0
    resumed, reference = _state(out / "last.pt"), _state(straight / "last.pt")
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2, 3]
    assert history[:finished] == killed["history"]  # the finished epochs were not run again (same timings)
    for name, value in reference["model"].items():
        assert torch.equal(resumed["model"][name], value), name
    # The best-epoch checkpoint is the uninterrupted run's too.
    (ours, our_meta), (theirs, their_meta) = (load_checkpoint(d / "marginal.pt", expected_kind="marginal")
                                              for d in (out, straight))
    assert our_meta["extra"]["epoch"] == their_meta["extra"]["epoch"]
    for (name, a), b in zip(ours.state_dict().items(), theirs.state_dict().values()):
        assert torch.equal(a, b), name


# ---------------------------------------------------------------------------------------------- train, in-process:
# a kill at each file write of the loop, simulated


class _Killed(BaseException):
    """Stands for SIGKILL inside one process: nothing after it runs."""


TINY = dict(epochs=2, batch_size=2, num_workers=1, lr_decay_every_epochs=1)


@pytest.fixture(scope="module")
def marginal_samples(dataset):
    features = feature_config_for("marginal")
    return features, build_samples(list(iter_dataset(dataset, "train"))[:3], "marginal", features, progress=False)[:4]


def _fit(samples, out: Path, resume: bool = False):
    features, train = samples
    config = TrainConfig.cpu(**TINY)
    model = new_model("marginal", model_config_for(features), config.seed)
    return fit(model, "marginal", train, train[:2], collate_fn_for("marginal", features), config, out, resume=resume,
               progress=False, extra_meta={"feature_config": feature_config_to_dict(features)})


@pytest.fixture(scope="module")
def straight_fit(marginal_samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "straight"
    _fit(marginal_samples, out)
    return out


def _best_epoch(history: list[dict]) -> int:
    """The epoch <kind>.pt must hold: the lowest validation minFDE, the last of equals."""
    return min(history, key=lambda h: (h["val"]["min_fde_m"], -h["epoch"]))["epoch"]


@pytest.mark.parametrize("killed_at", range(6))  # each file write of two epochs (last.pt, history, marginal.pt)
def test_a_kill_at_any_write_of_training_resumes_to_the_uninterrupted_run(tmp_path, marginal_samples, straight_fit,
                                                                         monkeypatch, killed_at):
    writes = {"count": 0}

    def counted(write):
        def wrapper(*args, **kwargs):
            if writes["count"] == killed_at:
                raise _Killed
            writes["count"] += 1
            return write(*args, **kwargs)
        return wrapper

    out = tmp_path / "killed"
    with monkeypatch.context() as patch:
        patch.setattr(loop, "write_atomically", counted(loop.write_atomically))
        patch.setattr(loop, "save_checkpoint", counted(loop.save_checkpoint))
        try:
            _fit(marginal_samples, out)
        except _Killed:
            pass
        else:  # two epochs write 5 files, or 6 when the second is the best (a checkpoint more)
            assert killed_at == 5
    if (out / "last.pt").exists():  # the best epoch up to its own is on disk (or the next one's, which resume redoes)
        history = _state(out / "last.pt")["history"]
        saved = load_checkpoint(out / "marginal.pt", expected_kind="marginal")[1]["extra"]["epoch"]
        assert saved in (_best_epoch(history), len(history) + 1)

    result = _fit(marginal_samples, out, resume=True)
    assert [h["epoch"] for h in result.history] == [1, 2]
    resumed, reference = _state(out / "last.pt"), _state(straight_fit / "last.pt")
    assert all(torch.equal(a, b) for a, b in zip(resumed["model"].values(), reference["model"].values()))
    (ours, our_meta), (theirs, their_meta) = (load_checkpoint(d / "marginal.pt", expected_kind="marginal")
                                              for d in (out, straight_fit))
    assert our_meta["extra"]["epoch"] == their_meta["extra"]["epoch"] == _best_epoch(reference["history"])
    assert all(torch.equal(a, b) for a, b in zip(ours.state_dict().values(), theirs.state_dict().values()))
