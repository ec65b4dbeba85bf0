"""Closed-loop rollouts: the oracle reproduces the generator's counterfactual, learned policies are
deterministic and batch exactly, the influence DAG orders replanning, collisions are scored."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from m2i_sim.errors import ScenarioError
from m2i_sim.policies.learned import LearnedPolicyConfig, M2IReactorPolicy, ModeChoice, Reactor
from m2i_sim.policies.perturbations import StopAndWait
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.route_tracking import RouteProgress
from m2i_sim.policies.scripted import ConstantVelocityPolicy
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.scenario.relation_labels import graph_from_edges
from m2i_sim.scenario.types import CURRENT_INDEX, STATE_FIELDS, RelationLabel
from m2i_sim.sim.rollout import LoopView, closed_loop, rollout, rollout_batched
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec, oracle_simulation, scene_from_spec
from m2i_sim.sim.types import EventKind, RelationSource, RolloutConfig, Tracking
from m2i_sim.studies.scoring import score_rollout

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


@pytest.fixture(scope="module")
def predictor() -> M2IPredictor:
    return M2IPredictor.from_checkpoints()


@pytest.fixture(scope="module")
def left_turn():
    return load_spec(SCENARIOS / "unprotected_left.toml")


def _project(route, x, y):
    """Arc lengths of points along a route (segment projection, near the previous point)."""
    progress = RouteProgress(route, float(route.project(np.array([x[0], y[0]]))[0]))
    return np.array([progress.update(float(a), float(b))[0] for a, b in zip(x, y)])


def _forced_truth(scene):
    """The generator's route-space oracle with the influencer forced onto its plan."""
    synthetic = scene.context.synthetic
    tables, setup = synthetic.tables, synthetic.setup
    route = tables.routes[setup.route_index[scene.influencer]]
    horizon = scene.horizon_steps
    history_s = np.stack([_project(tables.routes[r], scene.history.x_m[a], scene.history.y_m[a])
                          for a, r in enumerate(setup.route_index)], axis=1)  # (11, A)
    from m2i_sim.scenario.synthetic.generator import Simulation
    history = Simulation(history_s, np.hypot(scene.history.vx_mps, scene.history.vy_mps).T)
    t = np.arange(horizon + 1) * scene.dt_s
    plan_xy, _ = scene.influencer_plan.positions_at(t)
    forced = np.concatenate([history_s[:-1, scene.influencer], _project(route, plan_xy[:, 0], plan_xy[:, 1])])
    sim = oracle_simulation(setup, tables, history, horizon, {scene.influencer: forced})
    xy = np.stack([np.stack(tables.routes[r].pose_at(sim.s_m[:, a])[:2], -1)
                   for a, r in enumerate(setup.route_index)])
    return xy  # (A, T, 2)


@pytest.mark.parametrize("name, stop_m", [("unprotected_left", 30.0), ("four_way_crossing", 30.0),
                                          ("onramp_merge", 70.0), ("arterial/side_street_left", 30.0)])
def test_perfect_tracking_oracle_is_the_generators_counterfactual(name, stop_m):
    scene = load_spec(SCENARIOS / f"{name}.toml")
    scene = scene.with_plan(StopAndWait(at_m=stop_m, wait_s=2.0).apply(scene.influencer_plan))
    result = rollout(scene, make_policies(scene, PolicyKind.ORACLE), RolloutConfig(tracking=Tracking.PERFECT))
    truth = _forced_truth(scene)
    gap = np.linalg.norm(result.tracks.xy_m[scene.reactor] - truth[scene.reactor], axis=-1)
    assert gap.max() < 0.3, gap.max()


def test_controller_tracks_the_oracle_closely(left_turn):
    result = rollout(left_turn, make_policies(left_turn, PolicyKind.ORACLE))
    errors = result.tracking_error_m[left_turn.reactor, CURRENT_INDEX + 1:]
    assert np.isfinite(errors).all()
    assert np.mean(errors) < 0.5 and np.max(errors) < 1.5


