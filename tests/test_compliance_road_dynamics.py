"""Hand-computed checks of one agent's scene compliance (m2i_sim.metrics.compliance): off-road against a
drivable area, kinematics and feasibility, progress along a route."""

from __future__ import annotations

import math

import numpy as np
import pytest

from m2i_sim.metrics.compliance import drivable_area, feasibility, kinematics, off_road, progress_m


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
