"""Hand-computed checks of the WOMD motion metrics (m2i_sim.metrics.motion, .trajectory_type).

The tests marked "Decision N" pin the nine points where the official op (waymo-open-dataset 1.6.7)
defines something a reasonable implementation could do otherwise (issue 13): each scene is small
enough to work out on paper, the number is in a comment, and the test fails if the definition drifts.
Decisions 2 and 6 to 9 (the overlap rate) are in test_motion_overlap.py, 1, 3 and 4 (trajectory types
and mAP) in test_motion_map.py; both build their scenes with the tiny-scene builders at the end of this file.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.metrics.motion import (MotionMetricsAccumulator, MotionMetricsConfig, MotionScene, evaluate_scene,
                                    ground_truth_rows, horizon_step_index, joint_ade_m, joint_fde_m, joint_hits,
                                    lateral_longitudinal_errors_m, marginal_scene, min_ade_m, min_fde_m, speed_scale)
from m2i_sim.metrics.trajectory_type import TrajectoryType

T = TrajectoryType
# A tiny evaluation for hand-made scenes: 1 s steps, horizons at 2 s and 4 s (steps 1 and 3).
TINY = MotionMetricsConfig(dt_s=1.0, track_dt_s=1.0, horizons_s=(2.0, 4.0), lateral_miss_threshold_m=(1.0, 1.0),
                           longitudinal_miss_threshold_m=(2.0, 2.0))


# ------------------------------------------------------------------------------------------------
# Horizons and configurations


@pytest.mark.parametrize(("horizon_s", "dt_s", "index"), [(3.0, 0.1, 29), (5.0, 0.1, 49), (8.0, 0.1, 79),
                                                          (3.0, 0.5, 5), (8.0, 0.5, 15)])
def test_horizon_step_index(horizon_s: float, dt_s: float, index: int) -> None:
    assert horizon_step_index(horizon_s, dt_s) == index


def test_the_two_womd_configs() -> None:
    ten, two = MotionMetricsConfig.womd_10hz(), MotionMetricsConfig.womd_2hz()
    assert ten == MotionMetricsConfig() and ten.horizon_steps == (29, 49, 79)
    assert ten.track_steps_per_prediction_step == 1
    assert two.horizon_steps == (5, 9, 15) and two.track_steps_per_prediction_step == 5
    assert two.max_predictions == 6 and not two.overlap_valid_steps_only


def test_config_checks_its_fields() -> None:
    with pytest.raises(SpecError, match="horizons_s"):
        horizon_step_index(0.25, 0.1)
    with pytest.raises(SpecError, match="lateral_miss_threshold_m"):
        MotionMetricsConfig(horizons_s=(3.0, 5.0), lateral_miss_threshold_m=(1.0,))
    with pytest.raises(SpecError, match="dt_s"):
        MotionMetricsConfig(dt_s=0.0)
    with pytest.raises(SpecError, match="dt_s: 0.25 s is not a whole number of track_dt_s"):
        MotionMetricsConfig(dt_s=0.25, horizons_s=(3.0, 5.0, 8.0))
    with pytest.raises(SpecError, match="max_predictions"):
        MotionMetricsConfig(max_predictions=0)


def _bare_scene(num_steps: int, num_gt_steps: int) -> MotionScene:
    return MotionScene(pred_xy_m=np.zeros((1, 1, num_steps, 2)), scores=np.ones(1),
                       gt_xy_m=np.zeros((1, num_gt_steps, 2)), gt_heading_rad=np.zeros((1, num_gt_steps)),
                       gt_speed_mps=np.zeros((1, num_gt_steps)), gt_valid=np.ones((1, num_gt_steps), bool),
                       current_xy_m=np.zeros((1, 2)), current_heading_rad=np.zeros(1), current_speed_mps=np.zeros(1),
                       length_m=np.ones(1), width_m=np.ones(1))


def test_ground_truth_rows_at_either_rate() -> None:
    two = MotionMetricsConfig.womd_2hz()
    # 2 Hz predicted step s lies (s + 1) * 0.5 s ahead: 10 Hz row (s + 1) * 5 - 1
    np.testing.assert_array_equal(ground_truth_rows(_bare_scene(16, 80), two), np.arange(1, 17) * 5 - 1)
    np.testing.assert_array_equal(ground_truth_rows(_bare_scene(16, 16), two), np.arange(16))
    np.testing.assert_array_equal(ground_truth_rows(_bare_scene(80, 80), MotionMetricsConfig()), np.arange(80))
    with pytest.raises(ScenarioError, match=r"gt_xy_m: expected 80 ground-truth steps .* or 16 .* got 40"):
        ground_truth_rows(_bare_scene(16, 40), two)


# ------------------------------------------------------------------------------------------------
# minADE / minFDE

# One agent, three steps, ground truth at the origin. Sample 0 is off by (3, 4) = 5 m at every step;
# sample 1 is exact, then off by (6, 8) = 10 m at step 2.
PRED_1 = np.array([[[3.0, 4.0], [3.0, 4.0], [3.0, 4.0]],
                   [[0.0, 0.0], [0.0, 0.0], [6.0, 8.0]]])[:, None]  # (K=2, M=1, T=3, 2)
GT_1 = np.zeros((1, 3, 2))


@pytest.mark.parametrize(("horizon_step", "valid", "ade", "fde"), [
    (2, [True, True, True], 10 / 3, 5.0),  # ADE 5 vs 10/3; FDE 5 vs 10: different samples win
    (1, [True, True, True], 0.0, 0.0),  # sample 1 exact up to step 1
    (2, [True, False, True], 5.0, 5.0),  # step 1 masked: sample 1 ADE (0 + 10) / 2
    (2, [True, True, False], 0.0, math.nan),  # horizon step invalid: no FDE, ADE over steps 0-1
    (2, [False, False, False], math.nan, math.nan),
])
def test_min_ade_fde_one_agent(horizon_step: int, valid: list[bool], ade: float, fde: float) -> None:
    gt = GT_1.copy()
    gt[:, ~np.array(valid)] = np.nan  # padding at invalid steps must not leak
    mask = np.array([valid])
    got = [min_ade_m(PRED_1, gt, mask, horizon_step), min_fde_m(PRED_1, gt, mask, horizon_step)]
    np.testing.assert_allclose(got, [ade, fde], equal_nan=True)


def test_decision_5_joint_ade_averages_each_agents_own_ade() -> None:
    # Agent 0 is 1 m off at all 4 steps; agent 1 is 4 m off, valid only at step 0.
    # Op: mean over agents of their own ADEs, (1 + 4) / 2 = 2.5 (pooling the 5 agent-steps would give 8 / 5 = 1.6).
    pred = np.zeros((1, 2, 4, 2))
    pred[0, 0, :, 0] = 1.0
    pred[0, 1, :, 1] = 4.0
    valid = np.array([[True] * 4, [True, False, False, False]])
    np.testing.assert_allclose(joint_ade_m(pred, np.zeros((2, 4, 2)), valid, 3), [2.5])
    # Agent 1 valid only at step 3: up to step 1 it has no valid step, so the scene has no minADE there.
    late = np.array([[True] * 4, [False, False, False, True]])
    assert math.isnan(min_ade_m(pred, np.zeros((2, 4, 2)), late, 1))
    assert min_ade_m(pred, np.zeros((2, 4, 2)), late, 3) == pytest.approx(2.5)
    assert math.isnan(min_fde_m(pred, np.zeros((2, 4, 2)), valid, 3))  # agent 1 invalid at the horizon


def test_decision_5_scene_without_a_valid_agent_step_is_left_out_of_min_ade() -> None:
    # Scene 1: one agent 1 m off at every step. Scene 2: two agents, the second one invalid at steps 0-1:
    # at 2 s (step 1) scene 2 is left out (minADE 1.0 from scene 1 alone); at 4 s it counts: agent 0
    # exact (ADE 0), agent 1 3 m off at step 3 of its valid steps 2-3 (ADE 1.5), so (0 + 1.5) / 2 = 0.75,
    # and the mean over scenes is (1 + 0.75) / 2 = 0.875.
    acc = MotionMetricsAccumulator(TINY)
    acc.add(_line_scene(pred_offset_m=(0.0, 1.0)))
    gt = np.stack([_line(0.0), _line(20.0)])  # (2, 4, 2)
    pred = gt[None].copy()
    pred[0, 1, 3, 0] += 3.0
    valid = np.array([[True] * 4, [False, False, True, True]])
    acc.add(_scene(pred, gt, valid=valid))
    assert acc.summary()[2.0]["minADE"] == pytest.approx(1.0)
    assert acc.summary()[4.0]["minADE"] == pytest.approx(0.875)


def test_joint_fde_is_mean_over_agents_and_min_over_samples() -> None:
    pred = np.zeros((2, 2, 3, 2))
    pred[0, 0, 2] = [1.0, 0.0]
    pred[0, 1, 2] = [0.0, 3.0]  # sample 0: (1 + 3) / 2 = 2
    pred[1, 0, 2] = [0.0, 5.0]  # sample 1: (5 + 0) / 2 = 2.5
    valid = np.ones((2, 3), bool)
    np.testing.assert_allclose(joint_fde_m(pred, np.zeros((2, 3, 2)), valid, 2), [2.0, 2.5])
    assert min_fde_m(pred, np.zeros((2, 3, 2)), valid, 2) == pytest.approx(2.0)
    # ADE of sample 0: agent 0 1/3, agent 1 3/3 -> 2/3
    assert min_ade_m(pred, np.zeros((2, 3, 2)), valid, 2) == pytest.approx(2 / 3)


def test_only_the_first_max_predictions_samples_count() -> None:
    # Seven samples: the first six are 10 m ahead, the seventh exact; the op reads six: minFDE 10.
    gt = _line(0.0)
    pred = np.stack([gt + [10.0, 0.0]] * 6 + [gt])[:, None]  # (7, 1, 4, 2)
    result = evaluate_scene(_scene(pred, gt[None], scores=np.ones(7)), TINY)
    assert result.horizons[1].min_fde_m == pytest.approx(10.0) and result.scores.shape == (6,)
    wider = dataclasses.replace(TINY, max_predictions=7)
    assert evaluate_scene(_scene(pred, gt[None], scores=np.ones(7)), wider).horizons[1].min_fde_m == 0.0


def test_2hz_errors_are_read_at_the_2hz_steps() -> None:
    # 2 Hz: predicted step s is 10 Hz row (s + 1) * 5 - 1. The ground truth sits at the origin; the
    # rows between the 2 Hz ones hold 1000 m, never read. The prediction is s + 1 metres off at
    # step s, so at 3 s (step 5) ADE = mean(1..6) = 3.5 and FDE = 6.
    gt = np.full((1, 80, 2), 1000.0)
    gt[0, 4::5] = 0.0
    pred = np.zeros((1, 1, 16, 2))
    pred[0, 0, :, 0] = np.arange(1, 17)
    scene = MotionScene(pred_xy_m=pred, scores=np.ones(1), gt_xy_m=gt, gt_heading_rad=np.zeros((1, 80)),
                        gt_speed_mps=np.full((1, 80), 10.0), gt_valid=np.ones((1, 80), bool),
                        current_xy_m=np.zeros((1, 2)), current_heading_rad=np.zeros(1),
                        current_speed_mps=np.full(1, 10.0), length_m=np.ones(1), width_m=np.ones(1))
    first = evaluate_scene(scene, MotionMetricsConfig.womd_2hz()).horizons[0]
    assert (first.horizon_s, first.min_ade_m, first.min_fde_m) == (3.0, pytest.approx(3.5), pytest.approx(6.0))


# ------------------------------------------------------------------------------------------------
# Miss rate


@pytest.mark.parametrize(("speed_mps", "scale"), [(0.0, 0.5), (1.4, 0.5), (3.8, 0.625), (6.2, 0.75),
                                                  (11.0, 1.0), (25.0, 1.0)])
def test_speed_scale_breakpoints(speed_mps: float, scale: float) -> None:
    assert float(speed_scale(speed_mps)) == pytest.approx(scale, abs=1e-6)


def _one_step_hit(error_xy: tuple[float, float], heading_rad: float, speed_mps: float, horizon_index: int = 0) -> bool:
    """Hit at a single-step horizon for one agent whose prediction is off by `error_xy` (world frame)."""
    config = MotionMetricsConfig()
    hits = joint_hits(np.array([[[error_xy]]]), np.zeros((1, 1, 2)), np.array([[heading_rad]]),
                      np.array([[True]]), 0, config.lateral_miss_threshold_m[horizon_index],
                      config.longitudinal_miss_threshold_m[horizon_index], speed_scale(np.array([speed_mps])))
    assert hits is not None
    return bool(hits[0])


@pytest.mark.parametrize(("error_xy", "speed_mps", "hit"), [
    ((1.2, 0.0), 0.0, False),  # longitudinal 1.2 / 0.5 = 2.4 > 2.0
    ((1.2, 0.0), 6.2, True),  # 1.2 / 0.75 = 1.6 <= 2.0
    ((1.2, 0.0), 11.0, True),
    ((0.0, 0.6), 0.0, False),  # lateral 0.6 / 0.5 = 1.2 > 1.0
    ((0.0, 0.6), 6.2, True),  # 0.6 / 0.75 = 0.8 <= 1.0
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
    lateral, longitudinal = lateral_longitudinal_errors_m(np.array([1.5, 0.0]), np.pi / 2)
    assert (float(lateral), float(longitudinal)) == pytest.approx((-1.5, 0.0), abs=1e-12)  # to the right


def test_joint_miss_when_one_agent_misses_and_each_agent_has_its_own_scale() -> None:
    gt, heading = np.zeros((2, 1, 2)), np.zeros((2, 1))
    pred = np.zeros((2, 2, 1, 2))
    pred[0, 1, 0] = [0.0, 1.5]  # sample 0: agent 1 lateral 1.5 > 1.0
    pred[1, :, 0] = [[0.0, 0.9], [1.9, 0.0]]  # sample 1: both inside
    np.testing.assert_array_equal(joint_hits(pred, gt, heading, np.ones((2, 1), bool), 0, 1.0, 2.0), [False, True])
    assert joint_hits(pred, gt, heading, np.array([[True], [False]]), 0, 1.0, 2.0) is None
    ahead = np.zeros((1, 2, 1, 2))
    ahead[0, :, 0, 0] = 1.5  # both 1.5 m ahead: a hit at scale 1 (1.5 <= 2), a miss at 0.5 (3 > 2)
    for scales, hit in (([1.0, 1.0], True), ([0.5, 1.0], False), ([1.0, 0.5], False)):
        assert bool(joint_hits(ahead, gt, heading, np.ones((2, 1), bool), 0, 1.0, 2.0, np.array(scales))[0]) is hit


# ------------------------------------------------------------------------------------------------
# Scenes and the accumulator at 10 Hz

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
    if parked_at_step is not None:  # a car where the agent is at that step: valid now and then only
        others_valid = np.zeros((1, STEPS), bool)
        others_valid[0, parked_at_step] = True
        others = dict(others_xy_m=np.broadcast_to(gt[parked_at_step], (1, STEPS, 2)).copy(),
                      others_heading_rad=np.zeros((1, STEPS)), others_length_m=np.array([4.5]),
                      others_width_m=np.array([2.0]), others_valid=others_valid, others_current_valid=np.ones(1, bool))
    return marginal_scene(pred, np.array(scores), gt, np.zeros(STEPS), np.full(STEPS, 10.0), valid, np.zeros(2),
                          0.0, 10.0, 4.5, 2.0, **others)


def test_accumulator_summary_by_hand() -> None:
    # Speed 10 m/s: scale 0.5 + 0.5 * 8.6 / 9.6 = 0.948; 3 s lateral threshold 0.948 m.
    # Scene A: sample 0 is 0.5 m to the left (hit at every horizon), sample 1 is 5 m ahead (miss);
    #   the more likely sample 1 misses -> ranked F, T: AP 0.5. Its tested sample has nothing to overlap.
    # Scene B: exact, but ground truth invalid at step 29 (3 s) and a parked car at step 60 (8 s).
    acc = MotionMetricsAccumulator()
    acc.add(_straight_scene([(0.0, 0.5), (5.0, 0.0)], [0.2, 0.8]))
    acc.add(_straight_scene([(0.0, 0.0)], [1.0], invalid_steps=(29,), parked_at_step=60))
    summary = acc.summary()
    assert set(summary) == {3.0, 5.0, 8.0}
    assert summary[3.0] == pytest.approx({"minADE": 0.25, "minFDE": 0.5, "MR": 0.0, "OR": 0.0, "mAP": 0.5,
                                          "num_scenes": 1.0})
    # 5 s: both scenes; pooled straight bucket: 1.0 T, .8 F, .2 T -> precision 1, 1/2, 2/3 -> AP 1/2 + 1/2 * 2/3.
    assert summary[5.0] == pytest.approx({"minADE": 0.25, "minFDE": 0.25, "MR": 0.0, "OR": 0.0, "mAP": 5 / 6,
                                          "num_scenes": 2.0})
    # 8 s: A's 5 m-ahead sample now hits too (longitudinal threshold 6.0 * 0.948 = 5.69 m), so A's
    # top sample is its TP and its 0.2 hit a FP: 1.0 T, .8 T, .2 F -> AP 1.
    assert summary[8.0] == pytest.approx({"minADE": 0.25, "minFDE": 0.25, "MR": 0.0, "OR": 0.5, "mAP": 1.0,
                                          "num_scenes": 2.0})
    flat = acc.flat_summary()
    assert flat["mAP@5s"] == pytest.approx(5 / 6) and flat["num_scenes@3s"] == 1.0 and len(flat) == 18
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
    low = evaluate_scene(_straight_scene([(0.0, 0.0), (0.0, 10.0)], [0.1, 0.9], parked_at_step=60),
                         MotionMetricsConfig())
    high = evaluate_scene(_straight_scene([(0.0, 0.0), (0.0, 10.0)], [0.9, 0.1], parked_at_step=60),
                          MotionMetricsConfig())
    assert [h.overlap for h in low.horizons] == [False, False, False]
    assert [h.overlap for h in high.horizons] == [False, False, True]


def test_add_result_checks_horizons() -> None:
    acc = MotionMetricsAccumulator()
    with pytest.raises(SpecError, match="result.horizons"):
        acc.add_result(evaluate_scene(_line_scene(), TINY))


# ------------------------------------------------------------------------------------------------
# Malformed inputs


def _scene_kwargs() -> dict[str, np.ndarray]:
    return dict(pred_xy_m=np.zeros((6, 2, 80, 2)), scores=np.zeros(6), gt_xy_m=np.zeros((2, 80, 2)),
                gt_heading_rad=np.zeros((2, 80)), gt_speed_mps=np.zeros((2, 80)), gt_valid=np.ones((2, 80), bool),
                current_xy_m=np.zeros((2, 2)), current_heading_rad=np.zeros(2), current_speed_mps=np.zeros(2),
                length_m=np.ones(2), width_m=np.ones(2))


@pytest.mark.parametrize(("field", "value", "message"), [
    ("pred_xy_m", np.zeros((6, 80, 2)), r"pred_xy_m: expected shape \(K, M, TP, 2\)"),
    ("gt_heading_rad", np.zeros((2, 79)), r"gt_heading_rad: expected shape \(M, T\) = \(2, 80\)"),
    ("scores", np.zeros(5), r"scores: expected shape \(K,\)"),
    ("gt_valid", np.ones((2, 80)), "gt_valid: expected a bool array"),
    ("length_m", np.array([1.0, 0.0]), "length_m: box sizes must be positive"),
    ("width_m", np.full((2, 80), -1.0), r"width_m: box sizes must be positive .* at index \(0, 0\)"),
    ("current_valid", np.ones(2), "current_valid: expected a bool array"),
    ("pred_xy_m", np.full((6, 2, 80, 2), np.nan), "pred_xy_m: non-finite"),
])
def test_malformed_scene_names_the_field(field: str, value: np.ndarray, message: str) -> None:
    kwargs = _scene_kwargs()
    kwargs[field] = value
    with pytest.raises(ScenarioError, match=message):
        MotionScene(**kwargs)


def test_nan_and_padding_allowed_only_at_invalid_gt_steps() -> None:
    kwargs = _scene_kwargs()
    kwargs["gt_xy_m"] = kwargs["gt_xy_m"].copy()
    kwargs["gt_xy_m"][1, 40] = np.nan
    with pytest.raises(ScenarioError, match=r"gt_xy_m: non-finite value at index \(1, 40, 0\)"):
        MotionScene(**kwargs)
    kwargs["gt_valid"] = kwargs["gt_valid"].copy()
    kwargs["gt_valid"][1, 40] = False
    kwargs["width_m"] = np.ones((2, 80))
    kwargs["width_m"][1, 40] = -1.0  # tf.Example padding at the invalid step
    assert MotionScene(**kwargs).width_m.shape == (2, 80)


def test_partial_others_and_short_futures_are_errors() -> None:
    kwargs = _scene_kwargs()
    with pytest.raises(ScenarioError, match="others_heading_rad"):
        MotionScene(**kwargs, others_xy_m=np.zeros((1, 80, 2)))
    others = _parked((0.0, 0.0), num_steps=80)
    del others["others_current_valid"]
    with pytest.raises(ScenarioError, match="others_current_valid: give all others_"):
        MotionScene(**kwargs, **others)
    short = {**kwargs, "pred_xy_m": np.zeros((6, 2, 50, 2)), "gt_xy_m": np.zeros((2, 50, 2)),
             "gt_heading_rad": np.zeros((2, 50)), "gt_speed_mps": np.zeros((2, 50)), "gt_valid": np.ones((2, 50), bool)}
    with pytest.raises(ScenarioError, match="needs 80 predicted steps"):
        evaluate_scene(MotionScene(**short), MotionMetricsConfig())
    with pytest.raises(ScenarioError, match=r"pred_xy_m: expected shape \(K, TP, 2\)"):
        marginal_scene(np.zeros((6, 1, 80, 2)), np.zeros(6), np.zeros((80, 2)), np.zeros(80), np.zeros(80),
                       np.ones(80, bool), np.zeros(2), 0.0, 0.0, 1.0, 1.0)


# ------------------------------------------------------------------------------------------------
# Tiny-scene builders (TINY: 4 steps of 1 s)


def _line(y_m: float) -> np.ndarray:
    """Four positions along +x at 5 m per step from x = 5 (the current position is the origin's x), at y_m."""
    return np.stack([5.0 * np.arange(1, 5), np.full(4, y_m)], -1)  # (4, 2)


def _parked(xy_m: tuple[float, float], num_steps: int, size: tuple[float, float] = (4.0, 2.0),
            current_valid: bool = True) -> dict[str, np.ndarray]:
    """others_* for one parked object, valid at every future step."""
    return dict(others_xy_m=np.broadcast_to(xy_m, (1, num_steps, 2)).copy(),
                others_heading_rad=np.zeros((1, num_steps)),
                others_length_m=np.array([size[0]]), others_width_m=np.array([size[1]]),
                others_valid=np.ones((1, num_steps), bool), others_current_valid=np.array([current_valid]))


def _scene(pred: np.ndarray, gt: np.ndarray, *, scores: np.ndarray | None = None, valid: np.ndarray | None = None,
           heading: np.ndarray | None = None, length: float | np.ndarray = 4.0, width: float | np.ndarray = 2.0,
           current_xy: np.ndarray | None = None, current_valid: np.ndarray | None = None,
           others: dict[str, np.ndarray] | None = None) -> MotionScene:
    """A scene of M agents from pred (K, M, T, 2) and gt (M, T, 2), heading +x at 5 m/s unless told."""
    num_agents, num_steps = gt.shape[:2]
    return MotionScene(
        pred_xy_m=pred, scores=np.ones(pred.shape[0]) if scores is None else scores, gt_xy_m=gt,
        gt_heading_rad=np.zeros((num_agents, num_steps)) if heading is None else heading,
        gt_speed_mps=np.full((num_agents, num_steps), 5.0),
        gt_valid=np.ones((num_agents, num_steps), bool) if valid is None else valid,
        current_xy_m=np.column_stack([np.zeros(num_agents), gt[:, 0, 1]]) if current_xy is None else current_xy,
        current_heading_rad=np.zeros(num_agents), current_speed_mps=np.full(num_agents, 5.0),
        length_m=np.broadcast_to(length, (num_agents,) + np.shape(length)).copy(),
        width_m=np.broadcast_to(width, (num_agents,) + np.shape(width)).copy(),
        current_valid=current_valid, **(others or {}))


def _line_scene(pred_offset_m: tuple[float, float] = (0.0, 0.0), scores: np.ndarray | None = None,
                valid: np.ndarray | None = None, length: float | np.ndarray = 4.0, width: float | np.ndarray = 2.0,
                others: dict[str, np.ndarray] | None = None) -> MotionScene:
    """One agent along `_line(0)`, one sample offset by `pred_offset_m`."""
    gt = _line(0.0)
    return _scene((gt + pred_offset_m)[None, None], gt[None], scores=scores,
                  valid=None if valid is None else valid[None], length=length, width=width, others=others)