def test_the_influencer_follows_its_plan_exactly(left_turn):
    result = rollout(left_turn, make_policies(left_turn, PolicyKind.CV))
    t = result.t_s[CURRENT_INDEX:]
    planned, _ = left_turn.influencer_plan.positions_at(t)
    assert np.allclose(result.tracks.xy_m[left_turn.influencer, CURRENT_INDEX:], planned, atol=1e-9)


def test_the_oracle_reactor_responds_to_the_plan(left_turn):
    free = rollout(left_turn, make_policies(left_turn, PolicyKind.ORACLE))
    stopping = left_turn.with_plan(StopAndWait(at_m=20.0, wait_s=6.0).apply(left_turn.influencer_plan))
    waited = rollout(stopping, make_policies(stopping, PolicyKind.ORACLE))
    reactor = left_turn.reactor
    # With the oncoming car stopped, the left turner gets further in the same time.
    assert _travelled(waited, reactor) > _travelled(free, reactor) + 3.0


def _travelled(result, agent):
    xy = result.tracks.xy_m[agent, CURRENT_INDEX:]
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


@pytest.mark.parametrize("reactor", list(Reactor))
def test_m2i_rollouts_are_deterministic_and_batch_exactly(left_turn, predictor, reactor):
    config = RolloutConfig(horizon_steps=30)
    learned = LearnedPolicyConfig(reactor=reactor)

    def policies(scene):
        return make_policies(scene, PolicyKind.M2I, predictor=predictor, learned=learned)

    a = rollout(left_turn, policies(left_turn), config)
    b = rollout(left_turn, policies(left_turn), config)
    assert np.array_equal(a.tracks.x_m, b.tracks.x_m) and np.array_equal(a.tracks.y_m, b.tracks.y_m)
    other = left_turn.with_plan(StopAndWait(at_m=20.0, wait_s=3.0).apply(left_turn.influencer_plan))
    single = rollout(other, policies(other), config)
    batched = rollout_batched([(left_turn, policies(left_turn), config), (other, policies(other), config)])
    assert np.allclose(batched[0].tracks.xy_m, a.tracks.xy_m, atol=1e-4)
    assert np.allclose(batched[1].tracks.xy_m, single.tracks.xy_m, atol=1e-4)
    replans = [r for r in a.replans if r.agent == left_turn.reactor]
    assert [r.step for r in replans] == list(range(CURRENT_INDEX, CURRENT_INDEX + 30, 5))  # 2 Hz
    assert all(r.influencer == left_turn.influencer and "relation" in r.debug for r in replans)
    for r in replans:
        gated = r.debug["relation"] == f"Relation(influencer={left_turn.influencer}, reactor={left_turn.reactor})"
        if reactor is Reactor.PAPER:
            # The relation predictor gates the conditioning: it conditions exactly when it names the pair's
            # influencer as the influencer.
            assert (r.debug["conditioned_on"] == left_turn.influencer) == gated
        else:  # the plan-aware reactor always reads the plan; its relation is an output, not a gate
            assert r.debug["conditioned_on"] == left_turn.influencer and r.debug["relation_log_probs"].shape == (3,)


def test_without_gating_the_reactor_always_conditions(left_turn, predictor):
    learned = LearnedPolicyConfig(gate_by_relation=False, replan_hz=10.0, reactor=Reactor.PAPER)
    result = rollout(left_turn, make_policies(left_turn, PolicyKind.M2I, predictor=predictor, learned=learned),
                     RolloutConfig(horizon_steps=5))
    replans = [r for r in result.replans if r.agent == left_turn.reactor]
    assert len(replans) == 5 and all(r.debug["conditioned_on"] == left_turn.influencer for r in replans)


def test_sampled_modes_depend_on_the_seed_only(left_turn, predictor):
    config = RolloutConfig(horizon_steps=20)

    def run(seed):
        learned = LearnedPolicyConfig(mode=ModeChoice.SAMPLE, seed=seed)
        result = rollout(left_turn, make_policies(left_turn, PolicyKind.M2I, predictor=predictor, learned=learned),
                         config)
        return [r.debug["chosen"] for r in result.replans if r.agent == left_turn.reactor], result

    chosen_a, a = run(3)
    chosen_b, b = run(3)
    assert chosen_a == chosen_b and np.array_equal(a.tracks.x_m, b.tracks.x_m)
    assert any(run(seed)[0] != chosen_a for seed in range(4, 9))  # other seeds draw other modes


