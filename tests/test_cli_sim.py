"""`m2i-sim rollout` and `m2i-sim suite` end to end (small: cv / oracle reactors, few variants)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from m2i_sim.cli import main

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def test_rollout_prints_the_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["rollout", str(SCENARIOS / "four_way_crossing.toml"), "--policy", "cv", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "four-way-crossing" in printed and "ADE vs oracle m" in printed
    data = json.loads(out.read_text())
    assert data["policy"] == "cv" and data["scene"] == "four-way-crossing"
    for key in ("reactor_collided", "passed_first", "min_gap_m", "fidelity_ade_m", "order_agrees"):
        assert key in data["metrics"]


def test_rollout_of_the_oracle_agrees_with_itself(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["rollout", str(SCENARIOS / "braking_lead.toml"), "--policy", "oracle", "--json", str(out)]) == 0
    metrics = json.loads(out.read_text())["metrics"]
    assert metrics["fidelity_ade_m"] == 0.0 and metrics["order_agrees"] is True
    assert metrics["reactor_collided"] is False


def test_rollout_prints_the_reactors_fallbacks_and_yields(capsys):
    # at the roundabout entry every predicted mode of the M2I reactor runs into the circulating car's plan
    assert main(["rollout", str(SCENARIOS / "roundabout_entry.toml"), "--policy", "m2i"]) == 0
    printed = capsys.readouterr().out
    assert "fallback: no predicted mode of entering stays clear of circulating's plan" in printed
    assert "yield: entering slows below" in printed


def test_rollout_errors_name_the_problem(tmp_path, capsys):
    assert main(["rollout", str(tmp_path / "missing.toml")]) != 0
    assert "no such spec file" in capsys.readouterr().err
    assert main(["rollout", str(SCENARIOS / "braking_lead.toml"), "--policy", "telepathy"]) != 0
    assert "unknown policy 'telepathy'" in capsys.readouterr().err


@pytest.mark.slow
def test_suite_writes_per_policy_rates(tmp_path, capsys):
    specs = tmp_path / "specs"
    specs.mkdir()
    for name in ("braking_lead", "four_way_crossing"):
        shutil.copy(SCENARIOS / f"{name}.toml", specs)
    out = tmp_path / "suite.json"
    args = ["suite", "--seed", "3", "--json", str(out), "--scenarios", str(specs), "--variants", "2",
            "--policies", "cv", "oracle", "--workers", "1", "--quiet"]
    assert main(args) == 0
    data = json.loads(out.read_text())
    assert data["num_rollouts"] == 2 * 2 * 2 and set(data["policies"]) == {"cv", "oracle"}
    for name in ("cv", "oracle"):
        for key in ("collision_rate", "order_agreement", "fidelity_ade"):
            assert key in data["policies"][name]
    oracle = data["policies"]["oracle"]
    assert oracle["fidelity_ade"] == 0.0 and oracle["order_agreement"] == 1.0 and oracle["collision_rate"] == 0.0
    assert "collision rate" in capsys.readouterr().out
    # The same seed draws the same plans.
    again = tmp_path / "again.json"
    assert main(args[:4] + [str(again)] + args[5:]) == 0
    first = [(r["spec"], r["perturbation"], r["policy"], r["fidelity_ade_m"]) for r in data["rollouts"]]
    second = [(r["spec"], r["perturbation"], r["policy"], r["fidelity_ade_m"])
              for r in json.loads(again.read_text())["rollouts"]]
    assert first == second
