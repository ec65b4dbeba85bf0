"""Hand-computed checks of the WOMD overlap rate (m2i_sim.metrics.motion.overlap): the boxes and their
headings, and which sample, which objects and which steps are tested (decisions 2 and 6 to 9 of
test_motion_metrics.py's list, with its tiny-scene builders)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from m2i_sim.metrics.motion import (Boxes, MotionMetricsAccumulator, best_sample_index, boxes_overlap,
                                    evaluate_scene, overlap_headings_rad, signed_boxes_overlap)

from test_motion_metrics import TINY, _line, _line_scene, _parked, _scene  # noqa: E402


# ------------------------------------------------------------------------------------------------
# Overlap: boxes and headings

Q = math.pi / 4
R2 = math.sqrt(2.0)


@pytest.mark.parametrize(("box_a", "box_b", "overlap"), [
    # (x, y, heading, length, width)
    ((0, 0, 0, 4, 1), (0, 0, math.pi / 2, 4, 1), True),  # a cross
    ((0, 0, Q, 4, 0.5), (0, 0, -Q, 4, 0.5), True),  # an X at 45 degrees
    ((0, 0, 0, 2, 2), (2, 0, 0, 2, 2), False),  # sharing an edge: touching is not overlapping
    ((0, 0, 0, 2, 2), (1.99, 0, 0, 2, 2), True),
    ((0, 0, 0, 1, 1), (1, 1, Q, 1, 1), False),  # bounding boxes overlap, the diamond's edge passes the corner
    ((0, 0, 0, 1, 1), (0.8, 0.8, Q, 1, 1), True),
    ((0, 0, Q, 1, 1), (R2, 0, Q, 1, 1), False),  # two diamonds touching at a vertex
    ((0, 0, 0.3, 10, 10), (1, 1, 1.0, 1, 0.5), True),  # one inside the other
])
def test_boxes_overlap(box_a: tuple[float, ...], box_b: tuple[float, ...], overlap: bool) -> None:
    xa, ya, ha, la, wa = box_a
    xb, yb, hb, lb, wb = box_b
    assert bool(boxes_overlap(Boxes(np.array([xa, ya]), ha, la, wa), Boxes(np.array([xb, yb]), hb, lb, wb))) is overlap
    assert bool(signed_boxes_overlap(Boxes(np.array([xb, yb]), hb, lb, wb),
                                     Boxes(np.array([xa, ya]), ha, la, wa))) is overlap


@pytest.mark.parametrize(("size", "offset_y_m", "overlap"), [
    ((4.0, 2.0), 1.6, True),  # real box: half widths 1 + 1 = 2 > 1.6
    ((-1.0, -1.0), 1.6, False),  # padding -1 x -1 is a 1 x 1 box: 0.5 + 1 = 1.5 < 1.6
    ((-1.0, -1.0), 1.2, True),  # ... and 1.5 > 1.2
    ((-1.0, 2.0), 1.2, False),  # one negative side: no area, never overlaps
    ((4.0, -2.0), 0.0, False),
    ((4.0, 0.0), 0.0, False),  # no width: no area
])
def test_signed_box_sizes_as_the_op_reads_them(size: tuple[float, float], offset_y_m: float, overlap: bool) -> None:
    # A box at the origin against a 2 x 2 box straight beside it.
    got = signed_boxes_overlap(Boxes(np.zeros(2), 0.0, size[0], size[1]),
                               Boxes(np.array([0.0, offset_y_m]), 0.0, 2.0, 2.0))
    assert bool(got) is overlap


def test_decision_6_overlap_headings_from_the_predicted_track() -> None:
    # Points: (0,0) (1,0) (1,1) (1,1.001) (0,1.001). Step 0: the direction to step 1 (0); step 1: the
    # circular mean of 0 and pi/2 (pi/4); step 2: into +y, out +y by only 1 mm -- no hold for a short
    # step -- (pi/2); step 3: mean of pi/2 and pi (3 pi/4); the last step: the direction from step 3 (pi).
    xy = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.001], [0.0, 1.001]]])
    np.testing.assert_allclose(overlap_headings_rad(xy), [[0.0, Q, 2 * Q, 3 * Q, 4 * Q]], atol=1e-12)
    # Into 170 deg, out of -170 deg: the circular mean is 180 deg (the plain mean, 0, is the same box reversed).
    turn = np.array([[[0.0, 0.0], [-math.cos(0.1745), math.sin(0.1745)], [-2 * math.cos(0.1745), 0.0]]])
    assert abs(abs(overlap_headings_rad(turn)[0, 1]) - math.pi) < 1e-9
    assert overlap_headings_rad(np.zeros((2, 1, 2))).shape == (2, 1)


def test_decision_6_the_corner_box_is_turned_half_way() -> None:
    # A 6 x 0.2 m box drives (0,0) -> (10,0) -> (10,10): at the corner step its heading is pi/4, so it
    # reaches the 1 x 1 object at (12, 2) (2.83 m along the diagonal, within its 3 m half length).
    # Headed along x (0) or along y (pi/2) it would miss it by more than 1 m.
    pred = np.array([[[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [10.0, 20.0]]]])
    scene = _scene(pred, pred[0], length=6.0, width=0.2,
                   others=_parked((12.0, 2.0), num_steps=4, size=(1.0, 1.0)))
    assert [h.overlap for h in evaluate_scene(scene, TINY).horizons] == [True, True]
    for heading in (0.0, math.pi / 2):
        assert not signed_boxes_overlap(Boxes(np.array([10.0, 0.0]), heading, 6.0, 0.2),
                                        Boxes(np.array([12.0, 2.0]), 0.0, 1.0, 1.0))


# ------------------------------------------------------------------------------------------------
# Overlap: which sample, which objects, which steps


def test_best_sample_index_normalises_by_the_sum() -> None:
    assert best_sample_index(np.array([0.1, 0.7, 0.2]), 6) == 1
    assert best_sample_index(np.array([0.4, 0.4, 0.2]), 6) == 0  # ties: the first
    assert best_sample_index(np.zeros(3), 6) == 0  # a zero sum: all equal
    assert best_sample_index(np.array([0.1, 0.2, 0.3, 0.9]), 3) == 2  # only the first max_predictions
    # Log-probabilities: the sum is negative, so dividing turns the order around and the op takes the
    # LEAST likely sample: -3 / -4.1 = 0.73 is the largest normalised value.
    assert best_sample_index(np.array([-0.1, -3.0, -1.0]), 6) == 1


def test_decision_2_only_objects_valid_at_the_current_step_are_targets() -> None:
    # The agent drives x = 5, 10, 15, 20 (4 x 2 box, exact prediction); a 4 x 2 car is parked at
    # (15, 0), on the agent's step 2. Valid now: overlap by 4 s (step 2 <= 3), not by 2 s (x = 10,
    # 5 m apart > 4 m of half lengths). Appearing only after now: never a target, OR 0.
    for current_valid, expected in ((True, [False, True]), (False, [False, False])):
        scene = _line_scene(others=_parked((15.0, 0.0), num_steps=4, current_valid=current_valid))
        assert [h.overlap for h in evaluate_scene(scene, TINY).horizons] == expected


def test_decision_7_the_pair_is_tested_against_each_others_ground_truth() -> None:
    # Both agents' predictions meet at (15, 0) at step 2, but their ground truths run 10 m to either
    # side (y = -10 and y = +10): the op compares each prediction with the OTHER agent's ground truth,
    # so there is no overlap (comparing the two predictions would count one).
    meet = np.stack([_line(0.0), _line(0.0)])  # (2, 4, 2)
    meet[1, :, 0] = [30.0, 25.0, 15.0, 10.0]  # agent 1 comes the other way and is at x = 15 at step 2
    apart = np.stack([_line(-10.0), _line(10.0)])
    assert [h.overlap for h in evaluate_scene(_scene(meet[None], apart), TINY).horizons] == [False, False]
    # Agent 1's ground truth parked on agent 0's predicted step 2 (agent 1's prediction far away): overlap.
    parked = np.stack([_line(-10.0), np.broadcast_to([15.0, 0.0], (4, 2))])
    pred = np.stack([_line(0.0), _line(50.0)])[None]
    assert [h.overlap for h in evaluate_scene(_scene(pred, parked), TINY).horizons] == [False, True]


def test_decision_8_scenes_without_valid_agent_steps_count_in_the_overlap_rate() -> None:
    # Scene 1 overlaps by 4 s (the parked car of decision 2); scene 2's ground truth is invalid at
    # every step, and nothing is near it: OR@4s = 1 / 2 (leaving scene 2 out would give 1 / 1).
    acc = MotionMetricsAccumulator(TINY)
    acc.add(_line_scene(others=_parked((15.0, 0.0), num_steps=4)))
    acc.add(_line_scene(valid=np.zeros(4, bool)))
    assert acc.summary()[4.0]["OR"] == pytest.approx(0.5)
    assert acc.summary()[4.0]["num_scenes"] == 1.0  # minFDE, MR and mAP see scene 1 only


def test_decision_9_padded_steps_are_tested_with_that_steps_size() -> None:
    # The agent drives x = 5, 10, 15, 20 with its ground truth invalid at step 2 (x = 15); a 2 x 2
    # object sits beside that spot at (15, y). The op still tests the agent's box at step 2, with
    # that step's ground-truth size:
    #   per-agent size 4 x 2 (the real box; what the project's evaluation passes): 1 + 1 = 2 > 1.6, overlap;
    #   tf.Example padding -1 x -1 (a 1 x 1 box): 0.5 + 1 = 1.5 < 1.6 none, but > 1.2 overlap;
    #   overlap_valid_steps_only (the project's option): step 2 is not tested, none.
    valid = np.array([True, True, False, True])
    padded = np.where(valid, 4.0, -1.0), np.where(valid, 2.0, -1.0)
    cases = [(1.6, (4.0, 2.0), TINY, True), (1.6, padded, TINY, False), (1.2, padded, TINY, True),
             (1.6, (4.0, 2.0), dataclasses.replace(TINY, overlap_valid_steps_only=True), False)]
    for y_m, (length, width), config, overlap in cases:
        scene = _line_scene(valid=valid, length=length, width=width,
                            others=_parked((15.0, y_m), num_steps=4, size=(2.0, 2.0)))
        assert evaluate_scene(scene, config).horizons[1].overlap is overlap, (y_m, length, config)
