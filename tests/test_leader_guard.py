"""clear_of_leaders: with CLEAR_OF_PLANS and a route, a learned reactor's plan must also stay behind the
agents ahead on its route (taken at constant speed along it), not only clear of the influencer's plan.

Hand-made: the reactor (agent 0) drives along +x at 10 m/s through the origin on a straight route; agent
1 is the influencer, parked far off the route; agent 2 is the one that may be ahead. The predicted mode
goes on at 10 m/s.
"""

from __future__ import annotations

import numpy as np
import pytest

from m2i_sim.policies.learned import LearnedPolicyConfig, M2IReactorPolicy
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.types import Observation, SceneContext
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.predict.types import AgentPrediction
from m2i_sim.scenario.synthetic.layouts import Maneuver, RouteSpec
from m2i_sim.scenario.synthetic.routes import route_through
from m2i_sim.scenario.types import AgentType, RoadMap, Tracks

DT_S = 0.1
SPEED_MPS = 10.0
LENGTH_M = 4.5


@pytest.fixture(scope="module")
def predictor() -> M2IPredictor:
    return M2IPredictor.from_checkpoints()


def _policy(predictor, clear_of_leaders: bool = True) -> M2IReactorPolicy:
    points = np.stack([np.linspace(-50.0, 250.0, 301), np.zeros(301)], axis=1)
    route = route_through(RouteSpec(name="straight", lanes=(("a", "b", 0),), maneuver=Maneuver.STRAIGHT,
                                    origin="test"), points)
    road = RoadMap.from_polylines([], [])  # an empty map
    context = SceneContext(road=road, length_m=np.full(3, LENGTH_M, np.float32), width_m=np.full(3, 2.0, np.float32),
                           agent_type=np.full(3, int(AgentType.VEHICLE), np.int8), routes=(route, None, None),
                           dt_s=DT_S, current_index=10)
    policy = M2IReactorPolicy(predictor, LearnedPolicyConfig(clear_of_leaders=clear_of_leaders))
    policy.reset(context, 0)
    return policy


def _observation(other_xy_m: tuple[float, float], other_heading_rad: float, other_speed_mps: float) -> Observation:
    """The reactor at the origin after a second at 10 m/s; agent 2 now at `other_xy_m`, moving at its speed."""
    history_s = DT_S * np.arange(-10, 1)  # (11,)
    ox, oy = other_xy_m
    c, s = np.cos(other_heading_rad), np.sin(other_heading_rad)
    x = np.stack([SPEED_MPS * history_s, 0 * history_s + 500.0, ox + other_speed_mps * c * history_s])  # (3, 11)
    y = np.stack([0 * history_s, 0 * history_s + 500.0, oy + other_speed_mps * s * history_s])
    heading = np.stack([0 * history_s, 0 * history_s, 0 * history_s + other_heading_rad])
    vx = np.stack([0 * history_s + SPEED_MPS, 0 * history_s, 0 * history_s + other_speed_mps * c])
    vy = np.stack([0 * history_s, 0 * history_s, 0 * history_s + other_speed_mps * s])
    tracks = Tracks(x_m=x, y_m=y, heading_rad=heading, vx_mps=vx, vy_mps=vy, valid=np.ones_like(x, bool),
                    length_m=np.full(3, LENGTH_M), width_m=np.full(3, 2.0),
                    agent_type=np.full(3, int(AgentType.VEHICLE), np.int8), track_id=np.arange(3))
    parked = Plan.constant_velocity(0.0, 500.0, 500.0, 0.0, 0.0, 8.0, DT_S)
    return Observation(step=10, t_s=0.0, tracks=tracks, plans={1: parked}, influencer=1)


def _going_on() -> AgentPrediction:
    t = DT_S * np.arange(1, 81)
    return AgentPrediction(agent=0, trajectories=np.stack([SPEED_MPS * t, 0 * t], -1)[None], log_probs=np.zeros(1))


def test_a_standing_car_ahead_makes_the_reactor_stop_behind_it(predictor):
    out = _policy(predictor).finish(_observation((40.0, 0.3), 0.0, 0.0), _going_on(), {})
    assert out.debug["fallback"] == "stop"
    front_m = out.plan.x_m.max() + LENGTH_M / 2
    assert front_m <= 40.0 - LENGTH_M / 2 - 1.0 + 0.2  # it stops at the margin behind the car's rear
    # without the guard it drives through it
    out = _policy(predictor, clear_of_leaders=False).finish(_observation((40.0, 0.3), 0.0, 0.0), _going_on(), {})
    assert out.debug["fallback"] is None and out.plan.x_m.max() > 60.0


def test_a_car_ahead_at_the_same_speed_leaves_the_mode_alone(predictor):
    out = _policy(predictor).finish(_observation((20.0, 0.0), 0.0, SPEED_MPS), _going_on(), {})
    assert out.debug["fallback"] is None and out.plan.x_m.max() > 75.0


@pytest.mark.parametrize("where, heading_rad, speed_mps", [
    ((40.0, 3.0), 0.0, 0.0),  # parked beside the route, 3 m off its centre line
    ((40.0, 0.0), np.pi / 2, 10.0),  # crossing it (the influencer's plan would cover a crossing car)
    ((-20.0, 0.0), 0.0, 0.0),  # behind the reactor
    ((2.0, 0.0), 0.0, 0.0),  # already overlapping it now (no gap to keep)
])
def test_agents_not_ahead_on_the_route_are_not_leaders(predictor, where, heading_rad, speed_mps):
    out = _policy(predictor).finish(_observation(where, heading_rad, speed_mps), _going_on(), {})
    assert out.debug["fallback"] is None and out.plan.x_m.max() > 75.0
