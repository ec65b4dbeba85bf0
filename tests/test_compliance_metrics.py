"""Hand-computed checks of the scene-compliance metrics (m2i_sim.metrics.compliance)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance import (
    Boxes,
    ComplianceSummary,
    PetResult,
    compliance_summary,
    drivable_area,
    feasibility,
    footprints,
    kinematics,
    min_gap_m,
    off_road,
    overlap_interval_s,
    overlaps,
    post_encroachment,
    progress_m,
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


# ------------------------------------------------------------------------------------------------
# Off-road

LANE = drivable_area([np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]])], 2.0)  # |y| <= 2, 0 <= x <= 100


@pytest.mark.parametrize(("x", "y", "heading", "length", "outside"), [
    (50.0, 0.0, 0.0, 4.0, False),  # fully on the lane
    (50.0, 1.1, 0.0, 4.0, False),  # 4 x 0.1 = 0.4 m^2 outside: under the 0.5 m^2 tolerance
    (50.0, 1.5, 0.0, 4.0, True),  # shifted laterally: 4 x 0.5 = 2 m^2 outside
    (50.0, 10.0, 0.0, 4.0, True),  # far off
    (0.5, 0.0, 0.0, 4.0, True),  # over the lane's flat start: 1.5 x 2 = 3 m^2 before x = 0
    (50.0, 0.0, math.pi / 2, 4.0, False),  # across the lane, exactly as long as it is wide
    (50.0, 0.0, math.pi / 2, 4.4, True),  # 0.2 m out at each side: 2 x 0.2 x 2 = 0.8 m^2
])
def test_off_road_of_one_box(x: float, y: float, heading: float, length: float, outside: bool) -> None:
    result = off_road(np.array([[[x, y]]]), np.array([[heading]]), np.array([length]), np.array([2.0]),
                      np.ones((1, 1), bool), LANE)
    assert result.shape == (1, 1)
    assert bool(result[0, 0]) == outside


def test_off_road_ignores_invalid_steps_and_unions_lanes() -> None:
    area = drivable_area([np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 3.0], [100.0, 3.0]])], [2.0, 1.5])
    assert area.area == pytest.approx(100 * 4 + 100 * 3 - 100 * 0.5)  # |y| <= 2 and 1.5 <= y <= 4.5
    # Boxes 4 x 2 at y = 2 (inside the union), y = 4 (0.5 m over y = 4.5: 2 m^2), then invalid steps.
    xy = np.array([[[50.0, 2.0], [50.0, 4.0], [np.nan, np.nan], [50.0, 20.0]]])
    valid = np.array([[True, True, False, False]])
    result = off_road(xy, np.zeros((1, 4)), np.array([4.0]), np.array([2.0]), valid, area)
    np.testing.assert_array_equal(result, [[False, True, False, False]])


# ------------------------------------------------------------------------------------------------
# Kinematics and feasibility


def circle(radius_m: float, speed_mps: float, n_steps: int = 30, dt_s: float = 0.1,
           clockwise: bool = False) -> np.ndarray:
    omega = speed_mps / radius_m * (-1 if clockwise else 1)
    angle = omega * np.arange(n_steps) * dt_s
    return radius_m * np.stack([np.cos(angle), np.sin(angle)], axis=-1)  # (T, 2)


@pytest.mark.parametrize("clockwise", [False, True])
def test_kinematics_of_a_circle(clockwise: bool) -> None:
    # Radius 10 m at 10 m/s: curvature 0.1 1/m, centripetal acceleration v^2 / r = 10 m/s^2, jerk v^3 / r^2.
    r, v, dt, step = 10.0, 10.0, 0.1, 0.1  # step: angle per step, rad
    kin = kinematics(circle(r, v, clockwise=clockwise)[None], np.ones((1, 30), bool), dt)
    inner = kin.speed_valid[0]
    assert not inner[0] and not inner[-1] and inner[1:-1].all()
    sign = -1 if clockwise else 1
    np.testing.assert_allclose(kin.curvature_1pm[0, 1:-1], sign * 0.1, atol=1e-9)  # exact: three-point circle
    np.testing.assert_allclose(kin.speed_mps[0, 1:-1], 2 * r * math.sin(step) / (2 * dt))  # chord speed
    np.testing.assert_allclose(kin.accel_mps2[0, 1:-1], 2 * r * (1 - math.cos(step)) / dt**2)  # exact 2nd diff.
    np.testing.assert_allclose(kin.accel_mps2[0, 1:-1], v**2 / r, rtol=1e-2)
    np.testing.assert_allclose(kin.lon_accel_mps2[0, 1:-1], 0.0, atol=1e-9)
    assert kin.jerk_valid[0, 2:-2].all() and not kin.jerk_valid[0, :2].any()
    np.testing.assert_allclose(kin.jerk_mps3[0, 2:-2], v**3 / r**2, rtol=1e-2)
    feas = feasibility(kin)
    assert feas.max_accel_mps2[0] == pytest.approx(10.0, rel=1e-2)
    assert feas.max_abs_curvature_1pm[0] == pytest.approx(0.1)
    assert feas.accel_ok[0] and feas.curvature_ok[0]


def test_kinematics_of_constant_acceleration() -> None:
    # x = 5 t + t^2 (2 m/s^2 from 5 m/s): second differences are exact.
    t = np.arange(20) * 0.1
    xy = np.stack([5 * t + t**2, np.zeros_like(t)], -1)[None]
    kin = kinematics(xy, np.ones((1, 20), bool), 0.1)
    np.testing.assert_allclose(kin.accel_mps2[0, 1:-1], 2.0, atol=1e-9)
    np.testing.assert_allclose(kin.lon_accel_mps2[0, 1:-1], 2.0, atol=1e-9)
    np.testing.assert_allclose(kin.speed_mps[0, 1:-1], 5 + 2 * t[1:-1], atol=1e-9)
    np.testing.assert_allclose(kin.jerk_mps3[0, 2:-2], 0.0, atol=1e-6)
    np.testing.assert_allclose(kin.curvature_1pm[0, 1:-1], 0.0, atol=1e-12)
    braking = kinematics(xy[:, ::-1], np.ones((1, 20), bool), 0.1)  # the same path backwards: slowing down
    np.testing.assert_allclose(braking.lon_accel_mps2[0, 1:-1], -2.0, atol=1e-9)


@pytest.mark.parametrize(("radius", "speed", "accel_ok", "curvature_ok"), [
    (10.0, 10.0, True, True),  # 10 m/s^2, 0.1 1/m
    (3.0, 3.0, True, False),  # 3 m/s^2, 0.33 1/m: too tight a turn
    (5.0, 8.0, False, True),  # 12.8 m/s^2, 0.2 1/m: too fast for the turn
])
def test_feasibility_flags(radius: float, speed: float, accel_ok: bool, curvature_ok: bool) -> None:
    feas = feasibility(kinematics(circle(radius, speed)[None], np.ones((1, 30), bool), 0.1))
    assert bool(feas.accel_ok[0]) == accel_ok
    assert bool(feas.curvature_ok[0]) == curvature_ok
    assert feas.max_abs_curvature_1pm[0] == pytest.approx(1 / radius)


def test_kinematics_masks_gaps_and_slow_steps() -> None:
    xy = np.zeros((2, 10, 2))
    xy[0, :, 0] = np.arange(10) * 1.0  # 10 m/s along x
    xy[1, :, 0] = np.arange(10) * 0.05  # 0.5 m/s: too slow for a curvature
    valid = np.ones((2, 10), bool)
    valid[0, 5] = False
    kin = kinematics(xy, valid, 0.1)
    np.testing.assert_array_equal(kin.speed_valid[0], [0, 1, 1, 1, 0, 0, 0, 1, 1, 0])
    assert np.isnan(kin.speed_mps[0, 4]) and np.isnan(kin.accel_mps2[0, 5])
    np.testing.assert_array_equal(kin.jerk_valid[0], [0, 0, 1, 0, 0, 0, 0, 0, 0, 0])
    assert kin.curvature_valid[0].sum() == 5 and not kin.curvature_valid[1].any()
    assert np.isnan(kin.curvature_1pm[1]).all()
    feas = feasibility(kinematics(xy, np.zeros((2, 10), bool), 0.1))
    assert np.isnan(feas.max_accel_mps2).all() and feas.accel_ok.all() and feas.curvature_ok.all()


def test_kinematics_ignores_invalid_entries() -> None:
    xy = circle(10.0, 10.0)[None].copy()
    valid = np.ones((1, 30), bool)
    valid[0, 12] = False
    clean = kinematics(xy, valid, 0.1)
    xy[0, 12] = np.nan
    dirty = kinematics(xy, valid, 0.1)
    for name in ("speed_mps", "accel_mps2", "lon_accel_mps2", "jerk_mps3", "curvature_1pm"):
        np.testing.assert_array_equal(getattr(clean, name), getattr(dirty, name))


# ------------------------------------------------------------------------------------------------
# Progress

L_ROUTE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # 10 m east, then 10 m north


@pytest.mark.parametrize(("start", "end", "progress"), [
    ((2.0, 0.5), (10.5, 6.0), 14.0),  # s = 2 on the first leg to s = 10 + 6 on the second
    ((5.0, 3.0), (10.5, 6.0), 11.0),  # (5, 3) projects onto the segment at s = 5, not onto a vertex
    ((10.5, 6.0), (2.0, 0.5), -14.0),  # driven backwards
    ((-3.0, 0.0), (10.0, 15.0), 20.0),  # beyond both ends: clamped to the route
])
def test_progress_along_an_l_shaped_route(start, end, progress: float) -> None:
    xy = np.array([start, [np.nan, np.nan], end, [99.0, 99.0]])
    valid = np.array([True, False, True, False])
    assert progress_m(xy, valid, L_ROUTE) == pytest.approx(progress)


def test_progress_without_valid_steps_is_nan() -> None:
    assert math.isnan(progress_m(np.zeros((3, 2)), np.zeros(3, bool), L_ROUTE))


# ------------------------------------------------------------------------------------------------
# Invalid entries never reach a result


def test_invalid_entries_do_not_change_results() -> None:
    xy, heading, velocity, length, width, valid = random_rollout(2)
    length[3] = np.nan  # agent 3 is never valid: its size is not needed
    valid[3] = False
    dirty = [a.copy() for a in (xy, heading, velocity)]
    for arr in dirty:
        arr[~valid] = np.nan
    garbage = [a.copy() for a in (xy, heading, velocity)]
    for arr in garbage:
        arr[~valid] = 1e6 * np.random.default_rng(0).random(arr[~valid].shape)
    dxy, dheading, dvelocity = dirty
    gxy, gheading, gvelocity = garbage
    np.testing.assert_array_equal(overlaps(dxy, dheading, length, width, valid),
                                  overlaps(gxy, gheading, length, width, valid))
    np.testing.assert_array_equal(min_gap_m(dxy, dheading, length, width, valid),
                                  min_gap_m(gxy, gheading, length, width, valid))
    np.testing.assert_array_equal(time_to_collision_s(dxy, dheading, dvelocity, length, width, valid),
                                  time_to_collision_s(gxy, gheading, gvelocity, length, width, valid))
    np.testing.assert_array_equal(off_road(dxy, dheading, length, width, valid, LANE),
                                  off_road(gxy, gheading, length, width, valid, LANE))
    assert (compliance_summary(Boxes(dxy, dheading, length, width), dvelocity, valid, 0.1, (0, 1), LANE).as_dict()
            == compliance_summary(Boxes(gxy, gheading, length, width), gvelocity, valid, 0.1, (0, 1), LANE).as_dict())
    assert np.isinf(min_gap_m(dxy, dheading, length, width, valid)[3]).all()


# ------------------------------------------------------------------------------------------------
# Bad input names the argument


def good_tracks() -> dict[str, np.ndarray]:
    xy, heading, velocity, length, width, valid = random_rollout(3, n_agents=3, n_steps=5)
    return {"xy_m": xy, "heading_rad": heading, "velocity_mps": velocity, "length_m": length, "width_m": width,
            "valid": valid}


def broken(name: str, how: str) -> dict[str, np.ndarray]:
    tracks = good_tracks()
    value = tracks[name]
    if how == "shape":
        tracks[name] = value[..., :-1] if value.ndim > 1 else value[:-1]
    elif how == "nan":
        value = value.astype(float).copy()
        index = np.argwhere(tracks["valid"])[0]
        value[tuple(index)[: value.ndim]] = np.nan
        tracks[name] = value
    elif how == "dtype":
        tracks[name] = value.astype(int)
    elif how == "ndim":
        tracks[name] = value[0]
    elif how == "negative":
        tracks[name] = -value
    return tracks


@pytest.mark.parametrize(("name", "how"), [
    ("xy_m", "shape"), ("xy_m", "nan"), ("heading_rad", "shape"), ("heading_rad", "nan"),
    ("velocity_mps", "shape"), ("velocity_mps", "nan"), ("length_m", "shape"), ("length_m", "nan"),
    ("width_m", "negative"), ("valid", "dtype"), ("valid", "ndim"),
])
def test_bad_tracks_raise_naming_the_argument(name: str, how: str) -> None:
    tracks = broken(name, how)
    with pytest.raises(ScenarioError, match=f"^{name}"):
        time_to_collision_s(**tracks)
    if name != "velocity_mps":
        tracks.pop("velocity_mps")
        with pytest.raises(ScenarioError, match=f"^{name}"):
            overlaps(**tracks)


def test_other_bad_arguments_raise_naming_them() -> None:
    t = good_tracks()
    boxes = Boxes(t["xy_m"], t["heading_rad"], t["length_m"], t["width_m"])
    with pytest.raises(ScenarioError, match="^horizon_s"):
        time_to_collision_s(**t, horizon_s=0.0)
    with pytest.raises(ScenarioError, match="^dt_s"):
        kinematics(t["xy_m"], t["valid"], -0.1)
    with pytest.raises(ScenarioError, match="^pair"):
        compliance_summary(boxes, t["velocity_mps"], t["valid"], dt_s=0.1, pair=(0, 0))
    with pytest.raises(ScenarioError, match=r"^pair\[1\]"):
        compliance_summary(boxes, t["velocity_mps"], t["valid"], dt_s=0.1, pair=(0, 7))
    with pytest.raises(ScenarioError, match="^area"):
        off_road(t["xy_m"], t["heading_rad"], t["length_m"], t["width_m"], t["valid"], area=[1, 2])
    with pytest.raises(ScenarioError, match="^route_xy_m"):
        progress_m(np.zeros((3, 2)), np.ones(3, bool), np.zeros((1, 2)))
    with pytest.raises(ScenarioError, match=r"^lane_centres_m\[1\]"):
        drivable_area([np.zeros((2, 2)), np.zeros((2, 3))], 1.0)
    with pytest.raises(ScenarioError, match="^half_width_m"):
        drivable_area([np.zeros((2, 2))], [1.0, 2.0])
    with pytest.raises(ScenarioError, match="^xy_b_m"):
        post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, Boxes(EAST[:-1], HEADING_EAST, 4.0, 2.0), ALL, 0.1)
    with pytest.raises(ScenarioError, match="^width_a_m"):
        post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 0.0), ALL, Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, 0.1)
    with pytest.raises(ScenarioError, match="^path_b_xy_m"):
        pet_east_north(north(-30.0), path_b_xy_m=np.zeros((1, 2)))


# ------------------------------------------------------------------------------------------------
# Summary


def crossing_scene(reactor_y0: float) -> tuple[np.ndarray, ...]:
    """Influencer 0 east, reactor 1 north from reactor_y0, agent 2 parked 1 m beside agent 3 (far away)."""
    xy = np.zeros((4, 41, 2))
    xy[0], xy[1] = EAST, north(reactor_y0)
    xy[2] = [50.0, 50.0]
    xy[3] = [50.0, 51.5]  # overlaps agent 2 (widths 2): one colliding pair that is not the reactor's
    heading = np.stack([HEADING_EAST, HEADING_NORTH, np.zeros(41), np.zeros(41)])
    velocity = np.zeros((4, 41, 2))
    velocity[0, :, 0] = 10.0
    velocity[1, :, 1] = 10.0
    return xy, heading, velocity, np.full(4, 4.0), np.full(4, 2.0), np.ones((4, 41), bool)


def test_summary_of_a_reactor_that_passes_behind() -> None:
    xy, heading, velocity, length, width, valid = crossing_scene(-30.0)
    summary = compliance_summary(Boxes(xy, heading, length, width), velocity, valid, 0.1, (0, 1))
    assert isinstance(summary, ComplianceSummary)
    assert (summary.influencer, summary.reactor) == (0, 1)
    assert not summary.collided and not summary.pair_collision and math.isnan(summary.first_collision_s)
    assert summary.num_colliding_pairs == 1  # agents 2 and 3
    assert summary.passed_first == 0 and summary.pet_s == pytest.approx(0.6)
    # At step k, a spans x in (-22 + k, -18 + k), |y| < 1 and b |x| < 1, y in (-32 + k, -28 + k): the
    # gap is hypot(max(0, k - 23, 17 - k), max(0, 27 - k, k - 33)), smallest at k = 25: hypot(2, 2).
    assert summary.min_gap_m == pytest.approx(2 * SQRT2)
    # Projected from step k, the x-gap closes during ((17 - k) / 10, (23 - k) / 10) s and the y-gap
    # during ((27 - k) / 10, (33 - k) / 10) s: never together.
    assert summary.min_ttc_s == math.inf
    assert summary.reactor_off_road_steps is None
    assert summary.reactor_max_accel_mps2 == pytest.approx(0.0, abs=1e-9)
    assert summary.reactor_accel_ok and summary.reactor_curvature_ok
    as_dict = summary.as_dict()
    assert as_dict["first_collision_s"] is None and as_dict["min_ttc_s"] is None
    json.dumps(as_dict, allow_nan=False)


def test_summary_of_a_collision() -> None:
    xy, heading, velocity, length, width, valid = crossing_scene(-22.0)  # b enters at 2.0 s, a there until 2.2 s
    area = drivable_area([np.array([[-30.0, 0.0], [30.0, 0.0]]), np.array([[0.0, -40.0], [0.0, 30.0]])], 2.0)
    summary = compliance_summary(Boxes(xy, heading, length, width), velocity, valid, 0.1, (0, 1), area)
    assert summary.collided and summary.pair_collision
    # a's x-extent (-22 + k, -18 + k) meets |x| < 1 for k in 18..22, b's y-extent (-24 + k, -20 + k)
    # meets |y| < 1 for k in 20..24: overlapping at steps 20..22.
    hits = overlaps(xy, heading, length, width, valid)[0, 1]
    np.testing.assert_array_equal(np.flatnonzero(hits), [20, 21, 22])
    assert summary.first_collision_s == pytest.approx(2.0)
    assert summary.min_gap_m == 0.0
    assert summary.min_ttc_s == 0.0
    # From step 0: x-gap |20 - 10 t| < 3 for t in (1.7, 2.3), y-gap |-22 + 10 t| < 3 for (1.9, 2.5).
    assert time_to_collision_s(xy, heading, velocity, length, width, valid)[0, 1, 0] == pytest.approx(1.9)
    assert summary.passed_first == 0 and summary.pet_s == pytest.approx(-0.2)
    assert summary.num_colliding_pairs == 2
    assert summary.reactor_off_road_steps == 0
