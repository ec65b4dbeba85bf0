"""`m2i-sim rollout` and `m2i-sim suite` end to end (small: cv / oracle reactors, few variants)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_closed_loop import _forced_truth

from m2i_sim.cli import main
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec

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
    assert data["metrics"]["reactor_offroad_wosac"] is None  # a synthetic map has no road edges


def _rollout_metrics(tmp_path, spec: str, *options: str) -> dict:
    out = tmp_path / "r.json"
    assert main(["rollout", str(SCENARIOS / f"{spec}.toml"), *options, "--json", str(out)]) == 0
    return json.loads(out.read_text())["metrics"]


# The closed-loop oracle replans from the state it has reached, so even tracking its plans perfectly it
# drifts from the generator's own run of the same counterfactual: 0.02 m on the braking lead
# (test_closed_loop bounds it by 0.3 m over three scenes). 0.05 m is well below what another reactor
# changes: the controller's lag alone takes 0.67 m off the gap, a non-reacting one all 12 m.
ORACLE_DRIFT_M = 0.05


def test_rollout_of_the_oracle_is_the_generators_counterfactual(tmp_path):
    """The oracle reactor of `m2i-sim rollout` keeps the gap the generator's route-space oracle keeps
    behind the braking lead (that run does not go through the closed loop at all)."""
    scene = load_spec(SCENARIOS / "braking_lead.toml")
    truth = _forced_truth(scene)  # (A, T, 2): both on one straight lane, one behind the other
    lead, follower = scene.influencer, scene.reactor
    length = scene.context.length_m
    gap = np.linalg.norm(truth[lead] - truth[follower], axis=-1) - (length[lead] + length[follower]) / 2
    metrics = _rollout_metrics(tmp_path, "braking_lead", "--policy", "oracle", "--perfect-tracking")
    assert metrics["min_gap_m"] == pytest.approx(float(gap[scene.current_index:].min()), abs=ORACLE_DRIFT_M)
    assert metrics["reactor_collided"] is False and metrics["passed_first"] == "influencer"


def test_rollout_scores_fidelity_against_the_oracle(tmp_path):
    """A reactor's fidelity is its distance from the oracle reactor's rollout under the same plan."""
    scene = load_spec(SCENARIOS / "braking_lead.toml")
    cv, oracle = (rollout(scene, make_policies(scene, kind)) for kind in (PolicyKind.CV, PolicyKind.ORACLE))
    now = scene.current_index
    distance = np.linalg.norm(cv.tracks.xy_m[scene.reactor, now:] - oracle.tracks.xy_m[scene.reactor, now:], axis=-1)
    metrics = _rollout_metrics(tmp_path, "braking_lead", "--policy", "cv")
    assert metrics["fidelity_ade_m"] == pytest.approx(float(distance.mean()), rel=1e-9)
    assert metrics["fidelity_fde_m"] == pytest.approx(float(distance[-1]), rel=1e-9)
    assert metrics["fidelity_ade_m"] > 5.0  # it rams the lead the oracle stops behind
    assert metrics["reactor_collided"] is True and metrics["order_agrees"] is True


def test_rollout_prints_the_reactors_fallbacks_and_yields(capsys):
    # at the roundabout entry every predicted mode of the paper's M2I reactor runs into the circulating car's plan
    assert main(["rollout", str(SCENARIOS / "roundabout_entry.toml"), "--policy", "m2i", "--reactor", "paper"]) == 0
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
    assert "collision rate" in capsys.readouterr().out
    # Each spec's first variant is its own plan: the suite's rows are what `m2i-sim rollout` scores for
    # it (the oracle's own rollout, and cv against that oracle, not against itself).
    for spec in ("braking_lead", "four_way_crossing"):
        name = load_spec(SCENARIOS / f"{spec}.toml").name
        for policy in ("cv", "oracle"):
            row = next(r for r in data["rollouts"] if (r["spec"], r["variant"], r["policy"]) == (name, 0, policy))
            assert row["perturbation"] == "identity"
            alone = _rollout_metrics(tmp_path, spec, "--policy", policy)
            for key in ("fidelity_ade_m", "min_gap_m", "reactor_collided", "passed_first", "oracle_passed_first"):
                assert row[key] == alone[key], (spec, policy, key)  # the same rollouts on one machine: exact
    cv_rows = [r for r in data["rollouts"] if r["policy"] == "cv"]
    assert all(r["fidelity_ade_m"] > 1.0 for r in cv_rows)  # it never brakes; the oracle reactor does
    # The same seed draws the same plans.
    again = tmp_path / "again.json"
    assert main(args[:4] + [str(again)] + args[5:]) == 0
    first = [(r["spec"], r["perturbation"], r["policy"], r["fidelity_ade_m"]) for r in data["rollouts"]]
    second = [(r["spec"], r["perturbation"], r["policy"], r["fidelity_ade_m"])
              for r in json.loads(again.read_text())["rollouts"]]
    assert first == second
