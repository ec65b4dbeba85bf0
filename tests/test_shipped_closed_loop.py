"""The shipped M2I reactors (the paper's, the default, and the plan-aware one) in closed loop: on two
bundled specs each drives like the oracle reactor.

For each case (a spec under its own influencer plan, and under a plan where the influencer stops
short, so that the oracle reactor goes first) the shipped m2i reactor and the oracle reactor (the
true counterfactual response) are rolled out under the same plan and scored as the suite scores
them (`studies.scoring.score_rollout`). The m2i reactor must not collide, must pass the conflict
area in the oracle's order, and stay near the oracle's trajectory.

Measured with the shipped checkpoints (mean distance to the oracle reactor), the paper's reactor:
unprotected_left 2.03 m (own plan) and 2.57 m (stop); four_way_crossing 1.26 m and 2.27 m. Randomly
initialised models of the
same configs (torch seed 0): 33.8, 32.1, 27.6 and 13.5 m, and on both own plans the random reactor
goes first where the oracle yields. The cases cover both orders, so neither "always yield" nor
"always go" passes.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from m2i_sim.policies.learned import LearnedPolicyConfig, Reactor
from m2i_sim.policies.perturbations import Compose, Perturbation, StopAndWait
from m2i_sim.predict import M2IPredictor
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.studies.drivable_area import scene_drivable_area
from m2i_sim.studies.scoring import score_rollout

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
INFLUENCER_FIRST, REACTOR_FIRST = 0, 1  # `passed_first` / `reference_first` values (metrics.counterfactual)
# shipped: 1.3-2.6 m on these cases, but 6.9 m for the plan-aware reactor in the stop-short crossing (it goes
# first, as the oracle does, but sets off later); random weights: 13.5 m and more
MAX_MEAN_DISTANCE_TO_ORACLE_M = 8.0
STOP_SHORT = StopAndWait(at_m=20.0, wait_s=3.0)

CASES = [("unprotected_left", Compose(()), INFLUENCER_FIRST), ("unprotected_left", STOP_SHORT, REACTOR_FIRST),
         ("four_way_crossing", Compose(()), INFLUENCER_FIRST), ("four_way_crossing", STOP_SHORT, REACTOR_FIRST)]


@pytest.fixture(scope="module")
def predictor() -> M2IPredictor:
    return M2IPredictor.from_checkpoints()


@pytest.mark.parametrize("reactor", list(Reactor), ids=[r.value for r in Reactor])
@pytest.mark.parametrize("spec, perturbation, oracle_first", CASES,
                         ids=[f"{spec}-{'own-plan' if p == Compose(()) else 'stop-short'}" for spec, p, _ in CASES])
def test_shipped_m2i_reactor_passes_in_the_oracles_order(predictor: M2IPredictor, spec: str,
                                                         perturbation: Perturbation, oracle_first: int,
                                                         reactor: Reactor) -> None:
    base = load_spec(SCENARIOS / f"{spec}.toml")
    scene = base.with_plan(perturbation.apply(base.influencer_plan))
    oracle = rollout(scene, make_policies(scene, PolicyKind.ORACLE))
    learned = rollout(scene, make_policies(scene, PolicyKind.M2I, predictor=predictor,
                                           learned=LearnedPolicyConfig(reactor=reactor)))
    area = scene_drivable_area(scene)
    assert not score_rollout(scene, oracle, None, area).reactor_collided
    score = score_rollout(scene, learned, oracle, area)
    assert score.fidelity is not None
    assert score.fidelity.reference_first == oracle_first, "the case no longer tests the order it was chosen for"
    assert not score.reactor_collided
    assert score.compliance.passed_first == oracle_first, (score.compliance.passed_first, oracle_first)
    assert score.fidelity.order_agrees
    assert score.fidelity.ade_m < MAX_MEAN_DISTANCE_TO_ORACLE_M, score.fidelity.ade_m
