"""The learned reactors rolled out: the `marginal` policy in closed loop (it ignores the influencer's
plan, drives its most likely mode, batches exactly), and the suite with both learned policies."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from m2i_sim.cli import main
from m2i_sim.policies.learned import LearnedPolicyConfig, Reactor
from m2i_sim.policies.perturbations import StopAndWait
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.sim.rollout import rollout, rollout_batched
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.studies.drivable_area import scene_drivable_area
from m2i_sim.studies.scoring import score_rollout
from m2i_sim.studies.suite import SuiteConfig, run_suite

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


@pytest.fixture(scope="module")
def predictor() -> M2IPredictor:
    return M2IPredictor.from_checkpoints()


@pytest.fixture(scope="module")
def left_turn():
    return load_spec(SCENARIOS / "unprotected_left.toml")


@pytest.fixture(scope="module")
def stopping(left_turn):
    """The same scene (same history) with the oncoming car told to stop 20 m ahead for 3 s."""
    return left_turn.with_plan(StopAndWait(at_m=20.0, wait_s=3.0).apply(left_turn.influencer_plan))


def _reactor_replans(result):
    return [r for r in result.replans if r.agent == result.reactor]


def _roll(scene, kind, predictor, learned=None):
    return rollout(scene, make_policies(scene, kind, predictor=predictor, learned=learned))


def test_the_marginal_reactor_drives_its_most_likely_mode_and_never_conditions(left_turn, predictor):
    result = _roll(left_turn, PolicyKind.MARGINAL, predictor)
    r, ci = left_turn.reactor, left_turn.current_index
    assert result.policies[r] == "marginal"
    replans = _reactor_replans(result)
    assert [p.step for p in replans] == list(range(ci, ci + left_turn.horizon_steps, 5))  # 2 Hz by default
    for p in replans:
        # Under the default mode choice too: the marginal policy sees no plans, so it has nothing to keep clear of.
        assert p.debug["conditioned_on"] is None and p.debug["fallback"] is None
        assert p.debug["chosen"] == int(np.argmax(p.debug["mode_log_probs"]))
    assert result.tracks.valid[r].all() and np.isfinite(result.tracks.xy_m[r]).all()
    assert np.hypot(*(result.tracks.xy_m[r, -1] - result.tracks.xy_m[r, ci])) > 5.0  # it drives
    again = _roll(left_turn, PolicyKind.MARGINAL, predictor)
    np.testing.assert_array_equal(again.tracks.xy_m, result.tracks.xy_m)


def test_the_marginal_reactor_ignores_the_influencers_plan_the_m2i_one_does_not(left_turn, stopping, predictor):
    def first_modes(scene, kind, learned=None):
        return np.asarray(_reactor_replans(_roll(scene, kind, predictor, learned))[0].debug["modes_xy_m"])

    # The first replan sees the same history under both plans: only a plan-conditioned model can tell them apart.
    np.testing.assert_array_equal(first_modes(left_turn, PolicyKind.MARGINAL),
                                  first_modes(stopping, PolicyKind.MARGINAL))
    always = LearnedPolicyConfig(gate_by_relation=False)
    conditioned = [first_modes(scene, PolicyKind.M2I, always) for scene in (left_turn, stopping)]
    assert np.abs(conditioned[0] - conditioned[1]).max() > 0.5


def test_marginal_rollouts_batch_exactly(left_turn, stopping, predictor):
    scenes = (left_turn, stopping)
    alone = [_roll(scene, PolicyKind.MARGINAL, predictor) for scene in scenes]
    batched = rollout_batched([(s, make_policies(s, PolicyKind.MARGINAL, predictor=predictor), None) for s in scenes])
    for a, b in zip(alone, batched):
        assert np.abs(a.tracks.xy_m - b.tracks.xy_m).max() < 1e-4
    r = left_turn.reactor
    assert np.abs(alone[0].tracks.xy_m[r] - alone[1].tracks.xy_m[r]).max() > 0.1  # later replans see the stop happen


def test_rollout_command_with_the_marginal_policy(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["rollout", str(SCENARIOS / "unprotected_left.toml"), "--policy", "marginal", "--json", str(out)]) == 0
    assert "(reactor, marginal)" in capsys.readouterr().out
    assert '"policy": "marginal"' in out.read_text()


def test_suite_runs_both_learned_reactors_as_single_rollouts_would(tmp_path, predictor):
    specs = tmp_path / "specs"
    specs.mkdir()
    shutil.copy(SCENARIOS / "roundabout_entry.toml", specs)
    # the paper's reactor: at this entry its modes run into the circulating car, so the guard acts
    paper = LearnedPolicyConfig(reactor=Reactor.PAPER)
    config = SuiteConfig(seed=2, variants_per_spec=2, policies=(PolicyKind.M2I, PolicyKind.MARGINAL, PolicyKind.ORACLE),
                         learned=paper)
    result = run_suite(specs, config)
    assert result["num_rollouts"] == 2 * 3
    rows = {(r["policy"], r["variant"]): r for r in result["rollouts"]}
    assert set(rows) == {(p, k) for p in ("m2i", "marginal", "oracle") for k in (0, 1)}
    # Variant 0 is the spec's own plan: its rows are the scores of a plain rollout of the spec.
    scene = load_spec(specs / "roundabout_entry.toml")
    reference = rollout(scene, make_policies(scene, PolicyKind.ORACLE))
    area = scene_drivable_area(scene)
    for kind in (PolicyKind.M2I, PolicyKind.MARGINAL):
        expected = score_rollout(scene, _roll(scene, kind, predictor, paper), reference, area).as_dict()
        row = rows[(kind.value, 0)]
        for key in ("fidelity_ade_m", "min_gap_m", "reactor_fallback_share"):
            assert row[key] == pytest.approx(expected[key], abs=1e-4), (kind, key)
        assert row["passed_first"] == expected["passed_first"]
    summary = result["policies"]
    # The m2i reactor keeps clear of the circulating car's plan with fallbacks; the marginal one cannot.
    assert summary["m2i"]["fallback_share"] > 0 and summary["marginal"]["fallback_share"] == 0
    assert summary["oracle"]["fidelity_ade"] == 0.0
    assert rows[("m2i", 0)]["fidelity_ade_m"] != rows[("marginal", 0)]["fidelity_ade_m"]
