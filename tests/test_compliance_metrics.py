"""Hand-computed checks of the scene-compliance metrics (m2i_sim.metrics.compliance) of pairs of agents:
footprints, overlaps, gaps, time to collision and post-encroachment time. One agent's off-road,
kinematics and progress are in test_compliance_road_dynamics.py; input checks and the one-rollout
summary in test_compliance_summary.py (both use this file's scenes)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely

from m2i_sim.metrics.compliance import (
    Boxes,
    PetResult,
    footprints,
    min_gap_m,
    overlap_interval_s,
    overlaps,
    post_encroachment,
    time_to_collision_s,
)
from m2i_sim.scenario.geometry import boxes_overlap

SQRT2 = math.sqrt(2.0)


def two_boxes(b_xy: tuple[float, float], b_heading: float = 0.0, a_size: tuple[float, float] = (4.0, 2.0),
              b_size: tuple[float, float] = (4.0, 2.0)) -> tuple[np.ndarray, ...]:
    """Agent a at the origin heading +x, agent b at b_xy; one step. Returns xy, heading, length, width, valid."""
    xy = np.array([[[0.0, 0.0]], [list(b_xy)]])  # (2, 1, 2)
    heading = np.array([[0.0], [b_heading]])
    length = np.array([a_size[0], b_size[0]])
    width = np.array([a_size[1], b_size[1]])
    return xy, heading, length, width, np.ones((2, 1), bool)


# ------------------------------------------------------------------------------------------------
# Footprints, overlaps, gaps


def test_footprints_are_oriented_boxes() -> None:
    polys = footprints(np.array([1.0, 0.0, np.nan]), np.array([2.0, 0.0, 0.0]), np.array([0.0, np.pi / 2, 0.0]),
                       np.array([4.0, 4.0, 4.0]), 2.0)
    assert polys.shape == (3,)
    assert polys[0].bounds == pytest.approx((-1.0, 1.0, 3.0, 3.0))
    assert polys[1].bounds == pytest.approx((-1.0, -2.0, 1.0, 2.0))  # turned 90 degrees: long along y
    assert polys[0].area == pytest.approx(8.0)
    assert polys[2] is None  # non-finite input: missing geometry


# (b position, b heading, a size, b size, overlap, gap): a is 4 x 2 at the origin unless said otherwise.
BOX_CASES = [
    ((0.0, 3.0), 0.0, (4, 2), (4, 2), False, 1.0),  # side by side, 1 m apart
    ((0.0, 1.5), 0.0, (4, 2), (4, 2), True, 0.0),  # side by side, 0.5 m overlap
    ((0.0, 2.0), 0.0, (4, 2), (4, 2), False, 0.0),  # touching: not an overlap, no gap
    ((6.0, 0.0), 0.0, (4, 2), (4, 2), False, 2.0),  # nose to tail, 2 m apart
    ((6.0, 4.0), 0.0, (4, 2), (4, 2), False, SQRT2 * 2),  # corner (2, 1) to corner (4, 3)
    ((0.0, 3.5), math.pi / 2, (4, 2), (4, 2), False, 0.5),  # b across: its rear edge at y = 1.5
    ((1 + SQRT2 + 0.1, 0.0), math.pi / 4, (2, 2), (2, 2), False, 0.1),  # diamond corner 0.1 m from a's edge
    ((1 + SQRT2 - 0.1, 0.0), math.pi / 4, (2, 2), (2, 2), True, 0.0),  # diamond corner 0.1 m into a
]


@pytest.mark.parametrize(("b_xy", "b_heading", "a_size", "b_size", "overlap", "gap"), BOX_CASES)
def test_overlap_and_gap_of_two_boxes(b_xy, b_heading, a_size, b_size, overlap: bool, gap: float) -> None:
    args = two_boxes(b_xy, b_heading, a_size, b_size)
    hits = overlaps(*args)
    assert hits.shape == (2, 2, 1)
    assert hits[0, 1, 0] == hits[1, 0, 0] == overlap
    assert not hits[0, 0, 0] and not hits[1, 1, 0]
    gaps = min_gap_m(*args)
    assert gaps[0, 1] == gaps[1, 0] == pytest.approx(gap, abs=1e-6)
    assert gaps[0, 0] == gaps[1, 1] == math.inf


def test_min_gap_is_over_steps_where_both_are_valid() -> None:
    # b beside a at lateral offsets 5, 3, 1.5 (overlap), 3.5: gaps 3, 1, 0, 1.5; then a invalid at step 2.
    xy = np.zeros((2, 4, 2))
    xy[1, :, 1] = [5.0, 3.0, 1.5, 3.5]
    heading, length, width = np.zeros((2, 4)), np.full(2, 4.0), np.full(2, 2.0)
    valid = np.ones((2, 4), bool)
    assert min_gap_m(xy, heading, length, width, valid)[0, 1] == pytest.approx(0.0)
    valid[0, 2] = False
    assert min_gap_m(xy, heading, length, width, valid)[0, 1] == pytest.approx(1.0)
    hits = overlaps(xy, heading, length, width, valid)
    assert not hits.any()
    valid[0] = False
    assert min_gap_m(xy, heading, length, width, valid)[0, 1] == math.inf


def random_rollout(seed: int, n_agents: int = 10, n_steps: int = 91) -> tuple[np.ndarray, ...]:
    """Agents on straight lines through a 40 m square: plenty of near passes and some overlaps."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-20, 20, (n_agents, 1, 2))
    velocity = np.repeat(rng.uniform(-6, 6, (n_agents, 1, 2)), n_steps, axis=1)  # (A, T, 2)
    t = np.arange(n_steps)[None, :, None] * 0.1
    xy = start + velocity * t
    heading = np.arctan2(velocity[..., 1], velocity[..., 0]) + rng.normal(0, 0.1, (n_agents, n_steps))
    length, width = rng.uniform(3.5, 5.5, n_agents), rng.uniform(1.7, 2.2, n_agents)
    valid = rng.random((n_agents, n_steps)) > 0.1
    return xy, heading, velocity, length, width, valid


