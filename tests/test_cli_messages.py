"""What the command line says when a user asks for the wrong thing, or asks what it is doing."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

import m2i_sim
from m2i_sim.cli import main
from m2i_sim.errors import FormatError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli-messages") / "ds"
    assert main(["generate", "--episodes", "20", "--seed", "70", "--out", str(out), "--quiet"]) == 0
    return out


def test_version_is_the_package_version(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out.strip() == f"m2i-sim {declared}" == f"m2i-sim {m2i_sim.__version__}"


def test_evaluate_names_the_split_and_how_many_scenes(dataset, tmp_path, capsys):
    assert main(["evaluate", "--data", str(dataset), "--json", str(tmp_path / "e.json"), "--limit", "20"]) == 0
    captured = capsys.readouterr()
    # 20 episodes: the test split holds 2 of them (10%), so --limit 20 evaluates 2 and the bar counts to 2
    assert f"evaluate: split test of {dataset}, 2 scenes" in captured.out
    assert "/2 " in captured.err and "/20 " not in captured.err
    assert "split test: 2 scenes" in captured.out


def test_evaluate_says_when_the_limit_cuts(dataset, tmp_path, capsys):
    assert main(["evaluate", "--data", str(dataset), "--json", str(tmp_path / "e.json"), "--split", "all",
                 "--limit", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"evaluate: split all of {dataset}, 20 scenes, the first 3 eligible (--limit)" in printed
    assert "  by family: " in printed and "  by true label (recall): FIRST_INFLUENCES " in printed
    relation = json.loads((tmp_path / "e.json").read_text())["relation"]
    families = relation["by_family"]
    assert sum(f["num_scenes"] for f in families.values()) == relation["num_scenes"] == 3
    assert np.sum([f["confusion"] for f in families.values()], axis=0).tolist() == relation["confusion"]


def test_a_bad_split_lists_all_as_well(dataset, tmp_path, capsys):
    assert main(["evaluate", "--data", str(dataset), "--json", str(tmp_path / "e.json"), "--split", "bogus"]) == 2
    err = capsys.readouterr().err
    assert "split: 'bogus' is not one of train, val, test (or all)" in err
    assert not (tmp_path / "e.json").exists()


def test_generate_into_a_used_directory_says_what_to_do(dataset, tmp_path, capsys):
    assert main(["generate", "--episodes", "20", "--seed", "70", "--out", str(dataset), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "it holds a dataset: add --resume to finish it" in err and "resume=True" not in err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main(["generate", "--episodes", "2", "--seed", "0", "--out", str(other), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "holds notes.txt" in err and "no manifest.json, so it is not a dataset" in err and "--resume" not in err
    assert (other / "notes.txt").read_text() == "mine"


def test_demo_rejects_bad_workers_before_printing_anything(tmp_path, capsys):
    assert main(["demo", "--workers", "0", "--out", str(tmp_path / "demo")]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "workers: expected an integer >= 1, got 0" in captured.err
    assert not (tmp_path / "demo").exists()


def test_load_womd_of_a_missing_path_names_no_record(tmp_path):
    with pytest.raises(FormatError) as missing:
        list(m2i_sim.load_womd(tmp_path / "nope.tfrecord"))
    assert str(missing.value) == f"{tmp_path / 'nope.tfrecord'}: no such file or directory"
    with pytest.raises(FormatError, match="no WOMD files found there") as empty:
        list(m2i_sim.load_womd(tmp_path))
    assert "record" not in str(empty.value)


def test_relation_summary_by_hand():
    from m2i_sim.studies.evaluation import _relation_summary

    confusion = np.array([[3, 1, 0], [0, 2, 2], [1, 0, 1]])  # [true][predicted]: FIRST, SECOND, NONE
    summary = _relation_summary(confusion)
    assert summary["accuracy"] == pytest.approx(6 / 10) and summary["num_scenes"] == 10
    assert summary["by_label"] == {"FIRST_INFLUENCES": {"num_scenes": 4, "recall": 0.75},
                                   "SECOND_INFLUENCES": {"num_scenes": 4, "recall": 0.5},
                                   "NONE": {"num_scenes": 2, "recall": 0.5}}
    empty = _relation_summary(np.zeros((3, 3), np.int64))
    assert empty["accuracy"] is None and empty["by_label"]["NONE"] == {"num_scenes": 0, "recall": None}
