"""Hand-computed checks of the WOMD-style motion metrics (m2i_sim.metrics.motion, .trajectory_type)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.metrics.motion import (MotionMetricsAccumulator, MotionMetricsConfig, MotionScene, average_precision,
                                    boxes_overlap, evaluate_scene, greedy_true_positives, headings_from_positions_rad,
                                    horizon_step_index, joint_ade_m, joint_fde_m, joint_hits,
                                    lateral_longitudinal_errors_m, marginal_hits, marginal_min_ade_m,
                                    marginal_min_fde_m, marginal_scene, mean_average_precision, min_ade_m, min_fde_m,
                                    sample_overlaps, scaled_miss_thresholds_m, speed_scale)
from m2i_sim.metrics.trajectory_type import MAP_BUCKETS, TrajectoryType, classify_trajectory, map_bucket

T = TrajectoryType


# ------------------------------------------------------------------------------------------------
# Horizons


@pytest.mark.parametrize(("horizon_s", "dt_s", "index"), [(3.0, 0.1, 29), (5.0, 0.1, 49), (8.0, 0.1, 79),
                                                          (3.0, 0.5, 5), (8.0, 0.5, 15)])
def test_horizon_step_index(horizon_s: float, dt_s: float, index: int) -> None:
    assert horizon_step_index(horizon_s, dt_s) == index


def test_horizon_not_whole_steps_is_a_spec_error() -> None:
    with pytest.raises(SpecError, match="horizons_s"):
        horizon_step_index(0.25, 0.1)
    assert MotionMetricsConfig().horizon_steps == (29, 49, 79)


def test_config_checks_its_fields() -> None:
    with pytest.raises(SpecError, match="lateral_miss_threshold_m"):
        MotionMetricsConfig(horizons_s=(3.0, 5.0), lateral_miss_threshold_m=(1.0,))
    with pytest.raises(SpecError, match="dt_s"):
        MotionMetricsConfig(dt_s=0.0)


# ------------------------------------------------------------------------------------------------
# minADE / minFDE

# One agent, three steps, ground truth at the origin. Sample 0 is off by (3, 4) = 5 m at every step;
# sample 1 is exact, then off by (6, 8) = 10 m at step 2.
PRED_1 = np.array([[[3.0, 4.0], [3.0, 4.0], [3.0, 4.0]],
                   [[0.0, 0.0], [0.0, 0.0], [6.0, 8.0]]])  # (K=2, T=3, 2)
GT_1 = np.zeros((3, 2))


@pytest.mark.parametrize(("horizon_step", "valid", "ade", "fde"), [
    (2, [True, True, True], 10 / 3, 5.0),  # ADE 5 vs 10/3; FDE 5 vs 10: different samples win
    (1, [True, True, True], 0.0, 0.0),  # sample 1 exact up to step 1
    (2, [True, False, True], 5.0, 5.0),  # step 1 masked: sample 1 ADE (0 + 10) / 2
    (2, [True, True, False], 0.0, math.nan),  # horizon step invalid: no FDE, ADE over steps 0-1
    (2, [False, False, False], math.nan, math.nan),
])
def test_marginal_min_ade_fde(horizon_step: int, valid: list[bool], ade: float, fde: float) -> None:
    gt = GT_1.copy()
    gt[~np.array(valid)] = np.nan  # padding at invalid steps must not leak
    got_ade = marginal_min_ade_m(PRED_1, gt, np.array(valid), horizon_step)
    got_fde = marginal_min_fde_m(PRED_1, gt, np.array(valid), horizon_step)
    np.testing.assert_allclose([got_ade, got_fde], [ade, fde], equal_nan=True)


def test_joint_ade_pools_agents_and_valid_steps() -> None:
    pred = np.zeros((1, 2, 3, 2))
    pred[0, 0, :, 0] = 1.0  # agent 0: 1 m off at 3 steps
    pred[0, 1, :, 1] = 4.0  # agent 1: 4 m off, but valid only at step 0
    valid = np.array([[True, True, True], [True, False, False]])
    np.testing.assert_allclose(joint_ade_m(pred, np.zeros((2, 3, 2)), valid, 2), [(3 * 1 + 4) / 4])
    assert math.isnan(min_fde_m(pred, np.zeros((2, 3, 2)), valid, 2))  # agent 1 invalid at the horizon


def test_joint_fde_is_mean_over_agents_and_min_over_samples() -> None:
    pred = np.zeros((2, 2, 3, 2))
    pred[0, 0, 2] = [1.0, 0.0]
    pred[0, 1, 2] = [0.0, 3.0]  # sample 0: (1 + 3) / 2 = 2
    pred[1, 0, 2] = [0.0, 5.0]  # sample 1: (5 + 0) / 2 = 2.5
    valid = np.ones((2, 3), bool)
    np.testing.assert_allclose(joint_fde_m(pred, np.zeros((2, 3, 2)), valid, 2), [2.0, 2.5])
    assert min_fde_m(pred, np.zeros((2, 3, 2)), valid, 2) == pytest.approx(2.0)
    assert min_ade_m(pred, np.zeros((2, 3, 2)), valid, 2) == pytest.approx(4 / 6)


# ------------------------------------------------------------------------------------------------
# Miss rate


@pytest.mark.parametrize(("speed_mps", "scale"), [(0.0, 0.5), (1.4, 0.5), (3.8, 0.625), (6.2, 0.75),
                                                  (11.0, 1.0), (25.0, 1.0)])
def test_speed_scale_breakpoints(speed_mps: float, scale: float) -> None:
    assert float(speed_scale(speed_mps)) == pytest.approx(scale)


def test_scaled_thresholds_per_horizon() -> None:
    config = MotionMetricsConfig()
    lateral, longitudinal = scaled_miss_thresholds_m(config, 0, np.array([0.0, 6.2, 11.0]))
    np.testing.assert_allclose(lateral, [0.5, 0.75, 1.0])
    np.testing.assert_allclose(longitudinal, [1.0, 1.5, 2.0])
    lateral, longitudinal = scaled_miss_thresholds_m(config, 2, np.array([20.0]))
    np.testing.assert_allclose([lateral[0], longitudinal[0]], [3.0, 6.0])
    lateral, longitudinal = scaled_miss_thresholds_m(config, 1, np.array([1.0]))
    np.testing.assert_allclose([lateral[0], longitudinal[0]], [0.9, 1.8])


def _one_step_hit(error_xy: tuple[float, float], heading_rad: float, speed_mps: float, horizon_index: int = 0) -> bool:
    """Hit at a single-step horizon for one agent whose prediction is off by `error_xy` (world frame)."""
    lateral_m, longitudinal_m = scaled_miss_thresholds_m(MotionMetricsConfig(), horizon_index, np.array([speed_mps]))
    hits = marginal_hits(np.array([[error_xy]]), np.zeros((1, 2)), np.array([heading_rad]), np.array([True]), 0,
                         lateral_m[0], longitudinal_m[0])
    assert hits is not None
    return bool(hits[0])


@pytest.mark.parametrize(("error_xy", "speed_mps", "hit"), [
    ((1.2, 0.0), 0.0, False),  # longitudinal 1.2 > 2.0 * 0.5
    ((1.2, 0.0), 6.2, True),  # 1.2 <= 2.0 * 0.75
    ((1.2, 0.0), 11.0, True),
    ((0.0, 0.6), 0.0, False),  # lateral 0.6 > 1.0 * 0.5
    ((0.0, 0.6), 6.2, True),  # 0.6 <= 0.75
    ((2.0, 0.0), 11.0, True),  # exactly on the threshold counts as a hit
    ((0.0, 1.01), 11.0, False),
])
def test_miss_thresholds_at_speed_breakpoints(error_xy: tuple[float, float], speed_mps: float, hit: bool) -> None:
    assert _one_step_hit(error_xy, 0.0, speed_mps) is hit


@pytest.mark.parametrize(("error_xy", "heading_rad", "hit"), [
    ((1.5, 0.0), 0.0, True),  # along the heading: longitudinal 1.5 <= 2.0
    ((1.5, 0.0), math.pi / 2, False),  # heading +y: the same error is lateral 1.5 > 1.0
    ((0.0, 1.5), math.pi / 2, True),  # along +y heading: longitudinal again
    ((0.0, 1.5), 0.0, False),
])
def test_miss_error_is_rotated_into_gt_heading(error_xy: tuple[float, float], heading_rad: float, hit: bool) -> None:
    assert _one_step_hit(error_xy, heading_rad, 11.0) is hit


def test_lateral_longitudinal_errors() -> None:
    lateral, longitudinal = lateral_longitudinal_errors_m(np.array([1.5, 0.0]), np.zeros(2), np.pi / 2)
    assert (float(lateral), float(longitudinal)) == pytest.approx((-1.5, 0.0), abs=1e-12)  # to the right


def test_joint_miss_when_one_agent_misses() -> None:
    gt = np.zeros((2, 1, 2))
    heading = np.zeros((2, 1))
    pred = np.zeros((2, 2, 1, 2))
    pred[0, 1, 0] = [0.0, 1.5]  # sample 0: agent 1 lateral 1.5 > 1.0
    pred[1, :, 0] = [[0.0, 0.9], [1.9, 0.0]]  # sample 1: both inside
    hits = joint_hits(pred, gt, heading, np.ones((2, 1), bool), 0, 1.0, 2.0)
    np.testing.assert_array_equal(hits, [False, True])
    assert joint_hits(pred, gt, heading, np.array([[True], [False]]), 0, 1.0, 2.0) is None


def test_joint_miss_uses_each_agents_own_speed_scale() -> None:
    config = MotionMetricsConfig()
    pred = np.zeros((1, 2, 1, 2))
    pred[0, :, 0, 0] = 1.5  # both agents 1.5 m ahead of the ground truth
    for speeds, hit in (([11.0, 11.0], True), ([0.0, 11.0], False), ([11.0, 0.0], False)):
        lateral_m, longitudinal_m = scaled_miss_thresholds_m(config, 0, np.array(speeds))
        hits = joint_hits(pred, np.zeros((2, 1, 2)), np.zeros((2, 1)), np.ones((2, 1), bool), 0,
                          lateral_m, longitudinal_m)
        assert bool(hits[0]) is hit, speeds


# ------------------------------------------------------------------------------------------------
# Overlap

Q = math.pi / 4
R2 = math.sqrt(2.0)


@pytest.mark.parametrize(("box_a", "box_b", "overlap"), [
    # (x, y, heading, length, width)
    ((0, 0, 0, 4, 1), (0, 0, math.pi / 2, 4, 1), True),  # a cross
    ((0, 0, Q, 4, 0.5), (0, 0, -Q, 4, 0.5), True),  # an X at 45 degrees
    ((0, 0, 0, 2, 2), (2, 0, 0, 2, 2), False),  # sharing an edge: touching is not overlapping
    ((0, 0, 0, 2, 2), (2.01, 0, 0, 2, 2), False),
    ((0, 0, 0, 2, 2), (1.99, 0, 0, 2, 2), True),
    ((0, 0, 0, 1, 1), (1, 1, Q, 1, 1), False),  # bounding boxes overlap, the diamond's edge passes the corner
    ((0, 0, 0, 1, 1), (0.8, 0.8, Q, 1, 1), True),  # diamond edge x + y = 1.6 - 0.707 < 1 reaches the corner
    ((0, 0, Q, 1, 1), (R2, 0, Q, 1, 1), False),  # two diamonds touching at a vertex
    ((0, 0, Q, 1, 1), (R2 - 0.01, 0, Q, 1, 1), True),
    ((0, 0, 0.3, 10, 10), (1, 1, 1.0, 1, 0.5), True),  # one inside the other
    ((0, 0, 0, 4, 2), (0, 1.4, math.pi, 4, 1), True),  # opposite headings, sides overlap by 0.1 m
])
def test_boxes_overlap(box_a: tuple[float, ...], box_b: tuple[float, ...], overlap: bool) -> None:
    xa, ya, ha, la, wa = box_a
    xb, yb, hb, lb, wb = box_b
    assert bool(boxes_overlap(np.array([xa, ya]), ha, la, wa, np.array([xb, yb]), hb, lb, wb)) is overlap
    assert bool(boxes_overlap(np.array([xb, yb]), hb, lb, wb, np.array([xa, ya]), ha, la, wa)) is overlap


def test_boxes_overlap_broadcasts() -> None:
    centers = np.array([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0]])  # (3, 2) against one 2 x 2 box at the origin
    got = boxes_overlap(centers[:, None], np.zeros((3, 1)), 2.0, 2.0, np.zeros((1, 2, 2)), np.zeros((1, 2)), 2.0, 2.0)
    np.testing.assert_array_equal(got, [[True, True], [True, True], [False, False]])


def test_headings_from_positions_keep_previous_on_tiny_steps() -> None:
    xy = np.array([[[0.0, 0.001], [1.0, 0.001], [1.0, 1.001], [1.0, 1.002], [0.0, 1.002]]])  # (1, 5, 2)
    got = headings_from_positions_rad(xy, np.zeros((1, 2)), np.array([0.7]), min_step_m=0.05)
    # step 0 is tiny: start heading; then +x, +y, tiny (keep +y), -x
    np.testing.assert_allclose(got, [[0.7, 0.0, math.pi / 2, math.pi / 2, math.pi]], atol=1e-9)


def _overlap_case(others_valid_at_2: bool = True, horizon_step: int = 4, agent_valid: bool = True) -> bool:
    """One agent driving +x at 1 m/step from x=1; a parked 2 x 2 object at x=3, valid at step 2 only."""
    xy = np.stack([np.arange(1.0, 6.0), np.zeros(5)], -1)[None]  # (1, 5, 2): x = 1..5
    heading = np.zeros((1, 5))
    others_valid = np.zeros((1, 5), bool)
    others_valid[0, 2] = others_valid_at_2
    agent_ok = np.ones((1, 5), bool)
    agent_ok[0, 2] = agent_valid
    others_xy = np.full((1, 5, 2), np.nan)  # invalid steps hold NaN padding
    others_xy[0, 2] = [3.0, 0.0]
    return bool(sample_overlaps(xy, heading, np.array([2.0]), np.array([1.0]), agent_ok, others_xy,
                                np.zeros((1, 5)), np.array([2.0]), np.array([2.0]), others_valid, horizon_step)[0])


@pytest.mark.parametrize(("kwargs", "overlap"), [
    ({}, True),
    ({"others_valid_at_2": False}, False),  # the object is not there at that step
    ({"horizon_step": 1}, False),  # the overlap happens after the horizon
    ({"agent_valid": False}, False),  # the agent's ground truth is invalid at that step
])
def test_sample_overlaps_other_objects(kwargs: dict, overlap: bool) -> None:
    assert _overlap_case(**kwargs) is overlap


def test_sample_overlaps_between_agents_of_one_sample() -> None:
    xy = np.array([[[0.0, 0.0], [1.0, 0.0]], [[0.0, 5.0], [1.0, 0.5]]])  # (M=2, T=2, 2): meet at step 1
    heading = np.zeros((2, 2))
    empty = dict(others_xy_m=np.zeros((0, 2, 2)), others_heading_rad=np.zeros((0, 2)),
                 others_length_m=np.zeros(0), others_width_m=np.zeros(0), others_valid=np.zeros((0, 2), bool))
    sizes = dict(length_m=np.array([2.0, 2.0]), width_m=np.array([1.0, 1.0]))
    np.testing.assert_array_equal(
        sample_overlaps(xy, heading, agent_valid=np.ones((2, 2), bool), horizon_step=1, **sizes, **empty), [True, True])
    np.testing.assert_array_equal(
        sample_overlaps(xy, heading, agent_valid=np.ones((2, 2), bool), horizon_step=0, **sizes, **empty),
        [False, False])


# ------------------------------------------------------------------------------------------------
# Trajectory types


def _track(end_xy: tuple[float, float], end_heading_rad: float, speed_mps: float = 10.0,
           start_heading_rad: float = 0.0, start_speed_mps: float | None = None) -> tuple[np.ndarray, ...]:
    """A 3-step track from the origin: start, a midpoint, the end (only first and last matter)."""
    xy = np.array([[0.0, 0.0], [end_xy[0] / 2, end_xy[1] / 2], end_xy])
    heading = np.array([start_heading_rad, 0.0, end_heading_rad])
    start_speed = speed_mps if start_speed_mps is None else start_speed_mps
    speed = np.array([start_speed, 0.0, speed_mps])
    return xy, heading, speed, np.ones(3, bool)


@pytest.mark.parametrize(("track", "expected"), [
    (_track((50.0, 1.0), 0.05), T.STRAIGHT),
    (_track((50.0, 6.0), 0.1), T.STRAIGHT_LEFT),
    (_track((50.0, -6.0), -0.1), T.STRAIGHT_RIGHT),
    (_track((20.0, 20.0), math.pi / 2), T.LEFT_TURN),
    (_track((20.0, -20.0), -math.pi / 2), T.RIGHT_TURN),
    (_track((-10.0, 8.0), 3.0), T.LEFT_U_TURN),
    (_track((-10.0, -8.0), -3.0), T.RIGHT_U_TURN),
    (_track((1.0, 8.0), math.pi), T.LEFT_TURN),  # turned around without going back 5 m: not a U-turn
    (_track((1.0, 0.2), 0.4, speed_mps=0.5, start_speed_mps=0.3), T.STATIONARY),
    (_track((6.0, 0.0), 0.0, speed_mps=1.0), T.STRAIGHT),  # slow but moved 6 m
    (_track((1.0, 0.0), 0.0, speed_mps=3.0), T.STRAIGHT),  # barely moved but fast
    (_track((-50.0, 0.5), -3.1, start_heading_rad=3.1), T.STRAIGHT),  # heading wraps across pi
])
def test_classify_trajectory(track: tuple[np.ndarray, ...], expected: TrajectoryType) -> None:
    assert classify_trajectory(*track) is expected


def test_classify_uses_last_valid_step() -> None:
    xy, heading, speed, valid = _track((20.0, 20.0), math.pi / 2)
    xy = np.vstack([xy, [[np.nan, np.nan]]])  # an invalid, NaN-padded last step
    heading, speed, valid = np.append(heading, np.nan), np.append(speed, np.nan), np.append(valid, False)
    assert classify_trajectory(xy, heading, speed, valid) is T.LEFT_TURN
    with pytest.raises(ScenarioError, match="valid"):
        classify_trajectory(xy, heading, speed, np.zeros(4, bool))


def test_map_buckets_merge_right_u_turn() -> None:
    assert map_bucket(T.RIGHT_U_TURN) is T.RIGHT_TURN
    assert map_bucket(T.LEFT_U_TURN) is T.LEFT_U_TURN
    assert len(MAP_BUCKETS) == 7 and T.RIGHT_U_TURN not in MAP_BUCKETS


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


def test_map_on_hand_made_scenes() -> None:
    # Straight bucket, two scenes. Scene A: hits at scores 0.8 and 0.3 -> TP 0.8, the 0.3 hit is a FP.
    # Scene B: one hit at 0.1. Pooled ranking: .9 F, .8 T, .7 F, .6 F, .3 F, .1 T; precision at the
    # TPs 1/2 and 2/6; envelope 1/2 and 1/3 -> AP = 0.5 * 1/2 + 0.5 * 1/3 = 5/12.
    # Without the greedy rule the 0.3 hit would be a TP and AP would be 0.5 * 0.5 + 0.5 * 0.4 = 0.45.
    buckets = [T.STRAIGHT, T.STRAIGHT, T.RIGHT_U_TURN]
    scores = [np.array([0.9, 0.8, 0.3]), np.array([0.7, 0.6, 0.1]), np.array([0.2, 0.4])]
    hits = [np.array([False, True, True]), np.array([False, False, True]), np.array([False, True])]
    mean_ap, per_bucket = mean_average_precision(buckets, scores, hits)
    assert per_bucket == {T.STRAIGHT: pytest.approx(5 / 12), T.RIGHT_TURN: pytest.approx(1.0)}
    assert mean_ap == pytest.approx((5 / 12 + 1.0) / 2)
    assert math.isnan(mean_average_precision([], [], [])[0])


# ------------------------------------------------------------------------------------------------
# Scenes and the accumulator

STEPS = 80


def _straight_scene(offset_xy: list[tuple[float, float]], scores: list[float], invalid_steps: tuple[int, ...] = (),
                    parked_at_step: int | None = None) -> MotionScene:
    """A marginal scene: ground truth along +x at 10 m/s from the origin; sample k = gt + offset_xy[k]."""
    t = np.arange(1, STEPS + 1) * 0.1
    gt = np.stack([10.0 * t, np.zeros(STEPS)], -1)  # (T, 2)
    pred = gt[None] + np.array(offset_xy)[:, None]  # (K, T, 2)
    valid = np.ones(STEPS, bool)
    valid[list(invalid_steps)] = False
    others: dict[str, np.ndarray] = {}
    if parked_at_step is not None:  # a parked car where the agent is at that step, valid only then
        others_valid = np.zeros((1, STEPS), bool)
        others_valid[0, parked_at_step] = True
        others = dict(others_xy_m=np.broadcast_to(gt[parked_at_step], (1, STEPS, 2)).copy(),
                      others_heading_rad=np.zeros((1, STEPS)), others_length_m=np.array([4.5]),
                      others_width_m=np.array([2.0]), others_valid=others_valid)
    return marginal_scene(pred, np.array(scores), gt, np.zeros(STEPS), np.full(STEPS, 10.0), valid, np.zeros(2),
                          0.0, 10.0, 4.5, 2.0, **others)


def test_accumulator_summary_by_hand() -> None:
    # Speed 10 m/s: scale 0.5 + 0.5 * 8.6 / 9.6 = 0.948; 3 s lateral threshold 0.948 m.
    # Scene A: sample 0 is 0.5 m to the left (hit at every horizon), sample 1 is 5 m ahead (miss);
    #   the more likely sample 1 misses -> ranked F, T: AP 0.5. Its best sample has nothing to overlap.
    # Scene B: exact, but ground truth invalid at step 29 (3 s) and a parked car at step 60 (8 s).
    acc = MotionMetricsAccumulator()
    acc.add(_straight_scene([(0.0, 0.5), (5.0, 0.0)], [0.2, 0.8]))
    acc.add(_straight_scene([(0.0, 0.0)], [0.0], invalid_steps=(29,), parked_at_step=60))
    summary = acc.summary()
    assert set(summary) == {3.0, 5.0, 8.0}
    assert summary[3.0] == pytest.approx({"minADE": 0.25, "minFDE": 0.5, "MR": 0.0, "OR": 0.0, "mAP": 0.5,
                                          "num_scenes": 1.0})
    # 5 s: both scenes; pooled straight bucket: .8 F, .2 T, .0 T -> envelope 2/3 at recall .5 and 1.
    assert summary[5.0] == pytest.approx({"minADE": 0.25, "minFDE": 0.25, "MR": 0.0, "OR": 0.0, "mAP": 2 / 3,
                                          "num_scenes": 2.0})
    # 8 s: A's 5 m-ahead sample now hits too (longitudinal threshold 6.0 * 0.948 = 5.69 m), so A's
    # top sample is its TP and its 0.2 hit a FP: .8 T, .2 F, .0 T -> AP 0.5 * 1 + 0.5 * 2/3 = 5/6.
    assert summary[8.0] == pytest.approx({"minADE": 0.25, "minFDE": 0.25, "MR": 0.0, "OR": 0.5, "mAP": 5 / 6,
                                          "num_scenes": 2.0})
    flat = acc.flat_summary()
    assert flat["mAP@5s"] == pytest.approx(2 / 3) and flat["num_scenes@3s"] == 1.0 and len(flat) == 18
    assert acc.average_precision_by_bucket(3.0) == {T.STRAIGHT: pytest.approx(0.5)}
    assert len(acc) == 2
    acc.reset()
    assert math.isnan(acc.summary()[8.0]["minADE"])


def test_miss_rate_counts_scenes_without_a_hit() -> None:
    acc = MotionMetricsAccumulator()
    acc.add(_straight_scene([(0.0, 1.2), (0.0, -1.2)], [0.5, 0.5]))  # 1.2 m lateral: miss at 3 s, hit at 5 s
    acc.add(_straight_scene([(0.0, 0.0)], [1.0]))
    summary = acc.summary()
    assert summary[3.0]["MR"] == pytest.approx(0.5)
    assert summary[5.0]["MR"] == pytest.approx(0.0)


def test_overlap_uses_the_most_likely_sample() -> None:
    low_overlaps = evaluate_scene(_straight_scene([(0.0, 0.0), (0.0, 10.0)], [0.1, 0.9], parked_at_step=60),
                                  MotionMetricsConfig())
    high_overlaps = evaluate_scene(_straight_scene([(0.0, 0.0), (0.0, 10.0)], [0.9, 0.1], parked_at_step=60),
                                   MotionMetricsConfig())
    assert [h.overlap for h in low_overlaps.horizons] == [False, False, False]
    assert [h.overlap for h in high_overlaps.horizons] == [False, False, True]


def test_joint_scene_is_bucketed_by_its_first_agent() -> None:
    t = np.arange(1, STEPS + 1) * 0.1
    straight = np.stack([10.0 * t, np.zeros(STEPS)], -1)  # (T, 2)
    angle = t / 8.0 * (math.pi / 2)  # a quarter circle of radius 20 m, turning left
    left = np.stack([20.0 * np.sin(angle), 20.0 * (1 - np.cos(angle))], -1)
    for first, second, bucket in ((left, straight, T.LEFT_TURN), (straight, left, T.STRAIGHT)):
        gt = np.stack([first, second])  # (M=2, T, 2)
        heading = np.stack([angle if first is left else np.zeros(STEPS), angle if second is left else np.zeros(STEPS)])
        scene = MotionScene(pred_xy_m=gt[None], scores=np.zeros(1), gt_xy_m=gt, gt_heading_rad=heading,
                            gt_speed_mps=np.full((2, STEPS), 8.0), gt_valid=np.ones((2, STEPS), bool),
                            current_xy_m=np.array([[0.0, 0.0], [0.0, -30.0]]), current_heading_rad=np.zeros(2),
                            current_speed_mps=np.full(2, 8.0), length_m=np.full(2, 4.5), width_m=np.full(2, 2.0))
        result = evaluate_scene(scene, MotionMetricsConfig())
        assert result.bucket is bucket
        assert all(h.miss is False and h.min_fde_m == 0.0 for h in result.horizons)


# ------------------------------------------------------------------------------------------------
# Malformed inputs


def _scene_kwargs() -> dict[str, np.ndarray]:
    return dict(pred_xy_m=np.zeros((6, 2, 80, 2)), scores=np.zeros(6), gt_xy_m=np.zeros((2, 80, 2)),
                gt_heading_rad=np.zeros((2, 80)), gt_speed_mps=np.zeros((2, 80)), gt_valid=np.ones((2, 80), bool),
                current_xy_m=np.zeros((2, 2)), current_heading_rad=np.zeros(2), current_speed_mps=np.zeros(2),
                length_m=np.ones(2), width_m=np.ones(2))


@pytest.mark.parametrize(("field", "value", "message"), [
    ("pred_xy_m", np.zeros((6, 80, 2)), r"pred_xy_m: expected shape \(K, M, T, 2\)"),
    ("gt_xy_m", np.zeros((2, 79, 2)), r"gt_xy_m: expected shape \(M, T, 2\) = \(2, 80, 2\)"),
    ("scores", np.zeros(5), r"scores: expected shape \(K,\)"),
    ("gt_valid", np.ones((2, 80)), "gt_valid: expected a bool array"),
    ("length_m", np.array([1.0, 0.0]), "length_m: box sizes must be positive"),
    ("pred_xy_m", np.full((6, 2, 80, 2), np.nan), "pred_xy_m: non-finite"),
])
def test_malformed_scene_names_the_field(field: str, value: np.ndarray, message: str) -> None:
    kwargs = _scene_kwargs()
    kwargs[field] = value
    with pytest.raises(ScenarioError, match=message):
        MotionScene(**kwargs)


def test_nan_allowed_only_at_invalid_gt_steps() -> None:
    kwargs = _scene_kwargs()
    kwargs["gt_xy_m"] = kwargs["gt_xy_m"].copy()
    kwargs["gt_xy_m"][1, 40] = np.nan
    with pytest.raises(ScenarioError, match=r"gt_xy_m: non-finite value at index \(1, 40, 0\)"):
        MotionScene(**kwargs)
    kwargs["gt_valid"] = kwargs["gt_valid"].copy()
    kwargs["gt_valid"][1, 40] = False
    MotionScene(**kwargs)


def test_partial_others_and_short_futures_are_errors() -> None:
    kwargs = _scene_kwargs()
    with pytest.raises(ScenarioError, match="others_heading_rad"):
        MotionScene(**kwargs, others_xy_m=np.zeros((1, 80, 2)))
    short = {**kwargs, "pred_xy_m": np.zeros((6, 2, 50, 2)), "gt_xy_m": np.zeros((2, 50, 2)),
             "gt_heading_rad": np.zeros((2, 50)), "gt_speed_mps": np.zeros((2, 50)), "gt_valid": np.ones((2, 50), bool)}
    with pytest.raises(ScenarioError, match="needs 80 future steps"):
        evaluate_scene(MotionScene(**short), MotionMetricsConfig())
    with pytest.raises(ScenarioError, match=r"pred_xy_m: expected shape \(K, T, 2\)"):
        marginal_scene(np.zeros((6, 1, 80, 2)), np.zeros(6), np.zeros((80, 2)), np.zeros(80), np.zeros(80),
                       np.ones(80, bool), np.zeros(2), 0.0, 0.0, 1.0, 1.0)
