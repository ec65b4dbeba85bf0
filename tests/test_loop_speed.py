"""The closed loop's fast paths give what the numpy / highway-env code they replace gives.

The per-step work of a rollout (tracking, route projection, the bicycle model, highway-env's IDM,
plan queries, collision search) runs on Python floats or on fewer numpy calls; each is checked here
against a reference: numpy itself, highway-env's stock methods, or the former numpy implementation
kept below as the reference.

Exact (bitwise) comparisons are only made where both sides evaluate the same functions: IEEE
arithmetic, `sqrt` and comparisons are correctly rounded on every machine, but numpy's SIMD kernels
for `tan`, `arctan`, `sin`, `cos` (AVX-512, AVX2 or none, picked at run time) and the C library's
`math` functions may differ in the last bit. highway-env's bicycle model calls numpy's, the fast one
`math`'s: it is checked bitwise against highway-env's code run on `math`'s functions, and against
highway-env's stock code within a stated tolerance.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import shapely
from highway_env.vehicle import kinematics
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from m2i_sim.policies.idm import IdmPolicy, bicycle_step
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.route_tracking import AHEAD_WINDOW_M, BACK_WINDOW_M, RouteLanes, RouteProgress
from m2i_sim.scenario.geometry import Boxes, box_corners, boxes_overlap, overlap_onsets
from m2i_sim.scenario.synthetic.layouts import Family
from m2i_sim.scenario.synthetic.routes import ROUTE_STEP_M, route_tables
from m2i_sim.scenario.types import Tracks
from m2i_sim.sim.controller import WINDOW_S, ControllerConfig, PlanSamples, interp, track
from m2i_sim.sim.rollout import MeasuredRoad, _collision_events, rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.vehicles import PlanVehicle

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def _random_plan(rng: np.random.Generator) -> Plan:
    """A plan with the oddities the loop meets: standing tails, repeated points, few samples."""
    num = int(rng.integers(2, 90))
    t = np.cumsum(rng.uniform(0.05, 0.15, num)) - rng.uniform(0.0, 3.0)
    speed = np.maximum(rng.normal(8.0, 5.0, num), 0.0) * (rng.uniform() > 0.1)
    if rng.uniform() < 0.3:
        speed[rng.integers(0, num):] = 0.0
    heading = np.cumsum(rng.normal(0.0, 0.05, num)) + rng.uniform(-3.0, 3.0)
    x = np.cumsum(0.1 * speed * np.cos(heading)) + rng.uniform(-50.0, 50.0)
    y = np.cumsum(0.1 * speed * np.sin(heading)) + rng.uniform(-50.0, 50.0)
    if rng.uniform() < 0.1:
        x, y = np.round(x, 1), np.round(y, 1)
    return Plan(t, x, y, heading, speed)


def test_interp_is_numpys():
    rng = np.random.default_rng(0)
    for _ in range(20000):
        num = int(rng.integers(1, 12))
        xp = np.sort(np.round(rng.uniform(0.0, 5.0, num), int(rng.integers(0, 3))))  # with repeated points
        fp = rng.normal(0.0, 3.0, num)
        for x in (float(rng.uniform(-1.0, 6.0)), float(xp[rng.integers(num)]), float(xp[0]), float(xp[-1]), math.nan):
            assert _same(interp(x, xp.tolist(), fp.tolist()), float(np.interp(x, xp, fp))), (x, xp, fp)


def test_plan_samples_answer_as_the_plan_does():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        plan = _random_plan(rng)
        samples = PlanSamples.of(plan)
        times = [*rng.uniform(plan.start_s - 1.0, plan.end_s + 1.0, 5), *plan.t_s[:3], plan.end_s, plan.end_s + 5e-10]
        for t in times:
            t = float(t)
            assert samples.state_at(t) == plan.state_at(t)
            xy, covered = plan.positions_at(np.array([t]))
            assert samples.covers(t) == bool(covered[0])
            assert samples.position_at(t) == (float(xy[0, 0]), float(xy[0, 1]))
            for window_s in (0.5, float(rng.uniform(0.0, 2.0))):
                assert samples.acceleration_at(t, window_s) == plan.acceleration_at(t, window_s)


def _reference_track(plan: Plan, t_s: float, x_m: float, y_m: float, heading_rad: float, speed_mps: float,
                     length_m: float, config: ControllerConfig) -> tuple[float, float, float, float]:
    """The tracking controller as it was written on numpy arrays (the reference for the scalar one)."""
    start = max(int(np.searchsorted(plan.t_s, t_s)) - 2, 0)
    reach_s = t_s + WINDOW_S + config.lookahead_min_m / max(speed_mps, 1.0)
    stop = max(int(np.searchsorted(plan.t_s, reach_s)) + 1, start + 2)
    xy = np.stack([plan.x_m[start:stop], plan.y_m[start:stop]], axis=-1)
    s_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    p = np.array([x_m, y_m])
    if len(xy) < 2 or s_cum[-1] < 1e-3:
        ref_x, ref_y, _, _ = plan.state_at(t_s)
        along = float(np.dot([ref_x - x_m, ref_y - y_m], [math.cos(heading_rad), math.sin(heading_rad)]))
        accel = config.position_gain_1ps2 * along - config.speed_gain_1ps * speed_mps
        return min(max(accel, -config.max_decel_mps2), config.max_accel_mps2), 0.0, along, 0.0
    a, b = xy[:-1], xy[1:]
    seg = b - a
    u = np.clip(((p - a) * seg).sum(axis=1) / np.maximum((seg**2).sum(axis=1), 1e-12), 0.0, 1.0)
    d2 = ((a + u[:, None] * seg - p) ** 2).sum(axis=1)
    k = int(np.argmin(d2))
    cross = math.sqrt(float(d2[k]))
    s_here = s_cum[k] + u[k] * (s_cum[k + 1] - s_cum[k])
    s_target = s_here + max(config.lookahead_min_m, speed_mps * config.lookahead_time_s)
    if s_target <= s_cum[-1]:
        target = np.array([np.interp(s_target, s_cum, xy[:, 0]), np.interp(s_target, s_cum, xy[:, 1])])
    else:
        end_heading = float(plan.heading_rad[start + len(xy) - 1])
        target = xy[-1] + np.array([math.cos(end_heading), math.sin(end_heading)]) * (s_target - s_cum[-1])
    dx, dy = target[0] - x_m, target[1] - y_m
    alpha = math.atan2(dy, dx) - heading_rad
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))
    curvature = 2.0 * math.sin(alpha) / max(math.hypot(dx, dy), 1e-3)
    curvature = min(max(curvature, -config.max_curvature_1pm), config.max_curvature_1pm)
    sin_beta = min(max(curvature * length_m / 2.0, -0.99), 0.99)
    steering = math.atan(2.0 * math.tan(math.asin(sin_beta)))
    s_ref = float(np.interp(t_s, plan.t_s[start:stop], s_cum))
    ref_speed = float(np.interp(t_s, plan.t_s, plan.speed_mps)) if t_s <= plan.end_s else 0.0
    accel = (plan.acceleration_at(t_s) + config.speed_gain_1ps * (ref_speed - speed_mps)
             + config.position_gain_1ps2 * (s_ref - s_here))
    accel = min(max(accel, -config.max_decel_mps2), config.max_accel_mps2)
    return accel, steering, s_ref - s_here, cross


def test_track_is_the_numpy_controller():
    rng = np.random.default_rng(2)
    config = ControllerConfig()
    for _ in range(1500):
        plan = _random_plan(rng)
        samples = PlanSamples.of(plan)
        for _ in range(4):
            t = float(rng.uniform(plan.start_s - 1.0, plan.end_s + 1.0)) if rng.uniform() > 0.2 \
                else float(plan.t_s[rng.integers(len(plan.t_s))])
            k = int(rng.integers(len(plan.t_s)))
            state = (float(plan.x_m[k] + rng.normal(0.0, 1.0)), float(plan.y_m[k] + rng.normal(0.0, 1.0)),
                     float(plan.heading_rad[k] + rng.normal(0.0, 0.2)), float(max(rng.normal(8.0, 4.0), 0.0)))
            want = _reference_track(plan, t, *state, 4.5, config)
            for got in (track(samples, t, *state, 4.5, config), track(plan, t, *state, 4.5, config)):
                assert (got.acceleration_mps2, got.steering_rad, got.along_error_m, got.cross_error_m) == want


def _reference_project(route, s_m: float, x_m: float, y_m: float) -> tuple[float, float]:
    """`RouteProgress.project` as it was written on numpy arrays."""
    xy = route.xy_m
    lo = max(int((s_m - BACK_WINDOW_M) / ROUTE_STEP_M), 0)
    hi = min(int((s_m + AHEAD_WINDOW_M) / ROUTE_STEP_M) + 2, len(xy))
    if hi - lo < 2:
        lo = max(hi - 2, 0)
    a, b = xy[lo:hi - 1], xy[lo + 1:hi]
    seg = b - a
    p = np.array([x_m, y_m])
    u = np.clip(((p - a) * seg).sum(axis=1) / np.maximum((seg**2).sum(axis=1), 1e-12), 0.0, 1.0)
    d2 = ((p - (a + u[:, None] * seg)) ** 2).sum(axis=1)
    k = int(np.argmin(d2))
    cross = seg[k, 0] * (p[1] - a[k, 1]) - seg[k, 1] * (p[0] - a[k, 0])
    return float((lo + k + u[k]) * ROUTE_STEP_M), float(np.sign(cross) * np.sqrt(d2[k]))


@pytest.mark.parametrize("family", list(Family))
def test_route_progress_is_the_numpy_projection(family):
    rng = np.random.default_rng(3)
    for route in route_tables(family).routes:
        for _ in range(120):
            s = float(rng.uniform(-5.0, route.length_m + 5.0))
            k = int(np.clip(s, 0, route.length_m))
            x, y = float(route.xy_m[k, 0] + rng.normal(0.0, 2.0)), float(route.xy_m[k, 1] + rng.normal(0.0, 2.0))
            if rng.uniform() < 0.05:  # exactly on a route point
                x, y = float(route.xy_m[k, 0]), float(route.xy_m[k, 1])
            progress = RouteProgress(route, s)
            assert progress.project(x, y) == _reference_project(route, s, x, y)
            assert progress.update(x, y)[0] == progress.s_m


def test_route_lanes_pose_at_and_project_are_unchanged():
    tables = route_tables(Family.ROUNDABOUT)
    for route in tables.routes:
        s = np.concatenate([np.linspace(-3.0, route.length_m + 3.0, 997), np.arange(0.0, route.length_m, 1.0)])
        x, y, heading = route.pose_at(s)
        u = np.clip(s / ROUTE_STEP_M, 0.0, len(route.xy_m) - 1.000001)
        k = u.astype(np.int64)
        w = u - k
        xy = route.xy_m[k] * (1 - w)[..., None] + route.xy_m[k + 1] * w[..., None]
        dh = np.angle(np.exp(1j * (route.heading_rad[k + 1] - route.heading_rad[k])))
        np.testing.assert_array_equal(x, xy[:, 0])
        np.testing.assert_array_equal(y, xy[:, 1])
        np.testing.assert_array_equal(heading, route.heading_rad[k] + w * dh)
        points = route.xy_m[::7] + np.random.default_rng(7).normal(0.0, 3.0, route.xy_m[::7].shape)
        for query in (points, points[0], points[:len(points) // 2 * 2].reshape(-1, 2, 2)):
            d = np.linalg.norm(np.asarray(query)[..., None, :] - route.xy_m, axis=-1)
            nearest = d.argmin(axis=-1)
            s_m, distance_m = route.project(query)
            np.testing.assert_array_equal(s_m, nearest * ROUTE_STEP_M)
            np.testing.assert_array_equal(distance_m, np.take_along_axis(d, nearest[..., None], axis=-1)[..., 0])
    scene = load_spec(SCENARIOS / "roundabout_entry.toml")
    route = scene.context.routes[0]
    lanes = RouteLanes(route, scene.network)
    for s in np.linspace(-1.0, route.length_m + 1.0, 500):
        k = min(int(np.searchsorted(lanes.ends_m, s, side="right")), len(lanes.lanes) - 1)
        assert lanes.lane_at(float(s)) == lanes.lanes[k]


# numpy's and the C library's tan / arctan / sin / cos differ in the last bit for a fraction of a percent of
# inputs on some machines (AVX-512 kernels), and a step's error grows with speed * dt / (length / 2) (up
# to ~100 here) on the heading and with speed * dt on the position: a few 1e-14 rad or m. 1e-12 relative
# (with a 1e-12 floor near 0) leaves a hundredfold margin and still sees any change to the model (a
# wrong factor or term moves a step by 1e-3 or more).
STOCK_REL_TOLERANCE = 1e-12


@contextmanager
def _libm_trig_in_highway_env(monkeypatch) -> Iterator[None]:
    """highway-env's kinematics module with numpy's tan / arctan / sin / cos replaced by `math`'s (the
    functions `bicycle_step` calls), so that the two sides compute with the same functions."""
    namespace = SimpleNamespace(array=np.array, tan=math.tan, arctan=math.atan, sin=math.sin, cos=math.cos)
    with monkeypatch.context() as patch:
        patch.setattr(kinematics, "np", namespace)
        yield


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=STOCK_REL_TOLERANCE, abs_tol=STOCK_REL_TOLERANCE)


def _random_vehicle(rng: np.random.Generator) -> tuple[Vehicle, float]:
    vehicle = Vehicle(None, rng.uniform(-100.0, 100.0, 2), float(rng.uniform(-7.0, 7.0)),
                      float(rng.choice([rng.uniform(0.0, 30.0), rng.uniform(-45.0, 45.0)])))
    vehicle.LENGTH = float(rng.uniform(0.5, 6.0))
    vehicle.act({"steering": float(rng.uniform(-1.2, 1.2)), "acceleration": float(rng.uniform(-9.0, 5.0))})
    return vehicle, float(rng.choice([0.1, rng.uniform(0.01, 0.5)]))


def test_bicycle_step_is_highway_envs_arithmetic(monkeypatch):
    """The same arithmetic in the same order as highway-env's `Vehicle.step`: bitwise the same state
    when highway-env computes with the same trigonometric functions."""
    rng = np.random.default_rng(4)
    with _libm_trig_in_highway_env(monkeypatch):
        for _ in range(3000):
            stock, dt = _random_vehicle(rng)
            fast = copy.deepcopy(stock)
            Vehicle.step(stock, dt)
            bicycle_step(fast, dt)
            assert fast.position.tolist() == stock.position.tolist()
            assert (fast.heading, fast.speed, fast.action) == (stock.heading, stock.speed, stock.action)


def test_bicycle_step_is_stock_highway_env_within_rounding():
    """Against highway-env's stock step (numpy's trigonometry): the same state to `STOCK_REL_TOLERANCE`
    after one step; the speed and the actions involve no trigonometry and are exactly the same."""
    rng = np.random.default_rng(4)
    for _ in range(3000):
        stock, dt = _random_vehicle(rng)
        fast = copy.deepcopy(stock)
        Vehicle.step(stock, dt)
        bicycle_step(fast, dt)
        assert all(_close(a, b) for a, b in zip(fast.position.tolist(), stock.position.tolist()))
        assert _close(fast.heading, float(stock.heading))
        assert (fast.speed, fast.action) == (stock.speed, stock.action)


# Over a rollout the last-bit differences add up: a car's heading moves at most speed * dt / (length / 2)
# ~ 1.5 rad a step here, a few 1e-16 rad of error each, ~1e-13 rad over 80 steps; over a path of at most
# 240 m that is ~3e-11 m. 1e-9 m / rad leaves a thirtyfold margin.
ROLLOUT_TOLERANCE = 1e-9


def test_bicycle_rollouts_are_stock_highway_envs_within_rounding():
    """80 steps of 0.1 s at road speeds and steering: within `ROLLOUT_TOLERANCE` of stock highway-env."""
    rng = np.random.default_rng(8)
    for _ in range(100):
        stock = Vehicle(None, rng.uniform(-100.0, 100.0, 2), float(rng.uniform(-3.2, 3.2)), float(rng.uniform(0.0, 30.0)))
        stock.LENGTH = float(rng.uniform(4.0, 5.0))
        fast = copy.deepcopy(stock)
        for _ in range(80):
            action = {"steering": float(rng.uniform(-0.5, 0.5)), "acceleration": float(rng.uniform(-6.0, 3.0))}
            stock.act(dict(action))
            fast.act(dict(action))
            Vehicle.step(stock, 0.1)
            bicycle_step(fast, 0.1)
        assert np.abs(fast.position - stock.position).max() <= ROLLOUT_TOLERANCE
        assert abs(fast.heading - float(stock.heading)) <= ROLLOUT_TOLERANCE and fast.speed == stock.speed


def _route_idm_road_and_vehicles(rng: np.random.Generator) -> list:
    scene = load_spec(SCENARIOS / "cut_in_ahead.toml")
    context = scene.context
    road = MeasuredRoad(network=scene.network, vehicles=[], np_random=np.random.RandomState(0), record_history=False)
    vehicles = []
    for agent in range(scene.num_agents):
        route = context.routes[agent]
        s = float(rng.uniform(5.0, route.length_m - 40.0))
        x, y, heading = (float(v[0]) for v in route.pose_at(np.array([s])))
        position = np.array([x + rng.normal(0.0, 0.5), y + rng.normal(0.0, 0.5)])
        policy = IdmPolicy(float(rng.uniform(5.0, 30.0)))
        policy.reset(context, agent)
        vehicle = policy.make_vehicle(road, position, heading + float(rng.normal(0.0, 0.1)),
                                      float(rng.uniform(0.0, 30.0)))
        vehicles.append(vehicle)
        road.vehicles.append(vehicle)
    for vehicle in vehicles:
        vehicle.act()
    return vehicles


@pytest.mark.parametrize("same_trigonometry", [True, False], ids=["libm-both", "stock"])
def test_route_idm_vehicle_steps_as_highway_envs_idm(same_trigonometry, monkeypatch):
    """`RouteIDMVehicle.step` is `IDMVehicle.step`: bitwise with the same trigonometric functions on
    both sides, to `STOCK_REL_TOLERANCE` against stock highway-env (same lane and timer either way)."""
    rng = np.random.default_rng(5)
    same = _same_state if same_trigonometry else _close_state
    with _libm_trig_in_highway_env(monkeypatch) if same_trigonometry else nullcontext():
        for _ in range(40):
            for vehicle in _route_idm_road_and_vehicles(rng):
                stock = copy.deepcopy(vehicle)
                vehicle.step(0.1)
                IDMVehicle.step(stock, 0.1)
                assert same(vehicle, stock)
                assert (vehicle.speed, vehicle.timer, vehicle.lane_index) == (stock.speed, stock.timer, stock.lane_index)


def _same_state(a, b) -> bool:
    return a.position.tolist() == b.position.tolist() and a.heading == b.heading


def _close_state(a, b) -> bool:
    return all(_close(p, q) for p, q in zip(a.position.tolist(), b.position.tolist())) and _close(a.heading, b.heading)


def _reference_collisions(names, length, width, x, y, heading, valid, ci: int) -> list[tuple[int, tuple[int, int], str]]:
    """Collision onsets found another way: each pair's footprints as shapely polygons, overlapping when
    their interiors meet (touching is not overlapping), walked step by step. A non-finite position
    overlaps every valid footprint (as `boxes_overlap` counts it: no axis separates a NaN)."""
    events = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            steps = np.arange(ci, x.shape[1])
            corners = [box_corners(x[a, steps], y[a, steps], heading[a, steps], np.full(len(steps), length[a]),
                                   np.full(len(steps), width[a])) for a in (i, j)]  # (T', 4, 2) each
            finite = np.isfinite(corners[0]).all(axis=(1, 2)) & np.isfinite(corners[1]).all(axis=(1, 2))
            polygons = [shapely.polygons(np.where(finite[:, None, None], c, 0.0)) for c in corners]
            meet = shapely.intersects(*polygons) & ~shapely.touches(*polygons)
            overlapping = False
            for k, step in enumerate(steps.tolist()):
                hit = bool(valid[i, step] and valid[j, step] and (meet[k] or not finite[k]))
                if hit and not overlapping:
                    events.append((step, (i, j), f"{names[i]} and {names[j]} collide"))
                overlapping = hit
    return events


def test_collision_events_are_the_first_step_of_each_overlap():
    rng = np.random.default_rng(6)
    found = 0
    for _ in range(60):
        num, steps, ci = int(rng.integers(2, 14)), 25, 3
        length = rng.uniform(0.5, 6.0, num).astype(np.float32)
        width = rng.uniform(0.5, 2.5, num).astype(np.float32)
        x = np.cumsum(rng.normal(0.0, 1.0, (num, steps)), axis=1) + rng.uniform(0.0, 15.0, (num, 1))
        y = np.cumsum(rng.normal(0.0, 1.0, (num, steps)), axis=1) + rng.uniform(0.0, 15.0, (num, 1))
        heading = rng.uniform(-4.0, 4.0, (num, steps))
        valid = rng.uniform(size=(num, steps)) < 0.9
        names = tuple(f"agent-{a}" for a in range(num))
        scene = SimpleNamespace(num_agents=num, names=names)
        tracks = Tracks(x_m=x, y_m=y, heading_rad=heading, vx_mps=np.zeros_like(x), vy_mps=np.zeros_like(x), valid=valid,
                        length_m=length.astype(np.float64), width_m=width.astype(np.float64),
                        agent_type=np.ones(num, np.int8), track_id=np.arange(num))
        events = _collision_events(scene, tracks, ci)
        want = _reference_collisions(names, length, width, x, y, heading, valid, ci)
        assert sorted((e.step, e.agents, e.text) for e in events) == sorted(want)
        found += len(want)
        # the search itself, on arrays: a non-finite position counts as it always did
        x[0, 5] = np.nan
        cut = slice(ci, None)
        onsets = overlap_onsets(np.stack([x, y], axis=-1)[:, cut], heading[:, cut], length, width, valid[:, cut])
        want = _reference_collisions(names, length, width, x, y, heading, valid, ci)
        assert sorted((ci + t, (a, b)) for a, b, t in onsets.tolist()) == sorted((s, p) for s, p, _ in want)
    assert found > 50  # the draws do collide


def test_plan_vehicles_on_a_route_start_on_the_routes_lane():
    scene = load_spec(SCENARIOS / "four_way_crossing.toml")
    policies = make_policies(scene, PolicyKind.CV)
    result = rollout(scene, policies)
    assert np.isfinite(result.tracking_error_m[scene.reactor, scene.current_index + 1:]).all()
    route = scene.context.routes[scene.reactor]
    road = MeasuredRoad(network=scene.network, vehicles=[], np_random=np.random.RandomState(0), record_history=False)
    position = np.array([scene.history.x_m[scene.reactor, -1], scene.history.y_m[scene.reactor, -1]])
    progress = RouteProgress(route, float(route.project(position)[0]))
    lanes = RouteLanes(route, scene.network)
    vehicle = PlanVehicle(road, position, float(scene.history.heading_rad[scene.reactor, -1]), 10.0, length_m=4.5,
                          width_m=2.0, controller=ControllerConfig(), exact=False, clock_s=0.0, dt_s=0.1,
                          progress=progress, lanes=lanes)
    assert vehicle.road is road
    assert vehicle.lane_index == lanes.lane_at(progress.s_m)
    assert vehicle.lane is scene.network.get_lane(vehicle.lane_index)


def _reference_boxes_overlap(a: Boxes, b: Boxes, tolerance_m: float = 1e-9) -> np.ndarray:
    """The separating-axis test on every pair, no centre-distance pre-test (the reference for it)."""
    offset = np.asarray(b.center_m, float) - np.asarray(a.center_m, float)
    heading_a, heading_b = np.asarray(a.heading_rad, float), np.asarray(b.heading_rad, float)
    half_a = (np.asarray(a.length_m, float) / 2, np.asarray(a.width_m, float) / 2)
    half_b = (np.asarray(b.length_m, float) / 2, np.asarray(b.width_m, float) / 2)

    def axes(h):
        return np.stack([np.cos(h), np.sin(h)], -1), np.stack([-np.sin(h), np.cos(h)], -1)

    def radius(ax, half, axis):
        return half[0] * np.abs(np.sum(ax[0] * axis, -1)) + half[1] * np.abs(np.sum(ax[1] * axis, -1))

    axes_a, axes_b = axes(heading_a), axes(heading_b)
    separated = np.zeros(np.broadcast_shapes(offset.shape[:-1], heading_a.shape, heading_b.shape, half_a[0].shape,
                                             half_b[0].shape), bool)
    for axis in (*axes_a, *axes_b):
        separated |= (np.abs(np.sum(offset * axis, -1)) - radius(axes_a, half_a, axis)
                      - radius(axes_b, half_b, axis)) >= -tolerance_m
    return ~separated


def test_boxes_overlap_pre_test_changes_no_answer():
    rng = np.random.default_rng(6)
    for spread_m in (3.0, 8.0, 40.0):  # mostly overlapping, mixed, mostly far apart
        a = rng.normal(0.0, spread_m, (50, 1, 2))
        b = rng.normal(0.0, spread_m, (1, 40, 2))
        ha, hb = rng.uniform(-4, 4, (50, 1)), rng.uniform(-4, 4, (1, 40))
        la, wa = rng.uniform(0.5, 6.0, (50, 1)), rng.uniform(0.5, 3.0, (50, 1))
        lb, wb = rng.uniform(0.5, 6.0, 40), rng.uniform(0.5, 3.0, 40)
        args = (Boxes(a, ha, la, wa), Boxes(b, hb, lb, wb))
        got, want = boxes_overlap(*args), _reference_boxes_overlap(*args)
        assert got.shape == want.shape == (50, 40) and np.array_equal(got, want)
    # touching (not overlapping), exactly at the pre-test's edge, NaN, and scalars
    assert not boxes_overlap(Boxes(np.zeros(2), 0.0, 4.0, 2.0), Boxes(np.array([4.0, 0.0]), 0.0, 4.0, 2.0))
    assert boxes_overlap(Boxes(np.zeros(2), 0.0, 4.0, 2.0), Boxes(np.array([3.9, 0.0]), 0.0, 4.0, 2.0))
    diagonal = np.hypot(4.0, 2.0)
    corner = np.array([diagonal, 0.0])  # corner to corner along the diagonals: within the pre-test's reach
    for heading in (np.arctan2(2.0, 4.0), np.arctan2(2.0, 4.0) - 1e-3):
        args = (Boxes(np.zeros(2), heading, 4.0, 2.0), Boxes(corner, heading + np.pi, 4.0, 2.0))
        assert boxes_overlap(*args) == _reference_boxes_overlap(*args)
    nan_args = (Boxes(np.array([[np.nan, 0.0], [50.0, 0.0]]), 0.0, 4.0, 2.0), Boxes(np.zeros(2), 0.0, 4.0, 2.0))
    assert np.array_equal(boxes_overlap(*nan_args), _reference_boxes_overlap(*nan_args))
