"""CLEAR_OF_PLANS: which of the model's modes (or which fallback) a learned reactor drives.

The scenes here are hand-made on an empty map: the reactor (agent 0) drives along +x from the
origin at 10 m/s; the influencer's plan is a straight line at constant speed. The predicted modes
are constant-speed lines along +x, so where each one is at each time is known exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from m2i_sim.errors import SpecError
from m2i_sim.policies.learned import (FALLBACK_DECEL_MPS2, HARD_BRAKE_MPS2, LearnedPolicyConfig, M2IReactorPolicy,
                                      ModeChoice)
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.types import Observation, SceneContext
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.predict.types import AgentPrediction
from m2i_sim.scenario.types import AgentType, RoadMap, Tracks

DT_S = 0.1
SPEED_MPS = 10.0
FUTURE_STEPS = 80


@pytest.fixture(scope="module")
def predictor() -> M2IPredictor:
    return M2IPredictor.from_checkpoints()


def _policy(predictor: M2IPredictor, mode: ModeChoice = ModeChoice.CLEAR_OF_PLANS, dt_s: float = DT_S
            ) -> M2IReactorPolicy:
    road = RoadMap(points_m=np.zeros((0, 2)), polyline_start=np.zeros(1, np.int64),
                   polyline_type=np.zeros(0, np.int64), polyline_id=np.zeros(0, np.int64))
    context = SceneContext(road=road, length_m=np.array([4.5, 4.5], np.float32), width_m=np.array([2.0, 2.0], np.float32),
                           agent_type=np.full(2, int(AgentType.VEHICLE), np.int8), routes=(None, None),
                           dt_s=dt_s, current_index=10)
    policy = M2IReactorPolicy(predictor, LearnedPolicyConfig(mode=mode, follow_route=False))
    policy.reset(context, 0)
    return policy


def _observation(influencer_plan: Plan) -> Observation:
    history_s = DT_S * np.arange(-10, 1)  # (11,)
    x = np.stack([SPEED_MPS * history_s, influencer_plan.x_m[0] + 0 * history_s])  # (2, 11)
    y = np.stack([0 * history_s, influencer_plan.y_m[0] + 0 * history_s])
    zeros = np.zeros_like(x)
    tracks = Tracks(x_m=x, y_m=y, heading_rad=zeros, vx_mps=zeros + SPEED_MPS, vy_mps=zeros, valid=np.ones_like(x, bool),
                    length_m=np.array([4.5, 4.5]), width_m=np.array([2.0, 2.0]),
                    agent_type=np.full(2, int(AgentType.VEHICLE), np.int8), track_id=np.arange(2))
    return Observation(step=10, t_s=0.0, tracks=tracks, plans={1: influencer_plan}, influencer=1)


def _modes(*speeds_mps: float) -> AgentPrediction:
    """Modes at constant speeds along +x, most likely first."""
    t = DT_S * np.arange(1, FUTURE_STEPS + 1)  # (80,)
    trajectories = np.stack([np.stack([v * t, 0 * t], -1) for v in speeds_mps])  # (N, 80, 2)
    scores = -np.arange(len(speeds_mps), dtype=float)
    return AgentPrediction(agent=0, trajectories=trajectories, log_probs=scores - np.log(np.exp(scores).sum()))


def _crossing(at_x_m: float, at_s: float) -> Plan:
    """A car crossing the reactor's lane (along +y at 10 m/s) at x = at_x_m, at time at_s."""
    return Plan.constant_velocity(0.0, at_x_m, -SPEED_MPS * at_s, np.pi / 2, SPEED_MPS, 8.0, DT_S)


def _behind(gap_m: float, speed_mps: float) -> Plan:
    """A car in the reactor's lane, gap_m behind it, at speed_mps."""
    return Plan.constant_velocity(0.0, -gap_m, 0.0, 0.0, speed_mps, 8.0, DT_S)