def test_overlaps_and_gaps_match_brute_force_shapely() -> None:
    xy, heading, _, length, width, valid = random_rollout(0)
    fps = footprints(xy[..., 0], xy[..., 1], heading, length[:, None], width[:, None])  # (A, T)
    hits, gaps = overlaps(xy, heading, length, width, valid), min_gap_m(xy, heading, length, width, valid)
    n = len(xy)
    for i in range(n):
        for j in range(n):
            both = valid[i] & valid[j]
            if i == j or not both.any():
                continue
            distance = shapely.distance(fps[i][both], fps[j][both])
            area = shapely.area(shapely.intersection(fps[i], fps[j]))
            np.testing.assert_array_equal(hits[i, j], both & (area > 1e-9))
            assert gaps[i, j] == pytest.approx(distance.min(), abs=1e-9)
    assert hits.any(), "the random scene should contain collisions"


# ------------------------------------------------------------------------------------------------
# Time to collision


def moving_pair(b_xy: tuple[float, float], b_heading: float, a_velocity: tuple[float, float],
                b_velocity: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """Two 4 x 2 boxes, a at the origin heading +x; one step. Returns TTC arguments (without horizon)."""
    xy, heading, length, width, valid = two_boxes(b_xy, b_heading)
    velocity = np.array([[list(a_velocity)], [list(b_velocity)]])
    return xy, heading, velocity, length, width, valid


TTC_CASES = [
    # head-on: centres 20 m apart, 5 m/s each, length 4: (20 - 4) / 10
    ((20.0, 0.0), math.pi, (5.0, 0.0), (-5.0, 0.0), 1.6),
    # rear-end: a at 10 m/s behind b at 5 m/s, 16 m bumper gap closing at 5 m/s
    ((20.0, 0.0), 0.0, (10.0, 0.0), (5.0, 0.0), 3.2),
    # crossing: a from (0, 0) east, b from (20, -20) north, 10 m/s each. x-gap |20 - 10 t| < 3 and
    # y-gap |-20 + 10 t| < 3 both hold for t in (1.7, 2.3).
    ((20.0, -20.0), math.pi / 2, (10.0, 0.0), (0.0, 10.0), 1.7),
    # b 5 m later: y-gap holds for t in (2.2, 2.8), x-gap for (1.7, 2.3): meet at 2.2
    ((20.0, -25.0), math.pi / 2, (10.0, 0.0), (0.0, 10.0), 2.2),
    # b 10 m later: y (2.7, 3.3) and x (1.7, 2.3) never hold together: a near miss
    ((20.0, -30.0), math.pi / 2, (10.0, 0.0), (0.0, 10.0), math.inf),
    ((0.0, 1.5), 0.0, (0.0, 0.0), (0.0, 0.0), 0.0),  # overlapping now
    ((0.0, 2.0), 0.0, (3.0, 0.0), (3.0, 0.0), math.inf),  # touching side by side, same speed: never
    ((20.0, 0.0), math.pi, (-5.0, 0.0), (5.0, 0.0), math.inf),  # moving apart
    ((20.0, 3.0), math.pi, (5.0, 0.0), (-5.0, 0.0), math.inf),  # passing 1 m apart side by side
    ((60.0, 0.0), math.pi, (5.0, 0.0), (-5.0, 0.0), math.inf),  # would meet at 5.6 s: past the horizon
]


@pytest.mark.parametrize(("b_xy", "b_heading", "a_velocity", "b_velocity", "ttc"), TTC_CASES)
def test_time_to_collision_by_hand(b_xy, b_heading, a_velocity, b_velocity, ttc: float) -> None:
    args = moving_pair(b_xy, b_heading, a_velocity, b_velocity)
    result = time_to_collision_s(*args, horizon_s=5.0)
    assert result.shape == (2, 2, 1)
    assert result[0, 1, 0] == result[1, 0, 0] == pytest.approx(ttc, abs=1e-9)
    assert result[0, 0, 0] == result[1, 1, 0] == math.inf
    # On a 0.05 s grid (finer than every overlap here) the first sampled overlap is at most a step later.
    sampled = time_to_collision_s(*args, horizon_s=5.0, step_s=0.05)[0, 1, 0]
    if math.isinf(ttc):
        assert sampled == math.inf
    else:
        assert ttc - 1e-9 <= sampled <= ttc + 0.05 + 1e-9


def test_sampled_ttc_is_the_first_overlapping_grid_time() -> None:
    args = moving_pair((20.0, 0.0), math.pi, (5.0, 0.0), (-5.0, 0.0))
    assert time_to_collision_s(*args, step_s=0.25)[0, 1, 0] == pytest.approx(1.75)
    # A 0.2 m box crossing the parked a's nose (x in (1.85, 2.05)) at 10 m/s from 22.5 m away overlaps
    # while |y| < 1.1, during (2.14, 2.36) s: a 0.5 s grid steps over it, a 0.1 s grid sees it at 2.2.
    xy, heading, length, width, valid = two_boxes((1.95, -22.5), math.pi / 2, b_size=(0.2, 0.2))
    velocity = np.array([[[0.0, 0.0]], [[0.0, 10.0]]])
    ttc = [time_to_collision_s(xy, heading, velocity, length, width, valid, step_s=step)[0, 1, 0]
           for step in (None, 0.1, 0.5)]
    assert ttc == pytest.approx([2.14, 2.2, math.inf])


def test_ttc_matches_sampled_separating_axis_test() -> None:
    """The closed form against boxes_overlap sampled on a fine grid, on random scenes."""
    xy, heading, velocity, length, width, valid = random_rollout(4, n_agents=6, n_steps=12)
    step, horizon = 0.05, 5.0
    sampled = time_to_collision_s(xy, heading, velocity, length, width, valid, horizon_s=horizon, step_s=step)
    exact = time_to_collision_s(xy, heading, velocity, length, width, valid, horizon_s=horizon)
    tau = np.arange(round(horizon / step) + 1) * step  # (K,)
    for i in range(6):
        for j in range(6):
            if i == j:
                continue
            centre_i = xy[i][:, None] + velocity[i][:, None] * tau[:, None]  # (T, K, 2)
            centre_j = xy[j][:, None] + velocity[j][:, None] * tau[:, None]
            hit = boxes_overlap(Boxes(centre_i, heading[i][:, None], length[i], width[i]),
                                Boxes(centre_j, heading[j][:, None], length[j], width[j]))  # (T, K)
            first = np.where(hit.any(1), tau[np.argmax(hit, axis=1)], np.inf)
            first = np.where(valid[i] & valid[j], first, np.inf)
            np.testing.assert_allclose(sampled[i, j], first, atol=1e-9)
            assert (exact[i, j] <= sampled[i, j] + 1e-9).all()
            assert ((exact[i, j] >= sampled[i, j] - step - 1e-9) | np.isinf(sampled[i, j])).all()
    assert np.isfinite(sampled).any()


def test_overlap_interval_is_open_and_signed() -> None:
    # Head-on at 10 m/s closing, bumper gap 16 m: overlapping during (1.6, 2.4), sizes 4 x 2.
    start, end = overlap_interval_s(Boxes(np.zeros(2), 0.0, 4.0, 2.0), np.zeros(2),
                                    Boxes(np.array([20.0, 0.0]), np.pi, 4.0, 2.0), np.array([-10.0, 0.0]))
    assert (float(start), float(end)) == pytest.approx((1.6, 2.4))
    # Seen from a later time the interval is in the past.
    start, end = overlap_interval_s(Boxes(np.zeros(2), 0.0, 4.0, 2.0), np.zeros(2),
                                    Boxes(np.array([-20.0, 0.0]), np.pi, 4.0, 2.0), np.array([-10.0, 0.0]))
    assert (float(start), float(end)) == pytest.approx((-2.4, -1.6))


# ------------------------------------------------------------------------------------------------
# Post-encroachment time

# Sizes 4 x 2, 1 m per 0.1 s step (10 m/s), 41 steps. a drives east on y = 0 from x = -20, b north on
# x = 0. The conflict area is the square |x|, |y| < 1. a's footprint x in (x_a - 2, x_a + 2) overlaps
# it for -3 < -20 + k < 3: steps 18..22 (1.8 s .. 2.2 s).
K = np.arange(41)
EAST = np.stack([-20.0 + K, 0.0 * K], axis=-1)
HEADING_EAST, HEADING_NORTH = np.zeros(41), np.full(41, np.pi / 2)
ALL = np.ones(41, bool)


def north(y0: float, metres_per_step: float = 1.0) -> np.ndarray:
    return np.stack([0.0 * K, y0 + metres_per_step * K], axis=-1)


def pet_east_north(b_xy: np.ndarray, **kwargs) -> PetResult:
    return post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, Boxes(b_xy, HEADING_NORTH, 4.0, 2.0), ALL, 0.1,
                             **kwargs)


