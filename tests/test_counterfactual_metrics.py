"""Hand-computed checks of the counterfactual-fidelity metrics (m2i_sim.metrics.counterfactual)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance import Boxes, PetResult, post_encroachment
from m2i_sim.metrics.counterfactual import (
    CounterfactualComparison,
    counterfactual_comparison,
    order_agreement,
    pet_difference_s,
    trajectory_distance,
)

NAN, INF = math.nan, math.inf

# The reference drives along the diagonal, the trajectory along x: errors 0, 1, 2, 3 m.
TRAJ = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
REF = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])


@pytest.mark.parametrize(("valid", "reference_valid", "ade", "fde", "steps"), [
    (None, None, 1.5, 3.0, 4),  # (0 + 1 + 2 + 3) / 4, error at the last step
    ([True, True, True, True], [True, True, True, False], 1.0, 2.0, 3),  # reference ends early: FDE at step 2
    ([False, True, True, True], None, 2.0, 3.0, 3),  # (1 + 2 + 3) / 3
    ([True, False, True, False], [True, True, True, True], 1.0, 2.0, 2),  # steps 0 and 2
])
def test_ade_fde_by_hand(valid, reference_valid, ade: float, fde: float, steps: int) -> None:
    v = None if valid is None else np.array(valid)
    rv = None if reference_valid is None else np.array(reference_valid)
    result = trajectory_distance(TRAJ, REF, v, rv)
    assert (result.ade_m, result.fde_m, result.num_steps) == pytest.approx((ade, fde, steps))


def test_distance_ignores_entries_outside_common_steps() -> None:
    valid = np.array([True, True, True, False])
    traj = TRAJ.copy()
    traj[3] = np.nan  # not compared
    ref = REF.copy()
    ref[3] = 1e9
    assert trajectory_distance(traj, ref, valid) == trajectory_distance(TRAJ, REF, valid)
    none = trajectory_distance(TRAJ, REF, np.zeros(4, bool))
    assert math.isnan(none.ade_m) and math.isnan(none.fde_m) and none.num_steps == 0
    assert none.as_dict() == {"ade_m": None, "fde_m": None, "num_steps": 0}


def test_distance_bad_input_names_the_argument() -> None:
    with pytest.raises(ScenarioError, match="^reference_xy_m"):
        trajectory_distance(TRAJ, REF[:3])
    with pytest.raises(ScenarioError, match="^xy_m"):
        trajectory_distance(TRAJ[:, 0], REF)
    with pytest.raises(ScenarioError, match="^valid"):
        trajectory_distance(TRAJ, REF, np.ones(3, bool))
    with pytest.raises(ScenarioError, match="^reference_valid"):
        trajectory_distance(TRAJ, REF, None, np.ones(4, int))
    traj = TRAJ.copy()
    traj[1] = np.nan
    with pytest.raises(ScenarioError, match=r"^xy_m: non-finite value at index \(1, 0\)"):
        trajectory_distance(traj, REF)


@pytest.mark.parametrize(("first", "reference_first", "agree"), [
    (0, 0, True), (1, 1, True), (-1, -1, True),  # same agent first; neither had a conflict
    (0, 1, False), (1, 0, False),  # the order flipped
    (-1, 0, False), (1, -1, False),  # a conflict in one rollout only
])
def test_order_agreement(first: int, reference_first: int, agree: bool) -> None:
    assert order_agreement(first, reference_first) is agree


@pytest.mark.parametrize("bad", [2, -2, True, 0.0])
def test_order_agreement_rejects_other_values(bad) -> None:
    with pytest.raises(ScenarioError, match="^first"):
        order_agreement(bad, 0)
    with pytest.raises(ScenarioError, match="^reference_first"):
        order_agreement(0, bad)


@pytest.mark.parametrize(("pet", "reference", "difference"), [
    (0.6, 0.4, 0.2),
    (-0.2, 0.3, -0.5),  # an encroachment where the oracle kept 0.3 s
    (1.0, 1.0, 0.0),
    (NAN, 0.4, NAN),  # no conflict in the learned rollout
    (0.4, NAN, NAN),
    (INF, 0.4, NAN),  # the second agent never arrived: a difference of kind, not of amount
    (INF, INF, NAN),
])
def test_pet_difference(pet: float, reference: float, difference: float) -> None:
    result = pet_difference_s(pet, reference)
    if math.isnan(difference):
        assert math.isnan(result)
    else:
        assert result == pytest.approx(difference)


def pet_result(first: int, pet_s: float) -> PetResult:
    return PetResult(first=first, pet_s=pet_s, entry_a_s=1.0, exit_a_s=1.4, entry_b_s=NAN, exit_b_s=NAN,
                     conflict_area_m2=4.0)


def test_comparison_combines_the_parts() -> None:
    valid = np.ones(4, bool)
    result = counterfactual_comparison(TRAJ, valid, REF, valid, pet_result(0, 0.6), pet_result(0, 1.0))
    assert isinstance(result, CounterfactualComparison)
    assert (result.ade_m, result.fde_m, result.num_common_steps) == pytest.approx((1.5, 3.0, 4))
    assert result.order_agrees and (result.first, result.reference_first) == (0, 0)
    assert result.pet_difference_s == pytest.approx(-0.4)
    flipped = counterfactual_comparison(TRAJ, valid, REF, valid, pet_result(1, 0.2), pet_result(0, INF))
    assert not flipped.order_agrees and math.isnan(flipped.pet_difference_s)
    as_dict = flipped.as_dict()
    assert as_dict["reference_pet_s"] is None and as_dict["pet_difference_s"] is None
    assert as_dict["order_agrees"] is False and as_dict["first"] == 1
    json.dumps(as_dict, allow_nan=False)
    with pytest.raises(ScenarioError, match="^reference_pet"):
        counterfactual_comparison(TRAJ, valid, REF, valid, pet_result(0, 0.6), {"first": 0})


def test_comparison_of_two_crossing_rollouts() -> None:
    """Learned reactor passes 0.6 s behind the influencer, the oracle one waits 1.0 s longer."""
    k = np.arange(51)
    influencer = np.stack([-20.0 + k, 0.0 * k], -1)  # east at 10 m/s: in the crossing at 1.8 .. 2.2 s
    learned = np.stack([0.0 * k, -30.0 + k], -1)  # north: in at 2.8 s
    oracle = np.stack([0.0 * k, -40.0 + k], -1)  # 10 m further back: in at 3.8 s
    east, north, ok = np.zeros(51), np.full(51, np.pi / 2), np.ones(51, bool)
    pets = [post_encroachment(Boxes(influencer, east, 4.0, 2.0), ok, Boxes(reactor, north, 4.0, 2.0), ok, 0.1)
            for reactor in (learned, oracle)]
    result = counterfactual_comparison(learned, ok, oracle, ok, pets[0], pets[1])
    assert result.ade_m == pytest.approx(10.0) and result.fde_m == pytest.approx(10.0)
    assert result.order_agrees and result.first == 0
    assert (result.pet_s, result.reference_pet_s) == pytest.approx((0.6, 1.6))
    assert result.pet_difference_s == pytest.approx(-1.0)