def test_the_most_likely_mode_clear_of_the_plan_is_chosen(predictor):
    policy = _policy(predictor)
    # the crossing car is at x = 30 m at t = 3 s: at 10 m/s the reactor is there too; at 5 m/s it is not
    out = policy.finish(_observation(_crossing(30.0, 3.0)), _modes(10.0, 5.0, 2.0), {})
    assert out.debug["chosen"] == 1 and out.debug["fallback"] is None
    assert out.plan.state_at(3.0)[0] == pytest.approx(15.0, abs=0.2)
    # the most likely mode when it is clear
    out = policy.finish(_observation(_crossing(30.0, 6.0)), _modes(10.0, 5.0), {})
    assert out.debug["chosen"] == 0


def test_most_likely_ignores_the_plan(predictor):
    out = _policy(predictor, ModeChoice.MOST_LIKELY).finish(_observation(_crossing(30.0, 3.0)), _modes(10.0, 5.0), {})
    assert out.debug["chosen"] == 0 and out.debug["fallback"] is None


def test_when_every_mode_crosses_the_plan_the_reactor_brakes_to_a_stop(predictor):
    policy = _policy(predictor)
    # every mode reaches x = 30 m about when the crossing car does; braking stops the reactor 12.5 m on
    out = policy.finish(_observation(_crossing(30.0, 3.0)), _modes(10.0, 10.5, 9.5), {})
    assert out.debug["fallback"] == "stop"
    stop_m = SPEED_MPS**2 / (2 * FALLBACK_DECEL_MPS2)
    assert out.plan.x_m[-1] == pytest.approx(stop_m, abs=0.2)
    assert out.plan.speed_mps[-1] == 0.0
    assert np.all(np.diff(out.plan.speed_mps) <= 1e-9)


def test_when_a_gentle_stop_is_too_long_the_reactor_brakes_hard(predictor):
    policy = _policy(predictor)
    # the crossing car covers x = 11..13 m at t = 3 s: a 4 m/s^2 stop ends at 12.5 m, a 7 m/s^2 one at 7.1 m
    out = policy.finish(_observation(_crossing(12.0, 3.0)), _modes(4.0, 4.1, 3.9), {})
    assert out.debug["fallback"] == "hard_stop"
    assert out.plan.x_m[-1] == pytest.approx(SPEED_MPS**2 / (2 * HARD_BRAKE_MPS2), abs=0.2)


def test_when_stopping_would_be_run_into_the_reactor_holds_its_speed(predictor):
    policy = _policy(predictor)
    # a car 15 m behind at 10 m/s: every slowing mode, and stopping, is run into; holding 10 m/s is not
    out = policy.finish(_observation(_behind(15.0, SPEED_MPS)), _modes(4.0, 3.0), {})
    assert out.debug["fallback"] == "hold_speed"
    assert out.plan.speed_mps == pytest.approx(np.full(FUTURE_STEPS + 1, SPEED_MPS))


def test_with_no_clear_candidate_the_latest_contact_wins(predictor):
    policy = _policy(predictor)
    # a car 8 m behind at 20 m/s catches every candidate; the fastest mode (9 m/s) is caught last
    out = policy.finish(_observation(_behind(8.0, 20.0)), _modes(3.0, 9.0, 6.0), {})
    assert out.debug["chosen"] == 1
    assert out.debug["fallback"] is None


def test_the_plan_steps_at_the_scenes_dt(predictor):
    # the modes are 80 positions, one per scene step: the plan times come from the scene's dt_s alone
    out = _policy(predictor, ModeChoice.MOST_LIKELY, dt_s=0.2).finish(_observation(_crossing(30.0, 6.0)),
                                                                     _modes(10.0), {})
    assert np.diff(out.plan.t_s) == pytest.approx(np.full(FUTURE_STEPS, 0.2))


def test_a_policy_not_reset_says_so(predictor):
    policy = M2IReactorPolicy(predictor, LearnedPolicyConfig(follow_route=False))
    with pytest.raises(SpecError, match="reset"):
        policy.act(_observation(_crossing(30.0, 6.0)))
