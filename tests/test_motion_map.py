"""Hand-computed checks of the WOMD trajectory types (m2i_sim.metrics.trajectory_type), the buckets of
mAP, and of average precision (m2i_sim.metrics.motion.mean_ap): decisions 1, 3 and 4 of
test_motion_metrics.py's list, with its tiny-scene builders."""

from __future__ import annotations

import math

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.motion import (MotionMetricsAccumulator, average_precision, evaluate_scene,
                                    greedy_true_positives, mean_average_precision)
from m2i_sim.metrics.trajectory_type import (MAP_BUCKETS, TrajectoryType, classify_trajectory,
                                             joint_trajectory_type, map_bucket)

from test_motion_metrics import TINY, _line, _line_scene, _scene  # noqa: E402

T = TrajectoryType


# ------------------------------------------------------------------------------------------------
# Trajectory types


def _track(end_xy: tuple[float, float], end_heading_rad: float, speed_mps: float = 10.0,
           start_heading_rad: float = 0.0, start_speed_mps: float | None = None) -> tuple[np.ndarray, ...]:
    """A 3-row track from the origin: the current state, a midpoint, the end (only the first and last matter)."""
    xy = np.array([[0.0, 0.0], [end_xy[0] / 2, end_xy[1] / 2], end_xy])
    heading = np.array([start_heading_rad, 0.0, end_heading_rad])
    start_speed = speed_mps if start_speed_mps is None else start_speed_mps
    speed = np.array([start_speed, 0.0, speed_mps])
    return xy, heading, speed, np.ones(3, bool)


@pytest.mark.parametrize(("track", "expected"), [
    (_track((50.0, 1.0), 0.05), T.STRAIGHT),
    (_track((50.0, 3.0), 0.1), T.STRAIGHT_LEFT),
    (_track((50.0, -3.0), -0.1), T.STRAIGHT_RIGHT),
    (_track((20.0, 20.0), math.pi / 2), T.LEFT_TURN),
    (_track((20.0, -20.0), -math.pi / 2), T.RIGHT_TURN),
    (_track((-10.0, 8.0), 3.0), T.LEFT_U_TURN),
    (_track((-10.0, -8.0), -3.0), T.RIGHT_U_TURN),
    (_track((1.0, 0.2), 0.4, speed_mps=0.5, start_speed_mps=0.3), T.STATIONARY),
    (_track((1.0, 0.0), 0.0, speed_mps=3.0), T.STRAIGHT),  # barely moved but fast
    (_track((-50.0, 0.5), -3.1, start_heading_rad=3.1), T.STRAIGHT),  # heading wraps across pi
])
def test_classify_trajectory(track: tuple[np.ndarray, ...], expected: TrajectoryType) -> None:
    assert classify_trajectory(*track) is expected


@pytest.mark.parametrize(("track", "expected", "before_2024"), [
    (_track((4.0, 0.0), 0.0, speed_mps=1.0), T.STRAIGHT, T.STATIONARY),  # slow, moved 4 m >= 3.0 (was 5.0)
    (_track((50.0, 3.0), 0.1), T.STRAIGHT_LEFT, T.STRAIGHT),  # 3 m lateral >= 2.5 (was 5.0)
    (_track((-2.0, 8.0), 3.0), T.LEFT_U_TURN, T.LEFT_TURN),  # ends 2 m behind: dx < 0.0 (was -5.0)
    (_track((10.0, -10.0), math.pi / 3), T.RIGHT_TURN, T.LEFT_TURN),  # dy < 0 is right, whatever the heading
])
def test_decision_1_the_march_2024_classifier(track: tuple[np.ndarray, ...], expected: TrajectoryType,
                                              before_2024: TrajectoryType) -> None:
    # The op's thresholds are 3.0 m / 2.5 m / 0.0 m and a right turn is any turn with dy < 0; each
    # track here falls on the other side of one of the old rules (5.0 / 5.0 / -5.0, dh < -pi/6).
    assert classify_trajectory(*track) is expected
    assert expected is not before_2024


def test_classify_reads_the_current_row_and_the_last_valid_later_row() -> None:
    xy, heading, speed, valid = _track((20.0, 20.0), math.pi / 2)
    xy = np.vstack([xy, [[np.nan, np.nan]]])  # an invalid, NaN-padded last step
    heading, speed, valid = np.append(heading, np.nan), np.append(speed, np.nan), np.append(valid, False)
    assert classify_trajectory(xy, heading, speed, valid) is T.LEFT_TURN
    assert classify_trajectory(xy, heading, speed, np.array([False, True, True, False])) is None  # invalid now
    assert classify_trajectory(xy, heading, speed, np.array([True, False, False, False])) is None  # no future
    with pytest.raises(ScenarioError, match="valid"):
        classify_trajectory(xy, heading, speed, np.ones(4))


def test_map_buckets_merge_right_u_turn() -> None:
    assert map_bucket(T.RIGHT_U_TURN) is T.RIGHT_TURN
    assert map_bucket(T.LEFT_U_TURN) is T.LEFT_U_TURN
    assert len(MAP_BUCKETS) == 7 and T.RIGHT_U_TURN not in MAP_BUCKETS


