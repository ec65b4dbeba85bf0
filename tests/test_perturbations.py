"""Plan perturbations: each does what its name says, composes, round-trips, and refuses the infeasible."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from m2i_sim.errors import SpecError
from m2i_sim.policies.perturbations import (AlternateRoute, Compose, GapAcceptance, HardBrake, InfeasiblePlanError,
                                            LateralOffset, SpeedScale, StopAndWait, TimeShift,
                                            perturbation_from_dict)
from m2i_sim.policies.plan import Plan
from m2i_sim.sim.spec import load_spec, perturbation_context, scene_from_spec

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def straight_plan(speed_mps: float = 10.0, duration_s: float = 16.0) -> Plan:
    t = np.arange(0.0, duration_s + 1e-9, 0.1)
    return Plan(t, speed_mps * t, np.zeros_like(t), np.zeros_like(t), np.full(t.shape, speed_mps))


def time_to_reach(plan: Plan, x_m: float) -> float:
    return float(np.interp(x_m, plan.x_m, plan.t_s))


@pytest.mark.parametrize("delay_s", [-1.0, 0.5, 2.0])
def test_time_shift_moves_arrival_by_the_delay(delay_s):
    plan = straight_plan()
    shifted = TimeShift(delay_s).apply(plan)
    # Past the transition (max(3, 2.5 |d|) s), every point is reached delay_s later.
    x = 100.0
    assert time_to_reach(shifted, x) == pytest.approx(time_to_reach(plan, x) + delay_s, abs=0.05)
    assert shifted.speed_mps.min() >= 0.0


def test_speed_scale_scales_the_cruise_speed():
    scaled = SpeedScale(0.6).apply(straight_plan())
    assert scaled.speed_mps[-20:] == pytest.approx(6.0, abs=0.05)
    assert scaled.speed_mps[0] == pytest.approx(10.0, abs=0.5)  # ramped, not a jump


def test_stop_and_wait_stops_at_the_arc_length_for_the_wait():
    plan = StopAndWait(at_m=30.0, wait_s=2.0).apply(straight_plan())
    stopped = plan.speed_mps < 0.05
    assert stopped.any()
    assert plan.x_m[stopped].min() == pytest.approx(30.0, abs=0.2)
    assert stopped.sum() * 0.1 == pytest.approx(2.0, abs=0.25)
    assert plan.speed_mps[-1] == pytest.approx(10.0, abs=0.1)  # and goes on


def test_hard_brake_reaches_its_speed_at_its_rate():
    plan = HardBrake(at_s=2.0, decel_mps2=5.0, to_speed_mps=2.0, hold_s=1.0).apply(straight_plan())
    assert plan.speed_mps[plan.t_s < 1.9] == pytest.approx(10.0, abs=1e-6)
    reached = plan.t_s[np.argmax(plan.speed_mps <= 2.05)]
    assert reached == pytest.approx(2.0 + 8.0 / 5.0, abs=0.15)


def test_lateral_offset_moves_the_path_sideways():
    plan = LateralOffset(offset_m=1.5).apply(straight_plan())
    assert plan.y_m[-1] == pytest.approx(1.5, abs=1e-6)  # left of an eastbound path is +y
    assert plan.y_m[0] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("perturbation, why", [
    (StopAndWait(at_m=3.0, wait_s=1.0), "stopping"),
    (HardBrake(at_s=1.0, decel_mps2=12.0), "limit"),
    (TimeShift(delay_s=3.0, transition_s=2.0), "transition"),
    (LateralOffset(offset_m=4.0, ramp_s=0.3), "sideways"),
])
def test_infeasible_perturbations_say_why(perturbation, why):
    with pytest.raises(InfeasiblePlanError, match=why):
        perturbation.apply(straight_plan())


def test_compose_and_serialise_round_trip():
    combo = Compose((TimeShift(1.0), SpeedScale(0.8), AlternateRoute("arm2-left")))
    again = perturbation_from_dict(combo.as_dict())
    assert again == combo and again.name == "delay(delay_s=1,transition_s=0)+speed(factor=0.8,ramp_s=2)+route(arm2-left)"
    plan = straight_plan()
    assert np.allclose(Compose((TimeShift(1.0), SpeedScale(0.8))).apply(plan).x_m,
                       SpeedScale(0.8).apply(TimeShift(1.0).apply(plan)).x_m)


@pytest.mark.parametrize("data, field", [
    ({"kind": "warp"}, "kind"),
    ({"kind": "delay", "delay": 1.0}, "delay"),
    ({"kind": "speed", "factor": "fast"}, "factor"),
    ([1, 2], "kind"),
])
def test_bad_perturbation_dicts_name_the_field(data, field):
    with pytest.raises(SpecError, match=field):
        perturbation_from_dict(data)


def test_road_aware_perturbations_use_the_scene():
    scene = load_spec(SCENARIOS / "unprotected_left.toml")
    context = perturbation_context(scene)
    slow = SpeedScale(0.5).apply(scene.influencer_plan)
    turned = AlternateRoute("arm2-right").apply(slow, context)
    route = context.routes["arm2-right"]
    _, lateral = route.project(turned.xy_m[::10])
    assert lateral.max() < 0.8  # on the other route
    with pytest.raises(InfeasiblePlanError, match="sideways"):  # too fast for the right turn
        AlternateRoute("arm2-right").apply(scene.influencer_plan, context)
    with pytest.raises(SpecError, match="unknown route"):
        AlternateRoute("nowhere").apply(scene.influencer_plan, context)
    with pytest.raises(SpecError, match="oracle"):
        GapAcceptance(0.5).apply(scene.influencer_plan)


def _arc_length_at(plan: Plan, t_s: float) -> float:
    """How far along its path the plan is at `t_s`, metres."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(plan.x_m), np.diff(plan.y_m)))])
    return float(np.interp(t_s, plan.t_s, s))


