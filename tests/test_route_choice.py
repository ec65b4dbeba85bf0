"""RouteChoice: a learned reactor with candidate routes drives the one its chosen mode follows (BY_MODES),
or always its given route (GIVEN, the default).

Hand-made: the reactor (agent 0) drives along +x at 10 m/s through the origin; its given route runs
straight on along y = 0, the other candidate shares it to x = 40 m and then turns left (+y) on a 20 m
radius. The predicted modes are placed on one route or the other.
"""

from __future__ import annotations

import numpy as np
import pytest

from m2i_sim.errors import SpecError
from m2i_sim.policies.learned import LearnedPolicyConfig, M2IReactorPolicy, ModeChoice, RouteChoice
from m2i_sim.policies.types import Observation, SceneContext
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.predict.types import AgentPrediction
from m2i_sim.scenario.synthetic.layouts import Maneuver, RouteSpec
from m2i_sim.scenario.synthetic.routes import Route, route_through
from m2i_sim.scenario.types import AgentType, RoadMap, Tracks

DT_S = 0.1
SPEED_MPS = 10.0
FORK_X_M = 40.0


def _route(name: str, points: np.ndarray, maneuver: Maneuver) -> Route:
    return route_through(RouteSpec(name=name, lanes=((name, "end", 0),), maneuver=maneuver, origin="test"), points)


@pytest.fixture(scope="module")
def routes() -> tuple[Route, Route]:
    straight = np.stack([np.linspace(-50.0, 250.0, 301), np.zeros(301)], axis=1)
    phase = np.linspace(-np.pi / 2, 0.0, 40)
    arc = np.stack([FORK_X_M + 20.0 * np.cos(phase), 20.0 + 20.0 * np.sin(phase)], axis=1)  # (40, 40) up to (60, 20)
    left = np.concatenate([straight[straight[:, 0] < FORK_X_M], arc[1:],
                           np.stack([np.full(200, 60.0), np.linspace(21.0, 220.0, 200)], axis=1)])
    return _route("straight", straight, Maneuver.STRAIGHT), _route("left", left, Maneuver.LEFT)


@pytest.fixture(scope="module")
def predictor() -> M2IPredictor:
    return M2IPredictor.from_checkpoints()


def _policy(predictor, routes, choice: RouteChoice) -> M2IReactorPolicy:
    road = RoadMap.from_polylines([], [])  # an empty map
    sizes = np.array([4.5, 4.5], np.float32), np.array([2.0, 2.0], np.float32)
    context = SceneContext(road=road, length_m=sizes[0], width_m=sizes[1],
                           agent_type=np.full(2, int(AgentType.VEHICLE), np.int8), routes=(routes[0], None),
                           dt_s=DT_S, current_index=10, route_candidates={0: routes})
    policy = M2IReactorPolicy(predictor, LearnedPolicyConfig(mode=ModeChoice.MOST_LIKELY, route_choice=choice))
    policy.reset(context, 0)
    return policy


def _observation(x_now_m: float) -> Observation:
    """The reactor at (x_now_m, 0) after a second at 10 m/s along +x; the other agent parked far away."""
    history_s = DT_S * np.arange(-10, 1)  # (11,)
    x = np.stack([x_now_m + SPEED_MPS * history_s, 0 * history_s - 500.0])  # (2, 11)
    y = np.zeros_like(x)
    zeros = np.zeros_like(x)
    tracks = Tracks(x_m=x, y_m=y, heading_rad=zeros, vx_mps=zeros + np.array([[SPEED_MPS], [0.0]]), vy_mps=zeros,
                    valid=np.ones_like(x, bool), length_m=np.array([4.5, 4.5]), width_m=np.array([2.0, 2.0]),
                    agent_type=np.full(2, int(AgentType.VEHICLE), np.int8), track_id=np.arange(2))
    return Observation(step=10, t_s=0.0, tracks=tracks, plans={}, influencer=None)


def _mode_on(route: Route, x_now_m: float) -> AgentPrediction:
    """One mode: 10 m/s along `route` from x_now_m."""
    s0 = float(route.project(np.array([x_now_m, 0.0]))[0])
    x, y, _ = route.pose_at(s0 + SPEED_MPS * DT_S * np.arange(1, 81))
    return AgentPrediction(agent=0, trajectories=np.stack([x, y], -1)[None], log_probs=np.zeros(1))


def test_by_modes_drives_the_route_the_mode_follows(predictor, routes):
    straight, left = routes
    policy = _policy(predictor, routes, RouteChoice.BY_MODES)
    out = policy.finish(_observation(0.0), _mode_on(left, 0.0), {})
    assert out.debug["route"] == "left" and policy.route is left
    end = out.plan.xy_m[-1]
    assert left.project(end)[1] < 0.1 and end[1] > 20.0  # the plan turns with it
    # it stays on the left route while the modes agree, and comes back before the fork if they change
    assert policy.finish(_observation(1.0), _mode_on(left, 1.0), {}).debug["route"] == "left"
    out = policy.finish(_observation(2.0), _mode_on(straight, 2.0), {})
    assert out.debug["route"] == "straight" and abs(out.plan.xy_m[-1, 1]) < 0.1


def test_past_the_fork_a_mode_cannot_switch_routes(predictor, routes):
    straight, left = routes
    policy = _policy(predictor, routes, RouteChoice.BY_MODES)
    out = policy.finish(_observation(60.0), _mode_on(left, 0.0), {})  # on the straight route, 20 m past the fork
    assert out.debug["route"] == "straight" and abs(out.plan.xy_m[-1, 1]) < 0.1


def test_given_keeps_the_given_route(predictor, routes):
    straight, left = routes
    policy = _policy(predictor, routes, RouteChoice.GIVEN)
    out = policy.finish(_observation(0.0), _mode_on(left, 0.0), {})
    assert "route" not in out.debug and policy.route is straight and abs(out.plan.xy_m[-1, 1]) < 0.1
    assert LearnedPolicyConfig().route_choice is RouteChoice.GIVEN  # the default


def test_a_wrong_route_choice_is_a_spec_error():
    with pytest.raises(SpecError, match="route_choice: expected a RouteChoice"):
        LearnedPolicyConfig(route_choice="by_modes")  # type: ignore[arg-type]


def test_the_cli_flags_reach_the_learned_config():
    from m2i_sim.cli import _learned_config, build_parser

    for command in (["rollout", "spec.toml"], ["suite", "--json", "out.json"], ["sweep", "spec.toml", "--grid",
                                                                              "delay=0,1", "--out", "o"]):
        default = _learned_config(build_parser().parse_args(command))
        assert default.route_choice is RouteChoice.GIVEN and default.clear_of_leaders
        changed = _learned_config(build_parser().parse_args(command + ["--route-choice", "by_modes",
                                                                       "--no-leader-guard"]))
        assert changed.route_choice is RouteChoice.BY_MODES and not changed.clear_of_leaders