def test_policies_holding_models_are_never_deep_copied(predictor):
    policy = M2IReactorPolicy(predictor)
    assert copy.deepcopy(policy) is policy
    assert copy.deepcopy({"held": policy})["held"] is policy


def test_idm_is_highway_envs_idm(left_turn):
    policies = make_policies(left_turn, PolicyKind.IDM)
    result = rollout(left_turn, policies)
    assert result.policies[left_turn.reactor] == "idm"
    assert np.isnan(result.tracking_error_m[left_turn.reactor]).all()  # highway-env drives it, no plan to track
    assert _travelled(result, left_turn.reactor) > 10.0
    from highway_env.road.road import Road
    road = Road(network=left_turn.network)
    policy = policies[left_turn.reactor]
    vehicle = policy.make_vehicle(road, np.array([left_turn.history.x_m[1, -1], left_turn.history.y_m[1, -1]]),
                                  float(left_turn.history.heading_rad[1, -1]), 8.0)
    assert isinstance(vehicle, IDMVehicle)


def test_idm_creeping_off_the_lane_centre_steers_back_smoothly(left_turn):
    """At walking pace (1 m/s, 0.4 m off its lane) highway-env's steering alone zig-zags across the lane
    every step; the route IDM's (a speed floor in its divisions) steers back, smoothly after the first second."""
    from highway_env.road.road import Road

    policy = make_policies(left_turn, PolicyKind.IDM)[left_turn.reactor]
    policy.reset(left_turn.context, left_turn.reactor)
    route = left_turn.context.routes[left_turn.reactor]
    x, y, heading = (float(v[0]) for v in route.pose_at(np.array([20.0])))
    left = np.array([-np.sin(heading), np.cos(heading)])
    vehicle = policy.make_vehicle(Road(network=left_turn.network), np.array([x, y]) + 0.4 * left, heading, 1.0)
    vehicle.target_speed = 1.0
    positions = []
    for _ in range(60):
        vehicle.act()
        vehicle.step(0.1)
        positions.append(vehicle.position.copy())
    xy = np.array(positions)
    accel = np.linalg.norm(np.diff(xy, n=2, axis=0), axis=1) / 0.1**2
    assert accel.max() < 8.0 and accel[20:].max() < 0.5  # m/s^2 (the stock controller: 12.9, all along)
    assert route.project(xy[-1])[1] < 0.2  # back near the lane centre (the stock one: 0.27 m off)


def _chain_spec() -> dict:
    return {
        "name": "chain", "family": "cut_in", "horizon_s": 3.0, "seed": 1,
        "agents": [
            {"name": "lead", "route": "lane1", "s_m": 140.0, "speed_mps": 22.0, "role": "influencer"},
            {"name": "middle", "route": "lane1", "s_m": 115.0, "speed_mps": 22.0, "role": "reactor", "policy": "m2i"},
            {"name": "last", "route": "lane1", "s_m": 90.0, "speed_mps": 22.0, "policy": "m2i"},
        ],
        "relations": [{"influencer": "middle", "reactor": "last"}],
        "plan": {"kind": "profile", "times_s": [0.0, 1.0, 3.0], "speeds_mps": [22.0, 22.0, 12.0]},
    }


@pytest.mark.parametrize("reactor", list(Reactor))
def test_reactors_condition_in_topological_order(predictor, reactor):
    scene = scene_from_spec(_chain_spec())
    result = rollout(scene, make_policies(scene, predictor=predictor, learned=LearnedPolicyConfig(reactor=reactor)))
    first_step = [r for r in result.replans if r.step == CURRENT_INDEX]
    order = [r.agent for r in first_step]
    assert order.index(1) < order.index(2)  # the middle car plans before the one reacting to it
    last = [r for r in result.replans if r.agent == 2]
    assert all(r.influencer == 1 for r in last)
    assert all(r.debug["conditioned_on"] == 1 for r in last)
    if reactor is Reactor.PLAN_AWARE:  # the chain's reactors were answered by the plan-aware model
        assert all(r.debug["relation_log_probs"].shape == (3,) for r in result.replans if r.agent in (1, 2))