@pytest.mark.parametrize(("y0", "speed", "first", "pet", "entry_b", "exit_b"), [
    (-30.0, 1.0, 0, 0.6, 2.8, 3.2),  # b inside at steps 28..32: 2.8 - 2.2
    (-10.0, 1.0, 1, 0.6, 0.8, 1.2),  # b inside at steps 8..12, first: 1.8 - 1.2
    (-22.0, 1.0, 0, -0.2, 2.0, 2.4),  # b enters at 2.0 while a is in until 2.2: encroachment
    (-20.0, 1.0, 0, -0.4, 1.8, 2.2),  # full tie (same steps, a collision): a by convention
    (-38.0, 2.0, 1, -0.2, 1.8, 2.0),  # same entry 1.8, b (2 m/step, steps 18..20) leaves first
])
def test_pet_of_crossing_paths(y0: float, speed: float, first: int, pet: float, entry_b: float,
                               exit_b: float) -> None:
    result = pet_east_north(north(y0, speed))
    assert result.first == first
    assert result.pet_s == pytest.approx(pet, abs=1e-9)
    assert (result.entry_a_s, result.exit_a_s) == pytest.approx((1.8, 2.2))
    assert (result.entry_b_s, result.exit_b_s) == pytest.approx((entry_b, exit_b))
    assert result.conflict_area_m2 == pytest.approx(4.0)
    assert result.encroachment == (pet <= 0)


