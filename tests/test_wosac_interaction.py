"""WOSAC's interaction definitions: rounded-corner collisions and TTC to the object in front."""

from __future__ import annotations

import math

import numpy as np
import pytest

from m2i_sim.metrics.wosac_interaction import MAX_TTC_S, rounded_box_collisions, ttc_to_object_in_front_s
from m2i_sim.scenario.geometry import Boxes, boxes_overlap

LENGTH_M, WIDTH_M = 4.5, 2.0


def two_boxes(xy_b: tuple[float, float], heading_b: float = 0.0, heading_a: float = 0.0):
    """(A=2, T=1) arrays: box a at the origin, box b at xy_b."""
    xy = np.array([[[0.0, 0.0]], [list(xy_b)]])  # (2, 1, 2)
    heading = np.array([[heading_a], [heading_b]])
    size = np.full(2, LENGTH_M), np.full(2, WIDTH_M)
    return xy, heading, size, np.ones((2, 1), bool)


def test_rounded_corners_miss_a_corner_graze_that_sharp_boxes_count():
    # b's rear-left corner just inside a's front-left corner: sharp boxes overlap, rounded ones do not
    xy, heading, (length, width), valid = two_boxes((LENGTH_M - 0.05, WIDTH_M - 0.05))
    assert bool(boxes_overlap(Boxes(xy[0, 0], heading[0, 0], LENGTH_M, WIDTH_M),
                              Boxes(xy[1, 0], heading[1, 0], LENGTH_M, WIDTH_M)))
    assert not rounded_box_collisions(xy, heading, length, width, valid, [0, 1]).any()


def test_rounded_boxes_collide_side_by_side_and_end_to_end():
    for offset in ((0.0, WIDTH_M - 0.3), (LENGTH_M - 0.3, 0.0), (0.0, 0.0)):
        xy, heading, (length, width), valid = two_boxes(offset)
        assert rounded_box_collisions(xy, heading, length, width, valid, [0, 1]).all(), offset


def test_rounded_boxes_apart_or_invalid_do_not_collide():
    xy, heading, (length, width), valid = two_boxes((0.0, WIDTH_M + 0.05))
    assert not rounded_box_collisions(xy, heading, length, width, valid, [0]).any()
    xy, heading, (length, width), valid = two_boxes((0.0, 0.0))
    valid[1] = False
    assert not rounded_box_collisions(xy, heading, length, width, valid, [0]).any()


def ttc(xy_b, speed_a, speed_b, heading_b=0.0, heading_a=0.0) -> float:
    xy, heading, (length, width), valid = two_boxes(xy_b, heading_b, heading_a)
    speed = np.array([[speed_a], [speed_b]])
    return float(ttc_to_object_in_front_s(xy, heading, speed, length, width, valid, [0])[0, 0])


def test_ttc_of_a_follower_closing_on_the_car_ahead():
    # bumper-to-bumper gap 10 m, closing at 5 m/s
    assert ttc((LENGTH_M + 10.0, 0.0), 15.0, 10.0) == pytest.approx(2.0)
    assert ttc((LENGTH_M + 10.0, 0.0), 10.0, 10.0) == MAX_TTC_S  # not closing
    assert ttc((LENGTH_M + 40.0, 0.0), 15.0, 10.0) == MAX_TTC_S  # 8 s away: capped


def test_ttc_ignores_objects_not_in_front():
    assert ttc((-(LENGTH_M + 10.0), 0.0), 15.0, 10.0) == MAX_TTC_S  # behind
    assert ttc((LENGTH_M + 10.0, 3.5), 15.0, 0.0) == MAX_TTC_S  # the next lane: no lateral overlap
    assert ttc((LENGTH_M + 10.0, 0.0), 15.0, 0.0, heading_b=math.pi / 2) == MAX_TTC_S  # crossing
    # a lateral overlap under 0.5 m counts only when the headings agree within 10 degrees
    assert ttc((LENGTH_M + 10.0, WIDTH_M - 0.2), 15.0, 10.0) == pytest.approx(2.0)  # 0.2 m, aligned
    tilted = math.radians(20)  # b's box then reaches 1.71 m across a's heading
    assert ttc((LENGTH_M + 10.0, 2.5), 15.0, 10.0, heading_b=tilted) == MAX_TTC_S  # 0.21 m overlap
    assert ttc((LENGTH_M + 10.0, 1.8), 15.0, 10.0, heading_b=tilted) < MAX_TTC_S  # 0.91 m overlap


def test_ttc_keeps_the_definitions_unwrapped_heading_difference():
    # both heading about due west, on either side of +-pi: the same direction, but WOSAC's |difference|
    # of wrapped headings is about 2 pi, so the car ahead is not counted
    west = math.pi - 0.01
    x_ahead = -(LENGTH_M + 10.0)  # ahead of a west-heading car
    assert ttc((x_ahead, 0.0), 15.0, 10.0, heading_a=west, heading_b=west) == pytest.approx(2.0, rel=1e-3)
    assert ttc((x_ahead, 0.0), 15.0, 10.0, heading_a=west, heading_b=-west) == MAX_TTC_S


@pytest.mark.parametrize("spec", ["braking_lead", "cut_in_ahead"])
def test_rollout_scores_carry_the_wosac_keys(spec):
    from pathlib import Path

    from m2i_sim.sim.rollout import rollout
    from m2i_sim.sim.scene import PolicyKind
    from m2i_sim.sim.scene_policies import make_policies
    from m2i_sim.sim.spec import load_spec
    from m2i_sim.studies.scoring import score_rollout

    scene = load_spec(Path(__file__).resolve().parents[1] / "scenarios" / f"{spec}.toml")
    score = score_rollout(scene, rollout(scene, make_policies(scene, PolicyKind.CV))).as_dict()
    # a rounded box lies inside the sharp one: a WOSAC collision is always a collision of the project's test
    assert isinstance(score["reactor_collided_wosac"], bool)
    assert not score["reactor_collided_wosac"] or score["reactor_collided"]
    # constant velocity does not brake for the slower car ahead: a rear-end collision by both tests, with
    # a WOSAC TTC under a second just before it (the project's TTC is 0 once the boxes touch)
    assert score["reactor_collided"] and score["reactor_collided_wosac"]
    assert 0.0 < score["min_ttc_wosac_s"] < 1.0
