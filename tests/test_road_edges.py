"""Road edges: the signed distance (WOSAC's convention), its road-side region, off-road as WOSAC defines it,
the edge orientation vote, and the real-map drivable area on the shared WOMD files (read from ../shared)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance import drivable_area, off_road
from m2i_sim.metrics.road_edges import RoadEdges, off_road_wosac
from m2i_sim.scenario.types import AgentType, RoadMap, RoadType
from m2i_sim.sim.womd_scene import LANE_WIDTH_M, clean_polyline
from m2i_sim.studies.drivable_area import oriented_edges, womd_drivable_area


# An edge along the x axis, heading +x: the road is on its left (y > 0).
STRAIGHT = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
# Heading +x then turning left (+y) at (10, 0): a left bend; the road is inside the corner.
LEFT_BEND = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
# A clockwise 10 m square: an island whose outside is road.
ISLAND = np.array([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0], [10.0, 0.0], [0.0, 0.0]])


def test_signed_distance_is_negative_on_the_left_and_exact():
    edges = RoadEdges.from_polylines([STRAIGHT])
    d = edges.signed_distance_m(np.array([[5.0, 2.0], [15.0, -3.0], [25.0, 4.0], [10.0, 0.0]]))
    np.testing.assert_allclose(d, [-2.0, 3.0, -np.hypot(5.0, 4.0), 0.0], atol=1e-12)
    far = edges.signed_distance_m(np.array([[5.0, 2.0], [5.0, 40.0]]), max_distance_m=10.0)
    assert far[0] == pytest.approx(-2.0) and np.isnan(far[1])


def test_the_outside_of_a_bend_is_decided_by_both_segments():
    left = RoadEdges.from_polylines([LEFT_BEND])
    # nearest to the corner vertex from outside (x > 10, y < 0): right of both segments, off the road
    assert left.signed_distance_m(np.array([[13.0, -4.0]]))[0] == pytest.approx(5.0)
    assert left.signed_distance_m(np.array([[7.0, 3.0]]))[0] < 0  # inside the corner
    right = RoadEdges.from_polylines([LEFT_BEND[::-1]])  # the same corner driven the other way: a right bend
    assert right.signed_distance_m(np.array([[13.0, -4.0]]))[0] == pytest.approx(-5.0)
    assert right.signed_distance_m(np.array([[7.0, 3.0]]))[0] > 0


def test_a_clockwise_ring_is_an_island():
    edges = RoadEdges.from_polylines([ISLAND])
    d = edges.signed_distance_m(np.array([[5.0, 5.0], [-3.0, 5.0], [-2.0, -2.0], [12.0, 13.0]]))
    assert d[0] == pytest.approx(5.0) and d[1] == pytest.approx(-3.0)
    # outside the corners (nearest point a vertex, where the ring closes for one of them)
    assert d[2] == pytest.approx(-np.hypot(2.0, 2.0)) and d[3] == pytest.approx(-np.hypot(2.0, 3.0))


def test_bad_edges_are_refused():
    with pytest.raises(ScenarioError, match="no road edge"):
        RoadEdges.from_polylines([np.array([[1.0, 1.0], [1.0, 1.0]])])
    with pytest.raises(ScenarioError, match="edges\\[0\\]"):
        RoadEdges.from_polylines([np.array([[0.0, np.nan], [1.0, 1.0]])])
    with pytest.raises(ScenarioError, match="NaN"):
        RoadEdges.from_polylines([STRAIGHT]).signed_distance_m(np.array([[np.nan, 0.0]]))


@pytest.mark.parametrize("polylines", [[STRAIGHT], [LEFT_BEND], [LEFT_BEND[::-1]], [ISLAND],
                                       [ISLAND, STRAIGHT + [0.0, -8.0], LEFT_BEND + [30.0, 0.0]]])
def test_the_road_side_region_is_where_the_signed_distance_is_not_positive(polylines):
    edges = RoadEdges.from_polylines(polylines)
    region = edges.road_side(reach_m=6.0, spacing_m=0.5)
    points = np.random.default_rng(0).uniform(-10.0, 45.0, size=(4000, 2))
    d = edges.signed_distance_m(points, max_distance_m=6.0)
    inside = shapely.contains_xy(region, points[:, 0], points[:, 1])
    clear = np.isfinite(d) & (np.abs(d) > 0.05) & (np.abs(d) < 5.95)
    assert (inside[clear] == (d[clear] < 0)).mean() >= 0.99
    assert not inside[np.isnan(d)].any()  # nothing beyond the reach


@pytest.mark.parametrize("clockwise", [True, False])
def test_a_ring_about_a_point_has_its_road_side_region(clockwise):
    """The vertices of a circle are co-circular, which makes GEOS's Voronoi diagram of the samples
    degenerate (cells overlapping and out of order: the road side of the anticlockwise ring, whose road is
    inside, took in 26% of its outside before the samples were nudged)."""
    phase = np.linspace(0.0, 2 * np.pi, 120)
    ring = 19.0 * np.stack([np.cos(phase), np.sin(phase)], axis=1)
    edges = RoadEdges.from_polylines([ring[::-1] if clockwise else ring])
    region = edges.road_side(reach_m=25.0)
    points = np.random.default_rng(1).uniform(-40.0, 40.0, size=(4000, 2))
    d = edges.signed_distance_m(points, max_distance_m=25.0)
    inside = shapely.contains_xy(region, points[:, 0], points[:, 1])
    clear = np.isfinite(d) & (np.abs(d) > 0.05)
    assert (inside[clear] == (d[clear] < 0)).mean() >= 0.99
    assert bool(shapely.contains_xy(region, 0.0, 0.0)) is not clockwise  # road inside it, or an island


def test_the_roundabout_read_as_a_real_map_has_a_drivable_area():
    """The roundabout family's map (its island a ring of edge samples about (0, 0)): its degenerate Voronoi
    cells clipped to self-touching polygons, which GEOS refused to intersect (a TopologyException); now
    the island is off the road and the ring and arms are on it."""
    from m2i_sim.scenario.synthetic.layouts import Family, layout_for

    area = womd_drivable_area(layout_for(Family.ROUNDABOUT).road_map)
    on = np.array([[15.6, 15.6], [60.0, 2.0], [60.0, -2.0]])  # the ring at 45 degrees; both lanes of an arm
    off = np.array([[0.0, 0.0], [5.0, 5.0], [60.0, 12.0]])  # the island; beside the arm
    assert shapely.contains_xy(area, on[:, 0], on[:, 1]).all()
    assert not shapely.contains_xy(area, off[:, 0], off[:, 1]).any()


def test_off_road_wosac_flags_any_corner_past_the_edge():
    edges = RoadEdges.from_polylines([STRAIGHT])
    # boxes 4 m x 2 m heading +x at y = 3 (clear), y = 0.9 (a 0.1 m sliver out), and an invalid step
    xy = np.array([[[5.0, 3.0], [5.0, 0.9], [5.0, -5.0]]])
    flags = off_road_wosac(xy, np.zeros((1, 3)), np.array([4.0]), np.array([2.0]),
                           np.array([[True, True, False]]), edges)
    np.testing.assert_array_equal(flags, [[False, True, False]])
    with pytest.raises(ScenarioError, match="xy_m"):
        off_road_wosac(xy[0], np.zeros((1, 3)), np.array([4.0]), np.array([2.0]), np.ones((1, 3), bool), edges)


def test_the_orientation_vote_reverses_an_edge_only_against_its_own_lanes():
    # two carriageways split by a 2 m median between y = -1 and y = 1; curbs at y = +-8
    north_curb = np.array([[40.0, 8.0], [0.0, 8.0]])  # road (y < 8) on its left: correct
    median_north = np.array([[0.0, 1.0], [40.0, 1.0]])  # road above on its left: correct
    median_south = np.array([[0.0, -1.0], [40.0, -1.0]])  # wrong: the road (y < -1) is on its right
    south_curb = np.array([[0.0, -8.0], [40.0, -8.0]])  # road (y > -8) on its left: correct
    lanes = [np.array([[0.0, y], [40.0, y]]) for y in (3.0, 6.0, -3.0, -6.0)]
    out = oriented_edges([north_curb, median_north, median_south, south_curb], lanes)
    np.testing.assert_array_equal(out[0], north_curb)
    np.testing.assert_array_equal(out[1], median_north)
    np.testing.assert_array_equal(out[2], median_south[::-1])
    np.testing.assert_array_equal(out[3], south_curb)


def test_logged_moving_vehicles_are_on_the_road_and_the_flags_agree_with_wosacs(shared_scenes):
    moving_total = moving_off = objects = agreeing = 0
    for scene in shared_scenes:
        tracks = scene.tracks
        xy = np.stack([tracks.x_m, tracks.y_m], axis=-1)
        area = womd_drivable_area(scene.road)
        ours = off_road(xy, tracks.heading_rad, tracks.length_m, tracks.width_m, tracks.valid, area).any(axis=1)
        edges = RoadEdges.from_polylines(scene.road.polylines_of_type(RoadType.ROAD_EDGE))
        wosac = off_road_wosac(xy, tracks.heading_rad, tracks.length_m, tracks.width_m, tracks.valid, edges).any(axis=1)
        seen = np.where(tracks.valid[..., None], xy, np.nan)
        span = np.nanmax(seen, axis=1) - np.nanmin(seen, axis=1)
        moving = (tracks.agent_type == AgentType.VEHICLE) & (np.hypot(*span.T) > 2.0)
        moving_total += int(moving.sum())
        moving_off += int(ours[moving].sum())
        objects += len(ours)
        agreeing += int((ours == wosac).sum())
    assert moving_total >= 50
    assert moving_off / moving_total <= 0.05, (moving_off, moving_total)
    assert agreeing / objects >= 0.95, (agreeing, objects)


def test_a_map_without_road_edges_is_its_lanes(shared_scenes):
    road = shared_scenes[0].road
    keep = road.polyline_type != RoadType.ROAD_EDGE
    lanes_only = RoadMap.from_polylines([road.polyline(i) for i in np.flatnonzero(keep)],
                                        [RoadType(int(t)) for t in road.polyline_type[keep]],
                                        [int(i) for i in road.polyline_id[keep]])
    with_edges, without = womd_drivable_area(road), womd_drivable_area(lanes_only)
    lanes = [p for p in (clean_polyline(p) for p in road.polylines_of_type(RoadType.LANE_CENTER)) if p is not None]
    assert without.area == pytest.approx(drivable_area(lanes, LANE_WIDTH_M / 2).area, rel=1e-9)
    assert with_edges.area > 1.2 * without.area  # the edges add shoulders, parking lanes, the junction's corners