def test_a_collision_is_an_event_and_scored(left_turn):
    # The influencer drives straight at the reactor's start: a head-on collision.
    x0, y0 = left_turn.history.x_m[left_turn.reactor, -1], left_turn.history.y_m[left_turn.reactor, -1]
    xi, yi = left_turn.history.x_m[left_turn.influencer, -1], left_turn.history.y_m[left_turn.influencer, -1]
    t = np.arange(0.0, 16.0, 0.1)
    frac = np.minimum(t / 4.0, 1.0)
    xy = np.stack([xi + (x0 - xi) * frac, yi + (y0 - yi) * frac], -1)
    scene = left_turn.with_plan(Plan.from_positions(t, xy))
    policies = make_policies(scene, PolicyKind.CV)
    policies[left_turn.reactor].replan_every_steps = 1
    result = rollout(scene, policies)
    assert any(e.kind is EventKind.COLLISION and left_turn.reactor in e.agents for e in result.events)
    score = score_rollout(scene, result)
    assert score.reactor_collided and score.compliance.min_gap_m == 0.0


def _influencers_by_step(result) -> dict[int, dict[int, int | None]]:
    """Each replan step's {agent: its influencer} (in the order the agents replanned)."""
    steps: dict[int, dict[int, int | None]] = {}
    for r in result.replans:
        steps.setdefault(r.step, {})[r.agent] = r.influencer
    return steps


def _assert_acyclic_and_ordered(result) -> None:
    """At each replan step the agent -> influencer links have no cycle, and an influencer that replans
    at that step replans before the agents reacting to it."""
    for step, influencers in _influencers_by_step(result).items():
        order = list(influencers)
        for agent in influencers:
            seen, current = {agent}, influencers[agent]
            while current is not None and current in influencers:
                assert current not in seen, f"step {step}: a cycle through agent {current}"
                seen.add(current)
                current = influencers[current]
            if influencers[agent] in influencers:
                assert order.index(influencers[agent]) < order.index(agent), (step, order)


def test_predicted_relations_make_a_dag_each_replan(predictor):
    scene = scene_from_spec(_chain_spec())
    result = rollout(scene, make_policies(scene, predictor=predictor),
                     RolloutConfig(relations=RelationSource.PREDICTED, horizon_steps=10))
    learned = [r for r in result.replans if r.agent in (1, 2)]
    assert learned and all(r.influencer in (None, 0, 1, 2) and r.influencer != r.agent for r in learned)
    _assert_acyclic_and_ordered(result)
    # Without a predicted influencer the reactor predicts marginally.
    assert all((r.debug["conditioned_on"] is None) or (r.debug["conditioned_on"] == r.influencer) for r in learned)


def test_a_predicted_cycle_is_broken_at_its_weakest_edge(predictor, monkeypatch):
    """A relation predictor that names a cycle last -> middle (0.9), middle -> lead (0.8), lead -> last
    (0.6): the rollout drops lead -> last, so the last car is a root and replans first, the middle car
    reacts to it, and the lead (the scripted influencer) has no influencer."""
    edges = {(2, 1): 0.9, (1, 0): 0.8, (0, 2): 0.6}

    def scripted_log_probs(items, bases=None, both_orders=True):
        rows = []
        for _, (first, second) in items:
            if (first, second) in edges:
                label, p = RelationLabel.FIRST_INFLUENCES, edges[(first, second)]
            elif (second, first) in edges:
                label, p = RelationLabel.SECOND_INFLUENCES, edges[(second, first)]
            else:
                label, p = RelationLabel.NONE, 0.9
            probs = np.full(3, (1.0 - p) / 2)
            probs[int(label)] = p
            rows.append(np.log(probs))
        return np.array(rows).reshape(-1, 3)

    monkeypatch.setattr(predictor, "relation_log_probs", scripted_log_probs)
    scene = scene_from_spec(_chain_spec())
    result = rollout(scene, make_policies(scene, predictor=predictor),
                     RolloutConfig(relations=RelationSource.PREDICTED, horizon_steps=10))
    _assert_acyclic_and_ordered(result)
    by_step = _influencers_by_step(result)
    assert sorted(by_step) == [CURRENT_INDEX, CURRENT_INDEX + 5]
    for influencers in by_step.values():
        learned = {a: i for a, i in influencers.items() if a in (1, 2)}
        assert learned == {2: None, 1: 2} and list(learned) == [2, 1]
    conditioned = {r.agent: r.debug["conditioned_on"] for r in result.replans if r.agent in (1, 2)}
    assert conditioned == {1: 2, 2: None}
    changes = sorted(e.agents for e in result.events if e.kind is EventKind.INFLUENCER_CHANGE)
    assert changes == [(1,), (2,)] and all(e.step == CURRENT_INDEX for e in result.events
                                           if e.kind is EventKind.INFLUENCER_CHANGE)


