"""Real scenes in closed loop: the highway-env road from WOMD lane centres, `scene_from_womd`, log replay,
off-road against the road edges, and `[womd]` specs (on the shared WOMD files, never copied here)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import shapely

import m2i_sim
from m2i_sim.errors import SpecError
from m2i_sim.metrics.compliance import drivable_area, off_road
from m2i_sim.policies.learned import LearnedPolicyConfig, Reactor
from m2i_sim.policies.perturbations import HardBrake
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.scenario.lane_graph import distances_to_polyline
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.types import AgentType, RoadType
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.sim.womd_scene import (
    LANE_WIDTH_M,
    RouteLane,
    build_road,
    scene_from_womd,
    womd_scenario,
)
from m2i_sim.studies.drivable_area import scene_drivable_area
from m2i_sim.studies.scoring import score_rollout

WOMD_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
SCENARIO_FILE = WOMD_DIR / "womd_scenario_input.tfrecord"
SCENARIO_ID = "ee519cf571686d19"
PAIR_IDS = {625, 2694}  # objects_of_interest of that scene (docs/womd_format.md)
FILES = ("motion_data_one_scenario.tfrecord", "womd_scenario_input.tfrecord", "motion_data_one_example.tfrecord")

pytestmark = pytest.mark.skipif(not SCENARIO_FILE.exists(), reason=f"shared WOMD files not found at {WOMD_DIR}")


@pytest.fixture(scope="module")
def scenario():
    return womd_scenario(SCENARIO_FILE, SCENARIO_ID)


@pytest.fixture(scope="module")
def scene(scenario):
    return scene_from_womd(scenario, horizon_s=2.0)


@pytest.fixture(scope="module")
def cv_result(scene):
    return rollout(scene, make_policies(scene, PolicyKind.CV))


# ---------------------------------------------------------------------------------- road network


@pytest.mark.parametrize("name", FILES)
def test_road_network_has_one_lane_per_lane_centre(name):
    scenario = next(iter(m2i_sim.load_womd(WOMD_DIR / name)))
    road = scenario.road
    lanes = np.flatnonzero(road.polyline_type == RoadType.LANE_CENTER)
    built = build_road(road)
    graph_lanes = [lane for ends in built.network.graph.values() for lst in ends.values() for lane in lst]
    assert len(built.lane_index) + len(built.skipped) == len(lanes) > 100
    assert len(graph_lanes) == len(built.lane_index)
    assert len(built.skipped) <= 3  # only degenerate polylines are left out
    ids = road.polyline_id.tolist()
    for lane_id in built.skipped:
        pts = road.polyline(ids.index(lane_id))
        assert len(pts) < 2 or np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() < 1.0
    # A lane runs through its polyline: its ends and every vertex are on it.
    for lane_id, index in list(built.lane_index.items())[::10]:
        lane = built.network.get_lane(index)
        pts = road.polyline(ids.index(lane_id)).astype(np.float64)
        np.testing.assert_allclose(lane.position(0.0, 0.0), pts[0], atol=1e-6)
        np.testing.assert_allclose(lane.position(lane.length, 0.0), pts[-1], atol=1e-3)
        assert lane.length == pytest.approx(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum(), rel=1e-6, abs=1e-3)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        for s, vertex in list(zip(arc, pts))[1:-1:5]:
            np.testing.assert_allclose(lane.position(float(s), 0.0), vertex, atol=1e-4)
        assert lane.width_at(0.0) == LANE_WIDTH_M
    # Successors share a node: the end node of a lane is the start node of its successor, also
    # through a left-out (degenerate) lane between them.
    links = road.lane_successors.tolist()
    assert len(links) > 100 or name == "motion_data_one_example.tfrecord"  # tf.Examples carry no connectivity
    for a, b in links:
        if a in built.lane_index and b in built.lane_index:
            assert built.lane_index[a][1] == built.lane_index[b][0]
    for lane_id in built.skipped:
        before = [a for a, b in links if b == lane_id and a in built.lane_index]
        after = [b for a, b in links if a == lane_id and b in built.lane_index]
        for a in before:
            for b in after:
                assert built.lane_index[a][1] == built.lane_index[b][0]


def test_closest_lane_search_finds_the_lane_under_a_point(scenario):
    built = build_road(scenario.road)
    ids = scenario.road.polyline_id.tolist()
    lane_of = {index: lane_id for lane_id, index in built.lane_index.items()}
    for lane_id in list(built.lane_index)[::5]:
        pts = scenario.road.polyline(ids.index(lane_id)).astype(np.float64)
        k = len(pts) // 2
        heading = float(np.arctan2(*(pts[k + 1] - pts[k])[::-1]))
        found = lane_of[built.network.get_closest_lane_index(pts[k], heading)]
        found_line = shapely.LineString(scenario.road.polyline(ids.index(found)))
        assert shapely.distance(found_line, shapely.Point(pts[k])) < 1e-3  # that lane or one through the same point


# ---------------------------------------------------------------------------------- the scene


def test_every_vehicle_valid_now_has_a_route_its_log_follows(scene):
    ci, log, routes = scene.current_index, scene.log, scene.context.routes
    for agent, route in enumerate(routes):
        assert (route is not None) == bool(log.valid[agent, ci]), agent
        if route is None:
            continue
        if log.agent_type[agent] not in (AgentType.VEHICLE, AgentType.CYCLIST):
            assert route.spec.origin == "log"  # pedestrians walk their logged path
        here = np.array([log.x_m[agent, ci], log.y_m[agent, ci]])
        s_now, off_m = route.project(here)
        assert off_m <= 2.0 and route.length_m - s_now >= 250.0 - 1.5  # it starts here and runs on
        future = log.xy_m[agent, ci:][log.valid[agent, ci:]]
        assert route.project(future)[1].mean() <= 2.0, route.spec.name  # the log follows it
    reactor = routes[scene.reactor]
    assert reactor.spec.origin == "lanes" and len(reactor.spec.lanes) == 1  # matched to the lane graph, one lane
    assert scene.network.get_lane(reactor.spec.lanes[0]).length >= reactor.length_m - 2.0  # of its own, along it
    # the reactor's candidate routes: its own first, then the lane graph's other ways from where it is
    candidates = scene.context.route_candidates[scene.reactor]
    assert candidates[0] is reactor and len(candidates) >= 2 and set(scene.context.route_candidates) == {scene.reactor}
    here = log.xy_m[scene.reactor, ci]
    for candidate in candidates[1:]:
        assert candidate.spec.origin == "branch" and candidate.project(here)[1] <= 1.0
        assert candidate.length_m - candidate.project(here)[0] >= 250.0 - 1.5
        assert scene.network.get_lane(candidate.spec.lanes[0]).length >= candidate.length_m - 2.0


def test_idm_drives_a_real_scene(scenario):
    long_scene = scene_from_womd(scenario, horizon_s=8.0)
    idm = rollout(long_scene, make_policies(long_scene, PolicyKind.IDM))
    assert idm.policies[long_scene.reactor] == "idm" and np.isfinite(idm.tracks.xy_m[long_scene.reactor]).all()


@pytest.mark.parametrize("reactor, max_ade_m", [(Reactor.PLAN_AWARE, 5.0), (Reactor.PAPER, 3.0)])
def test_the_route_following_m2i_reactor_drives_a_real_scene(scenario, reactor, max_ade_m):
    long_scene = scene_from_womd(scenario, horizon_s=8.0)
    area = scene_drivable_area(long_scene)
    m2i = rollout(long_scene, make_policies(long_scene, PolicyKind.M2I, predictor=M2IPredictor.from_checkpoints(),
                                            learned=LearnedPolicyConfig(reactor=reactor)))
    reference = rollout(long_scene, make_policies(long_scene, PolicyKind.LOG))
    score = score_rollout(long_scene, m2i, reference, area)
    assert score.compliance.reactor_off_road_steps == 0
    # feasible (the plan-aware reactor's turn at 1.3 m/s bent its path to 0.31 1/m before the controller bounded
    # the bend of the driven path, not only the steering)
    assert score.compliance.reactor_accel_ok and score.compliance.reactor_curvature_ok
    # it keeps to the road its log drove (21.6 m ADE before routes): within a lane's half width of the logged path
    ci, r = long_scene.current_index, long_scene.reactor
    log_path = reference.tracks.xy_m[r, ci:]
    assert distances_to_polyline(m2i.tracks.xy_m[r, ci:], log_path).max() < 1.5
    # and along it not far from the log's timing (the plan-aware reactor, 4.2 m, brakes earlier than the log)
    assert score.fidelity.ade_m < max_ade_m


def test_scene_from_womd_puts_the_interacting_pair_in_charge(scenario, scene):
    ci = scenario.current_index
    assert {int(scene.log.track_id[scene.influencer]), int(scene.log.track_id[scene.reactor])} == PAIR_IDS
    first, second = (int(i) for i in scenario.interacting)
    label = label_pair(scenario.tracks, first, second, ci)  # the default: the labeler on the logged future
    assert not label.is_none
    assert scene.log.track_id[scene.influencer] == scenario.tracks.track_id[label.influencer]
    assert scene.history.num_steps == ci + 1 and scene.log.num_steps == scenario.tracks.num_steps
    assert scene.context.synthetic is None
    assert scene.policies[scene.reactor] is PolicyKind.M2I
    assert all(kind is PolicyKind.LOG for a, kind in enumerate(scene.policies) if a != scene.reactor)
    assert scene.num_agents == int((scenario.tracks.valid.sum(axis=1) >= 2).sum())  # unreplayable agents dropped
    assert scene.names[scene.reactor] == f"vehicle-{int(scene.log.track_id[scene.reactor])}"
    assert len(set(scene.names)) == scene.num_agents
    # The influencer's plan is its logged future at its valid steps.
    inf = scene.influencer
    steps = np.flatnonzero(scene.log.valid[inf, ci:]) + ci
    np.testing.assert_allclose(scene.influencer_plan.t_s, (steps - ci) * scenario.dt_s)
    np.testing.assert_allclose(scene.influencer_plan.xy_m, scene.log.xy_m[inf, steps], atol=1e-6)


def test_the_pair_can_be_chosen_and_bad_choices_are_named(scenario):
    swapped = scene_from_womd(scenario, reactor=2694, horizon_s=1.0)
    assert (int(swapped.log.track_id[swapped.influencer]), int(swapped.log.track_id[swapped.reactor])) == (625, 2694)
    with pytest.raises(SpecError, match="influencer: no track with id 12345"):
        scene_from_womd(scenario, influencer=12345)
    with pytest.raises(SpecError, match="reactor: needed when the influencer"):
        other = next(int(i) for i in scenario.tracks.track_id if int(i) not in PAIR_IDS)
        scene_from_womd(scenario, influencer=other)
    with pytest.raises(SpecError, match="horizon_s"):
        scene_from_womd(scenario, horizon_s=9.0)


def test_others_replay_their_log_exactly_and_appear_as_logged(scene, cv_result):
    ci, end = scene.current_index, cv_result.tracks.num_steps
    log = scene.log
    others = [a for a in range(scene.num_agents) if a != scene.reactor]
    assert set(np.array(cv_result.policies)[others]) == {"log", "scripted"}
    logged_valid = log.valid[others, ci:end]
    # Valid exactly where the log is: agents appear, disappear and skip gaps as recorded.
    np.testing.assert_array_equal(cv_result.tracks.valid[others, ci:], logged_valid)
    assert (~log.valid[others, ci] & log.valid[others, ci + 1:end].any(axis=1)).any()  # some appear later
    assert (np.diff(log.valid[others, ci:end].astype(int), axis=1) == 1).any()  # some come back after a gap
    xy = cv_result.tracks.xy_m[others, ci:]
    np.testing.assert_allclose(xy[logged_valid], log.xy_m[others, ci:end][logged_valid], atol=1e-4)
    assert cv_result.tracks.valid[scene.reactor, ci:].all() and np.isfinite(cv_result.tracks.xy_m[scene.reactor]).all()


def test_off_road_is_measured_against_the_road_edges(scene, cv_result):
    area = scene_drivable_area(scene)
    score = score_rollout(scene, cv_result, None, area)
    assert score.compliance.reactor_off_road_steps is not None
    # The log's own vehicles in motion are on the road.
    log = scene.log
    moving = log.valid & (log.speed_mps > 2.0) & (log.agent_type == AgentType.VEHICLE)[:, None]
    off = off_road(log.xy_m[[scene.reactor]], log.heading_rad[[scene.reactor]], log.length_m[[scene.reactor]],
                   log.width_m[[scene.reactor]], log.valid[[scene.reactor]], area)
    assert not off.any() and moving[scene.reactor].any()
    # Against the lanes alone: the edges cut lanes widened past a curb back, and add the shoulders.
    lanes = [p for p in scene.context.road.polylines_of_type(RoadType.LANE_CENTER) if len(p) >= 2
             and np.linalg.norm(np.diff(p, axis=0), axis=1).sum() >= 1.0]
    lanes_only = drivable_area(lanes, LANE_WIDTH_M / 2)
    cut, added = lanes_only.difference(area), area.difference(lanes_only)
    assert cut.area > 1.0 and added.area > 1.0
    edges = shapely.union_all([shapely.LineString(e) for e in scene.context.road.polylines_of_type(RoadType.ROAD_EDGE)])
    assert shapely.distance(edges, cut.representative_point()) <= LANE_WIDTH_M / 2 + 1e-6


def test_log_reference_is_the_reactor_replaying_its_log(scene, cv_result):
    reference = rollout(scene, make_policies(scene, PolicyKind.LOG))
    ci, r = scene.current_index, scene.reactor
    valid = scene.log.valid[r, ci:reference.tracks.num_steps]
    np.testing.assert_allclose(reference.tracks.xy_m[r, ci:][valid], scene.log.xy_m[r, ci:reference.tracks.num_steps][valid],
                               atol=1e-4)
    self_score = score_rollout(scene, reference, reference, scene_drivable_area(scene))
    assert self_score.fidelity.ade_m == pytest.approx(0.0, abs=1e-9)
    assert score_rollout(scene, cv_result, reference).fidelity.ade_m > 0.0


def test_m2i_reactor_runs_on_a_real_scene_under_a_perturbed_plan(scene):
    predictor = M2IPredictor.from_checkpoints()
    braking = scene.with_plan(HardBrake(at_s=0.2, decel_mps2=4.0).apply(scene.influencer_plan))
    result = rollout(braking, make_policies(braking, PolicyKind.M2I, predictor=predictor),
                     RolloutConfig(horizon_steps=4))  # one replan: it checks its modes against 250 logged plans
    ci, r = scene.current_index, scene.reactor
    assert result.policies[r] == "m2i" and any(rep.agent == r for rep in result.replans)
    assert result.tracks.valid[r, ci:].all() and np.isfinite(result.tracks.xy_m[r]).all()
    inf_xy, _ = braking.influencer_plan.positions_at(result.t_s[ci:])
    np.testing.assert_allclose(result.tracks.xy_m[scene.influencer, ci:], inf_xy, atol=1e-6)


# ---------------------------------------------------------------------------------- specs


def _spec(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "real.toml"
    path.write_text(body, encoding="utf-8")
    return path


def test_a_womd_spec_loads_the_scene(tmp_path):
    relative = os.path.relpath(SCENARIO_FILE, tmp_path)
    spec = _spec(tmp_path, f'name = "ped-crossing"\n[womd]\nfile = "{relative}"\nscenario_id = "{SCENARIO_ID}"\n'
                           f'reactor = 625\nhorizon_s = 3.0\n')
    scene = load_spec(spec)
    assert scene.name == "ped-crossing" and scene.horizon_steps == 30
    assert int(scene.log.track_id[scene.reactor]) == 625 and int(scene.log.track_id[scene.influencer]) == 2694
    assert SCENARIO_ID in scene.source and str(spec) in scene.source


@pytest.mark.parametrize(("body", "match"), [
    (f'[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "nope"\n', f"womd.scenario_id: no scenario 'nope' .*{SCENARIO_ID}"),
    (f'[womd]\nfile = "{SCENARIO_FILE}"\n', f"womd.scenario_id: missing .*{SCENARIO_ID}"),
    ('[womd]\nfile = "missing.tfrecord"\nscenario_id = "x"\n', "womd.file: no such file"),
    (f'family = "merge"\n[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "{SCENARIO_ID}"\n',
     "family: not allowed with \\[womd\\]"),
    (f'[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "{SCENARIO_ID}"\ninfluencer = 7\n', "womd.influencer: no track"),
    (f'horizon_s = 20.0\n[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "{SCENARIO_ID}"\n', r"real.toml: horizon_s: expected"),
    (f'[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "{SCENARIO_ID}"\nlanes = 3\n', "womd.lanes: unknown field"),
])
def test_bad_womd_specs_name_the_file_and_field(tmp_path, body, match):
    spec = _spec(tmp_path, body)
    with pytest.raises(SpecError, match=match) as err:
        load_spec(spec)
    assert str(err.value).startswith(str(spec))


def test_rollout_command_on_a_real_scene_uses_the_log_as_reference(tmp_path, capsys):
    from m2i_sim.cli import main

    spec = _spec(tmp_path, f'[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "{SCENARIO_ID}"\nhorizon_s = 1.0\n')
    out = tmp_path / "r.json"
    assert main(["rollout", str(spec), "--policy", "cv", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "fidelity vs the log" in printed and "(reactor, cv); 10 steps" in printed
    assert "events among log-replayed agents only" in printed  # crowds overlap in the log; not listed
    metrics = json.loads(out.read_text())["metrics"]
    assert metrics["reactor_offroad"] is not None and metrics["fidelity_ade_m"] > 0.0
    assert isinstance(metrics["reactor_offroad_wosac"], bool)  # WOSAC's definition beside the default


def test_a_route_lane_locates_positions_on_a_route_that_turns_back():
    """A U-turn route: 100 m east, a half circle of 10 m radius, 100 m west (highway-env's own polyline lane
    puts a car 1 m left of the first leg at 221 m, 19 m to the side)."""
    phase = np.linspace(-np.pi / 2, np.pi / 2, 32)[1:-1]
    points = np.concatenate([np.stack([np.linspace(0.0, 100.0, 11), np.zeros(11)], axis=1),
                             np.stack([100.0 + 10.0 * np.cos(phase), 10.0 + 10.0 * np.sin(phase)], axis=1),
                             np.stack([np.linspace(100.0, 0.0, 11), np.full(11, 20.0)], axis=1)])
    lane = RouteLane(points, 4.0)
    for s_m in (0.0, 5.0, 50.0, 99.0, 115.0, 131.0, 200.0, lane.length):
        lon, lat = lane.local_coordinates(lane.position(s_m, 0.0))
        assert lon == pytest.approx(s_m, abs=1e-6) and lat == pytest.approx(0.0, abs=1e-6)
    assert lane.local_coordinates(np.array([10.0, 1.0])) == pytest.approx((10.0, 1.0))  # left of the first leg
    assert lane.local_coordinates(np.array([10.0, 19.0])) == pytest.approx((lane.length - 10.0, 1.0))  # and the last
    assert lane.local_coordinates(np.array([-5.0, 0.5])) == pytest.approx((-5.0, 0.5))  # before the start
    assert lane.local_coordinates(np.array([-5.0, 20.0])) == pytest.approx((lane.length + 5.0, 0.0))  # past the end
    assert lane.on_lane(np.array([30.0, 1.5])) and not lane.on_lane(np.array([30.0, 10.0]))
