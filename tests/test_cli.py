"""The `m2i-sim` command line: generate, describe, resume, and clean errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

import m2i_sim
from m2i_sim.cli import main


def test_generate_describe_and_load(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["generate", "--episodes", "12", "--seed", "40", "--out", str(out), "--shard-size", "4", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "12 of 12 scenes" in printed and "labels:" in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete"
    scenes = list(m2i_sim.load_dataset(out))
    assert [s.source.split("/")[-1] for s in scenes] == [str(seed) for seed in range(40, 52)]
    assert main(["describe", str(out)]) == 0
    assert "12 of 12 scenes" in capsys.readouterr().out


def test_resume_after_losing_a_shard_regenerates_it_identically(tmp_path):
    out = tmp_path / "ds"
    args = ["generate", "--episodes", "8", "--seed", "3", "--out", str(out), "--shard-size", "4", "--quiet"]
    assert main(args) == 0
    before = [s.tracks.x_m.copy() for s in m2i_sim.load_dataset(out)]
    (out / "shard-00001.npz").unlink()
    with pytest.warns(UserWarning, match="regenerating shard-00001.npz"):
        assert main(args + ["--resume"]) == 0
    after = [s.tracks.x_m for s in m2i_sim.load_dataset(out)]
    assert len(after) == len(before) == 8
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)


def test_errors_are_reported_not_raised(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["generate", "--episodes", "2", "--seed", "0", "--out", str(out), "--quiet"]) == 2
    assert "not empty (holds notes.txt)" in capsys.readouterr().err
    assert main(["generate", "--episodes", "2", "--seed", "0", "--out", str(tmp_path / "x"), "--families", "racetrack",
                 "--quiet"]) == 2
    assert "racetrack" in capsys.readouterr().err