def test_decision_3_a_joint_scene_takes_its_agents_highest_priority_type() -> None:
    # Priorities: stationary 0, straight 1, straight-right 2, straight-left 3, right turn 4, left
    # turn 5, left U-turn 6, right U-turn 7 (merged into the right-turn bucket after choosing).
    assert joint_trajectory_type([T.STRAIGHT, T.LEFT_TURN]) is T.LEFT_TURN
    assert joint_trajectory_type([T.LEFT_TURN, T.STRAIGHT]) is T.LEFT_TURN
    assert joint_trajectory_type([T.LEFT_U_TURN, T.RIGHT_U_TURN]) is T.RIGHT_U_TURN
    assert joint_trajectory_type([None, T.STATIONARY]) is T.STATIONARY and joint_trajectory_type([None]) is None
    # A scene: agent 0 drives straight, agent 1 turns left (a quarter circle of radius 10 m).
    angle = np.linspace(0.0, math.pi / 2, 5)[1:]
    left = np.stack([10.0 * np.sin(angle), 10.0 * (1 - np.cos(angle)) - 30.0], -1)
    gt = np.stack([_line(0.0), left])
    heading = np.stack([np.zeros(4), angle])
    scene = _scene(gt[None], gt, heading=heading, current_xy=np.array([[0.0, 0.0], [0.0, -30.0]]))
    assert evaluate_scene(scene, TINY).bucket is T.LEFT_TURN
    # Agent 1 invalid at the current step has no type: the scene is agent 0's, straight.
    scene = _scene(gt[None], gt, heading=heading, current_xy=np.array([[0.0, 0.0], [0.0, -30.0]]),
                   current_valid=np.array([True, False]))
    assert evaluate_scene(scene, TINY).bucket is T.STRAIGHT


# ------------------------------------------------------------------------------------------------
# Average precision


@pytest.mark.parametrize(("scores", "hits", "true_positive"), [
    ([0.9, 0.8, 0.3], [False, True, True], [False, True, False]),  # later hit is a false positive
    ([0.3, 0.8, 0.9], [True, True, False], [False, True, False]),  # order by score, not by index
    ([0.5, 0.5], [True, True], [True, False]),  # ties: the first
    ([0.9, 0.1], [False, False], [False, False]),
])
def test_greedy_true_positives(scores: list[float], hits: list[bool], true_positive: list[bool]) -> None:
    np.testing.assert_array_equal(greedy_true_positives(np.array(scores), np.array(hits)), true_positive)


@pytest.mark.parametrize(("ranked_tp", "num_positives", "ap"), [
    ([True], 1, 1.0),
    ([False, True], 1, 0.5),
    ([False, True, True], 2, 2 / 3),  # envelope: precision 2/3 at recall 1 also covers recall 0.5
    ([True, False, True], 2, 0.5 * 1.0 + 0.5 * 2 / 3),
    ([False, False], 2, 0.0),
    ([True], 2, 0.5),  # an unmatched positive caps recall at 0.5
])
def test_average_precision(ranked_tp: list[bool], num_positives: int, ap: float) -> None:
    scores = np.linspace(1.0, 0.0, len(ranked_tp))  # already in rank order
    assert average_precision(scores, np.array(ranked_tp), num_positives) == pytest.approx(ap)


def test_decision_4_equal_scores_rank_false_positives_first() -> None:
    # Two scenes of one bucket, one sample each, both scored 0.5: A hits, B misses. False positive
    # first: precision 0 then 1/2 at recall 1/2 -> AP = 1/2 * 1/2 = 0.25 (true positive first: 0.5).
    assert average_precision(np.array([0.5, 0.5]), np.array([True, False]), 2) == pytest.approx(0.25)
    assert average_precision(np.array([0.5, 0.5]), np.array([False, True]), 2) == pytest.approx(0.25)
    acc = MotionMetricsAccumulator(TINY)
    acc.add(_line_scene(scores=np.array([0.5])))
    acc.add(_line_scene(pred_offset_m=(5.0, 0.0), scores=np.array([0.5])))
    assert acc.summary()[4.0]["mAP"] == pytest.approx(0.25)
    # Scores tie as the op's float32: 0.3 and 0.3 + 1e-9 are one float32 value.
    assert average_precision(np.array([0.3, 0.3 + 1e-9]), np.array([True, False]), 2) == pytest.approx(0.25)


def test_map_on_hand_made_scenes() -> None:
    # Straight bucket, two scenes. Scene A: hits at scores 0.8 and 0.3 -> TP 0.8, the 0.3 hit is a FP.
    # Scene B: one hit at 0.1. Pooled ranking: .9 F, .8 T, .7 F, .6 F, .3 F, .1 T; precision at the
    # TPs 1/2 and 2/6; envelope 1/2 and 1/3 -> AP = 0.5 * 1/2 + 0.5 * 1/3 = 5/12.
    buckets = [T.STRAIGHT, T.STRAIGHT, T.RIGHT_U_TURN]
    scores = [np.array([0.9, 0.8, 0.3]), np.array([0.7, 0.6, 0.1]), np.array([0.2, 0.4])]
    hits = [np.array([False, True, True]), np.array([False, False, True]), np.array([False, True])]
    mean_ap, per_bucket = mean_average_precision(buckets, scores, hits)
    assert per_bucket == {T.STRAIGHT: pytest.approx(5 / 12), T.RIGHT_TURN: pytest.approx(1.0)}
    assert mean_ap == pytest.approx((5 / 12 + 1.0) / 2)
    assert math.isnan(mean_average_precision([], [], [])[0])