@pytest.mark.parametrize("y0", [-30.0, -10.0])
def test_pet_is_symmetric_in_the_agent_order(y0: float) -> None:
    ab = pet_east_north(north(y0))
    ba = post_encroachment(Boxes(north(y0), HEADING_NORTH, 4.0, 2.0), ALL, Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL,
                           0.1)
    assert ba.first == 1 - ab.first
    assert ba.pet_s == pytest.approx(ab.pet_s)
    assert (ba.entry_a_s, ba.exit_a_s, ba.entry_b_s, ba.exit_b_s) == pytest.approx(
        (ab.entry_b_s, ab.exit_b_s, ab.entry_a_s, ab.exit_a_s))


def test_parallel_paths_have_no_conflict() -> None:
    # b drives east 3 m to the left of a: the two 2 m wide swept strips only touch.
    result = post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL,
                               Boxes(EAST + [0.0, 3.0], HEADING_EAST, 4.0, 2.0), ALL, 0.1)
    assert result.first == -1
    assert math.isnan(result.pet_s) and math.isnan(result.entry_a_s) and math.isnan(result.exit_b_s)
    assert result.conflict_area_m2 == 0.0
    assert not result.encroachment
    assert json.dumps(result.as_dict(), allow_nan=False)


def test_agent_that_stops_short_yields_only_with_its_path() -> None:
    # b drives north from y = -30 and stops at y = -10 (step 20): its footprint never reaches y > -8.
    b_xy = north(-30.0)
    b_xy[21:, 1] = -10.0
    without_path = pet_east_north(b_xy)
    assert without_path.first == -1 and math.isnan(without_path.pet_s)
    path = np.array([[0.0, -30.0], [0.0, 30.0]])
    with_path = pet_east_north(b_xy, path_b_xy_m=path)
    assert with_path.first == 0 and with_path.pet_s == math.inf
    assert (with_path.entry_a_s, with_path.exit_a_s) == pytest.approx((1.8, 2.2))
    assert math.isnan(with_path.entry_b_s)
    assert with_path.as_dict()["pet_s"] is None
    # Neither reaches the crossing: a stops too.
    a_xy = EAST.copy()
    a_xy[11:, 0] = -10.0
    neither = post_encroachment(Boxes(a_xy, HEADING_EAST, 4.0, 2.0), ALL, Boxes(b_xy, HEADING_NORTH, 4.0, 2.0), ALL,
                                0.1, path_a_xy_m=np.array([[-20.0, 0.0], [20.0, 0.0]]), path_b_xy_m=path)
    assert neither.first == -1 and math.isnan(neither.pet_s)
    assert neither.conflict_area_m2 == pytest.approx(4.0)


def test_pet_ignores_invalid_steps() -> None:
    valid_b = ALL.copy()
    valid_b[29:31] = False  # b's steps 29, 30 unknown: still inside 28..32
    b_xy = north(-30.0)
    garbage = b_xy.copy()
    garbage[29:31] = np.nan
    heading = HEADING_NORTH.copy()
    heading[29:31] = np.nan
    clean = post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, Boxes(b_xy, HEADING_NORTH, 4.0, 2.0), valid_b,
                              0.1)
    dirty = post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, Boxes(garbage, heading, 4.0, 2.0), valid_b, 0.1)
    assert clean == dirty
    assert clean.first == 0 and clean.pet_s == pytest.approx(0.6)
    # Only b's steps 0..27 known: it never got there, so its swept area misses the crossing.
    valid_b[28:] = False
    assert post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, Boxes(b_xy, HEADING_NORTH, 4.0, 2.0), valid_b,
                             0.1).first == -1
