"""The lane graph of a real map (connectivity from the data, or inferred from geometry) and map matching of
logged vehicles to routes; the shared WOMD files are read from ../shared."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from m2i_sim.scenario.lane_graph import LaneGraph, distances_to_polyline
from m2i_sim.scenario.types import AgentType, RoadMap, RoadType


def fork_map(with_successors: bool) -> RoadMap:
    """Lane 1 (x 0 -> 50) forks into lane 2 (straight on to x = 100) and lane 3 (a right turn down to
    y = -50); lane 4 is a degenerate 0.5 m stub between lane 2 and lane 5 (x 100 -> 150)."""
    turn = np.array([[50.0, 0.0], [60.0, -2.0], [68.0, -8.0], [70.0, -20.0], [70.0, -50.0]])
    lanes = [np.array([[0.0, 0.0], [50.0, 0.0]]), np.array([[50.0, 0.0], [100.0, 0.0]]), turn,
             np.array([[100.0, 0.0], [100.5, 0.0]]), np.array([[100.5, 0.0], [150.0, 0.0]])]
    successors = np.array([[1, 2], [1, 3], [2, 4], [4, 5]]) if with_successors else None
    return RoadMap.from_polylines(lanes, [RoadType.LANE_CENTER] * 5, [1, 2, 3, 4, 5], successors)


@pytest.mark.parametrize("with_successors", [True, False])
def test_connections_from_the_data_or_from_geometry(with_successors):
    graph = LaneGraph.from_road(fork_map(with_successors))
    assert set(graph.lanes) == {1, 2, 3, 5}  # the 0.5 m stub is contracted
    assert graph.successors[1] == (2, 3) and graph.predecessors[3] == (1,)
    # through the stub: from the data's 2 -> 4 -> 5, or from geometry (lane 5 starts 0.5 m past lane 2's end)
    assert graph.successors[2] == (5,) and graph.successors[5] == ()
    assert (graph.inferred == 0) == with_successors


def test_a_fork_follows_the_log_else_goes_straight():
    graph = LaneGraph.from_road(fork_map(True))
    turning = np.array([[10.0 + k, 0.0] for k in range(40)] + [[60.0, -2.0], [68.0, -8.0], [70.0, -25.0]])
    assert graph.route_of(turning[0], 0.0, turning, ahead_m=100.0)[:2] == (1, 3)
    assert graph.route_of(np.array([10.0, 0.0]), 0.0, None, ahead_m=100.0) == (1, 2, 5)  # no log: straight on
    assert graph.route_of(np.array([10.0, 0.5]), np.pi, None) is None  # driving against every lane
    assert graph.route_of(np.array([10.0, 9.0]), 0.0, None) is None  # nowhere near a lane
    assert graph.route_of(np.array([120.0, 0.0]), 0.0, None, behind_m=60.0) == (2, 5)  # 19.5 + 50 m behind
    route = graph.route_of(np.array([120.0, 0.0]), 0.0, None, behind_m=80.0)
    assert route == (1, 2, 5)  # walked back along the predecessors (straightest first)
    line = graph.polyline(route)
    assert line[0, 0] == 0.0 and line[-1, 0] == 150.0 and (np.diff(line[:, 0]) > 0).all()


def test_inferred_connections_recover_the_datas(shared_scenes):
    with_data = [scene for scene in shared_scenes if len(scene.road.lane_successors)]
    assert len(with_data) >= 2  # the Scenario protos carry exit lanes (the tf.Example does not)
    for scene in with_data:
        given = LaneGraph.from_road(scene.road)
        stripped = dataclasses.replace(scene.road, lane_successors=np.zeros((0, 2), np.int64))
        inferred = LaneGraph.from_road(stripped)
        data = {(a, b) for a, bs in given.successors.items() for b in bs}
        guessed = {(a, b) for a, bs in inferred.successors.items() for b in bs}
        assert len(data & guessed) >= 0.95 * len(data), (len(data & guessed), len(data))
        assert len(guessed - data) <= 0.05 * len(data)


def test_moving_vehicles_match_routes_that_their_logs_follow(shared_scenes):
    matched = close = 0
    for scene in shared_scenes:
        if not len(scene.road.lane_successors):
            continue
        graph, tracks, ci = LaneGraph.from_road(scene.road), scene.tracks, scene.current_index
        for agent in range(tracks.num_agents):
            valid = tracks.valid[agent, ci:]
            if tracks.agent_type[agent] != AgentType.VEHICLE or not valid[0]:
                continue
            future = np.stack([tracks.x_m[agent, ci:], tracks.y_m[agent, ci:]], axis=1)[valid]
            if np.linalg.norm(future[-1] - future[0]) < 5.0:
                continue  # parked or creeping
            route = graph.route_of(future[0], float(tracks.heading_rad[agent, ci]), future)
            assert route is not None, f"{scene.scenario_id}: no lane fits moving vehicle {agent}"
            matched += 1
            close += float(distances_to_polyline(future, graph.polyline(route)).mean()) <= 1.5
    assert matched >= 20 and close >= 0.85 * matched, (close, matched)


@pytest.mark.parametrize("with_successors", [True, False])
def test_branches_are_the_other_ways_from_the_fork(with_successors):
    graph = LaneGraph.from_road(fork_map(with_successors))
    straight = graph.route_of(np.array([10.0, 0.0]), 0.0, None, ahead_m=100.0)
    assert graph.branches(straight, np.array([10.0, 0.0])) == ((1, 2, 5), (1, 3))  # its own way first
    assert graph.branches(straight, np.array([10.0, 0.0]), ahead_m=30.0) == ((1, 2, 5),)  # the fork is 40 m ahead
    assert graph.branches(straight, np.array([60.0, 0.0])) == ((1, 2, 5),)  # past the fork: no other way
    assert graph.branches((1, 3), np.array([10.0, 0.0]), max_branches=1) == ((1, 3),)


def test_branches_of_the_shared_scenes_vehicles(shared_scenes):
    forks = 0
    for scene in shared_scenes:
        graph, t, ci = LaneGraph.from_road(scene.road), scene.tracks, scene.current_index
        for agent in np.flatnonzero((t.agent_type == AgentType.VEHICLE) & t.valid[:, ci]):
            here = np.array([t.x_m[agent, ci], t.y_m[agent, ci]], np.float64)
            route = graph.route_of(here, float(t.heading_rad[agent, ci]))
            if route is None:
                continue
            branches = graph.branches(route, here)
            assert branches[0] == route and 1 <= len(branches) <= 6
            lines = [graph.polyline(b) for b in branches]
            for k, line in enumerate(lines):
                assert distances_to_polyline(here[None], line)[0] <= 3.5  # each starts where the vehicle is
                for other in lines[:k]:
                    assert distances_to_polyline(line, other).mean() > 1.5  # and goes another way
            forks += len(branches) > 1
    assert forks >= 10  # urban scenes: many vehicles have a junction within 80 m