def test_graph_from_edges_breaks_the_weakest_edge_of_a_cycle():
    graph = graph_from_edges([0, 1, 2], {(0, 1): 0.9, (1, 2): 0.8, (2, 0): 0.55})
    assert graph.dropped.tolist() == [[2, 0]]
    assert graph.order.tolist() == [0, 1, 2]
    with pytest.raises(ScenarioError, match="edges"):
        graph_from_edges([0, 1], {(0, 3): 1.0})


def test_the_score_counts_the_reactors_fallback_replans(predictor):
    scene = load_spec(SCENARIOS / "roundabout_entry.toml")
    paper = LearnedPolicyConfig(reactor=Reactor.PAPER)
    result = rollout(scene, make_policies(scene, PolicyKind.M2I, predictor=predictor, learned=paper))
    choices = [rp.debug["fallback"] for rp in result.replans if rp.agent == scene.reactor]
    used = sum(choice is not None for choice in choices)
    assert 0 < used < len(choices)  # at the entry every predicted mode of the paper reactor runs into the circulating car
    score = score_rollout(scene, result).as_dict()
    assert score["reactor_fallback_share"] == pytest.approx(used / len(choices))
    oracle = rollout(scene, make_policies(scene, PolicyKind.ORACLE))
    assert score_rollout(scene, oracle).as_dict()["reactor_fallback_share"] is None


class _RecordingPolicy(ConstantVelocityPolicy):
    """Constant velocity, keeping every observation it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list = []

    def act(self, observation):
        self.seen.append(observation)
        return super().act(observation)


def test_observations_are_views_of_the_loops_buffers(left_turn):
    """A replan copies no history: each observation's tracks are views of the loop's own buffers (the
    LoopView's), up to its step; the rollout's states are those buffers (headings unwrapped)."""
    recorder = _RecordingPolicy()
    policies = make_policies(left_turn, PolicyKind.CV)
    policies[left_turn.reactor] = recorder
    view = LoopView()
    loop = closed_loop(left_turn, policies, RolloutConfig(horizon_steps=12), view)
    try:
        answer = next(loop)
        while True:
            answer = loop.send([])
    except StopIteration as done:
        result = done.value
    assert len(recorder.seen) >= 2
    for obs in recorder.seen:
        assert obs.tracks.num_steps == obs.step + 1
        for name in STATE_FIELDS:
            assert np.shares_memory(getattr(obs.tracks, name), getattr(view.tracks, name)), name
            np.testing.assert_array_equal(getattr(obs.tracks, name), getattr(view.tracks, name)[:, :obs.step + 1])
    assert result.tracks.x_m is view.tracks.x_m and result.tracks.valid is view.tracks.valid
    np.testing.assert_array_equal(result.tracks.heading_rad, np.unwrap(view.tracks.heading_rad, axis=1))
    np.testing.assert_array_equal(result.tracks.track_id, left_turn.history.track_id)
    np.testing.assert_array_equal(result.tracks.agent_type, left_turn.context.agent_type)
    assert answer == []