def _four_way(swap_roles: bool):
    """The four-way crossing: the crosser (influencer) takes its gap ahead of the through car; with the
    roles swapped the through car is the influencer and yields to the crosser."""
    data = tomllib.loads((SCENARIOS / "four_way_crossing.toml").read_text(encoding="utf-8"))
    if swap_roles:
        crosser, through = data["agents"][0], data["agents"][1]
        crosser["role"], through["role"] = "reactor", "influencer"
        crosser["policy"] = through.pop("policy")
    return scene_from_spec(data, "four_way_crossing.toml")


def test_gap_acceptance_re_drives_the_influencer_more_timid_or_bolder():
    goes = _four_way(swap_roles=False)
    context = perturbation_context(goes)
    # Factor 1 is the oracle's own driver: the scene's oracle plan itself.
    same = GapAcceptance(1.0).apply(goes.influencer_plan, context)
    np.testing.assert_array_equal(np.stack([same.x_m, same.y_m]), np.stack([goes.influencer_plan.x_m,
                                                                              goes.influencer_plan.y_m]))
    # Twice the critical gap: the crosser no longer takes the gap ahead of the through car and waits.
    timid = GapAcceptance(2.0).apply(goes.influencer_plan, context)
    times = np.arange(0.0, 8.01, 0.5)
    behind = [_arc_length_at(goes.influencer_plan, t) - _arc_length_at(timid, t) for t in times]
    assert min(behind) >= -1e-6 and behind[times.tolist().index(4.0)] > 5.0
    # A fifth of the critical gap: the through car, yielding at factor 1, goes sooner.
    yields = _four_way(swap_roles=True)
    context = perturbation_context(yields)
    bold = GapAcceptance(0.2).apply(yields.influencer_plan, context)
    ahead = [_arc_length_at(bold, t) - _arc_length_at(yields.influencer_plan, t) for t in times]
    assert min(ahead) >= -1e-6 and ahead[times.tolist().index(6.0)] > 2.0
