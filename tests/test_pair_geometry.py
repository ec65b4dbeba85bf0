"""`features.pair_geometry`: the relation baseline's hand-made pair features, on maps drawn by hand."""

from __future__ import annotations

import numpy as np
import pytest

from m2i_sim.features.pair_geometry import (
    FEATURE_NAMES,
    NEVER_S,
    agent_now,
    lane_paths,
    pair_features,
    path_meeting,
    time_to_cover_s,
)
from m2i_sim.scenario.types import Relation, RoadMap, RoadType, Scenario, Tracks


def _crossing_scene() -> Scenario:
    """Agent 0 drives +x at 10 m/s along y = 0 and is at (-30, 0) now; agent 1 drives +y at 5 m/s
    along x = 0 and is at (0, -20) now. Lanes: x-lane 0 -> 1 (split at x = 0), y-lane 2 -> {3, 4}
    where 4 turns right onto +x (a second path for agent 1)."""
    t = np.arange(91) * 0.1 - 1.0  # now (index 10) at t = 0
    x = np.stack([-30.0 + 10.0 * t, np.zeros(91)])
    y = np.stack([np.zeros(91), -20.0 + 5.0 * t])
    tracks = Tracks(x_m=x, y_m=y, heading_rad=np.stack([np.zeros(91), np.full(91, np.pi / 2)]),
                    vx_mps=np.stack([np.full(91, 10.0), np.zeros(91)]), vy_mps=np.stack([np.zeros(91), np.full(91, 5.0)]),
                    valid=np.ones((2, 91), bool), length_m=np.array([4.5, 4.5]), width_m=np.array([2.0, 2.0]),
                    agent_type=np.array([1, 1]), track_id=np.array([7, 8]))
    lanes = [np.array([[-60.0, 0.0], [0.0, 0.0]]), np.array([[0.0, 0.0], [80.0, 0.0]]),
             np.array([[0.0, -60.0], [0.0, -10.0]]), np.array([[0.0, -10.0], [0.0, 60.0]]),
             np.array([[0.0, -10.0], [10.0, 0.0], [80.0, 0.0]])]
    road = RoadMap.from_polylines(lanes, [RoadType.LANE_CENTER] * 5, ids=[10, 11, 12, 13, 14],
                                  lane_successors=np.array([[10, 11], [12, 13], [12, 14]]))
    return Scenario("cross", "test", tracks, road, interacting=np.array([0, 1]), relation=Relation(0, 1))


def test_lane_paths_follow_the_successors():
    scene = _crossing_scene()
    paths_a = lane_paths(scene.road, agent_now(scene, 0))
    assert len(paths_a) == 1
    np.testing.assert_allclose(paths_a[0][0], [-30.0, 0.0], atol=1e-6)  # starts at its projection
    assert paths_a[0][-1][0] == pytest.approx(80.0)  # 0 -> 1 joined, 110 m < the 120 m it may go
    paths_b = lane_paths(scene.road, agent_now(scene, 1))
    assert len(paths_b) == 2  # straight on, or the right turn onto +x
    assert {tuple(np.round(p[-1], 3)) for p in paths_b} == {(0.0, 60.0), (80.0, 0.0)}


def test_a_lane_pointing_the_other_way_is_not_the_agents():
    scene = _crossing_scene()
    now = agent_now(scene, 0)
    backwards = type(now)(now.xy_m, np.pi, now.speed_mps, 0.0, 0.0)
    assert lane_paths(scene.road, backwards) == []


def test_where_the_paths_meet_and_when():
    scene = _crossing_scene()
    meeting = path_meeting(lane_paths(scene.road, agent_now(scene, 0)), lane_paths(scene.road, agent_now(scene, 1)))
    assert meeting.closest_m.shape == (1, 2)
    # straight across: the paths cross at the origin, 30 m along a's path and 20 m along b's
    straight = int(np.flatnonzero(meeting.s_b_m[0] == 20.0)[0])
    assert meeting.closest_m[0, straight] == pytest.approx(0.0)
    assert (meeting.s_a_m[0, straight], meeting.s_b_m[0, straight]) == (30.0, 20.0)
    turn = 1 - straight  # the right turn joins a's lane at (10, 0), 40 m along a's path
    assert meeting.closest_m[0, turn] < 0.5 and 38.0 <= meeting.s_a_m[0, turn] <= 42.0  # points 2 m apart
    assert np.isfinite(meeting.first_a_m).all()  # both path pairs conflict
    features = dict(zip(FEATURE_NAMES, pair_features(scene, 0, 1)))
    assert features["path_closest_m"] == pytest.approx(0.0)
    assert (features["path_s_a_m"], features["path_s_b_m"]) == (30.0, 20.0)
    assert features["path_time_a_s"] == pytest.approx(3.0) and features["path_time_b_s"] == pytest.approx(4.0)
    assert features["conflicting_path_share"] == 1.0 and (features["num_paths_a"], features["num_paths_b"]) == (1, 2)
    assert features["cv_closest_m"] == pytest.approx(0.0) and features["cv_time_diff_s"] == pytest.approx(-1.0)
    assert features["speed_a_mps"] == 10.0 and features["accel_a_mps2"] == 0.0
    assert features["b_x_in_a_m"] == pytest.approx(30.0) and features["b_y_in_a_m"] == pytest.approx(-20.0)
    assert np.isfinite(pair_features(scene, 1, 0)).all()


@pytest.mark.parametrize(("distance", "speed", "accel", "expected"), [
    (30.0, 10.0, 0.0, 3.0),
    (30.0, 0.0, 0.0, NEVER_S),  # standing still
    (8.0, 0.0, 1.0, 4.0),  # 0.5 a t^2 = 8
    (30.0, 10.0, -2.0, NEVER_S),  # stops after 25 m
    (21.0, 10.0, -2.0, 3.0),  # 10 t - t^2 = 21
    (0.0, 5.0, 0.0, 0.0),
])
def test_time_to_cover(distance, speed, accel, expected):
    assert time_to_cover_s(distance, speed, accel) == pytest.approx(expected)
