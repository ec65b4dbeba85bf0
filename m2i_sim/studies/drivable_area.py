"""The drivable area of a scene's map, for the off-road check.

Synthetic scenes: every lane centre widened to a lane. Real (WOMD) scenes: the lanes cut back at
the road edges and widened up to them (`womd_drivable_area`).
"""

from __future__ import annotations

import numpy as np
import shapely

from m2i_sim.errors import SpecError
from m2i_sim.metrics.compliance import drivable_area
from m2i_sim.scenario.synthetic import layouts
from m2i_sim.scenario.types import RoadMap, RoadType
from m2i_sim.sim.scene import SimScene
from m2i_sim.sim.womd_scene import DUPLICATE_POINT_M, LANE_WIDTH_M, clean_polyline

EDGE_STRIP_M = LANE_WIDTH_M / 2  # how far either side of a road edge the edge decides (see womd_drivable_area)
EDGE_ORIENT_RADIUS_M = 8.0  # lane points this close to an edge vote on which side of it the road is


def scene_drivable_area(scene: SimScene) -> shapely.Geometry:
    """The drivable area. Synthetic scenes: every lane centre of the map widened to a lane. Real scenes
    (no synthetic routes): those lanes cut back at the road edges and widened up to them
    (`womd_drivable_area`; the lanes alone where the map has no road edge)."""
    if scene.context.synthetic is None:
        return womd_drivable_area(scene.context.road)
    lanes = scene.context.road.polylines_of_type(RoadType.LANE_CENTER)
    return drivable_area(lanes, layouts.LANE_WIDTH_M / 2)



def _oriented_edge(edge: np.ndarray, lane_points: shapely.STRtree, lane_xy: np.ndarray) -> np.ndarray:
    """The edge with the road on its left: WOMD's convention, kept unless the lane points within
    `EDGE_ORIENT_RADIUS_M` lie mostly on its right (then it is reversed)."""
    line = shapely.linestrings(edge)
    near = lane_points.query(line, predicate="dwithin", distance=EDGE_ORIENT_RADIUS_M)
    if not len(near):
        return edge
    points = shapely.points(lane_xy[near])
    s = shapely.line_locate_point(line, points)
    ahead = shapely.get_coordinates(shapely.line_interpolate_point(line, s + 0.1))
    behind = shapely.get_coordinates(shapely.line_interpolate_point(line, np.maximum(s - 0.1, 0.0)))
    direction, offset = ahead - behind, lane_xy[near] - behind
    cross = direction[:, 0] * offset[:, 1] - direction[:, 1] * offset[:, 0]
    return edge[::-1] if (cross < 0).sum() > (cross > 0).sum() else edge


def _edge_strips(edge: np.ndarray, width_m: float) -> tuple[shapely.Geometry, shapely.Geometry]:
    """The `width_m` strips on the left (road) and the right (off-road) side of an edge.

    A closed edge (an island, a median, a block's outline) is split into its inside and outside
    bands instead (GEOS's single-sided buffer of a closed line covers both sides): counter-clockwise
    rings have the road inside, clockwise ones outside.
    """
    line = shapely.linestrings(edge)
    if len(edge) >= 4 and np.linalg.norm(edge[0] - edge[-1]) <= DUPLICATE_POINT_M:
        band = shapely.buffer(line, width_m, cap_style="flat")
        inside = shapely.make_valid(shapely.polygons(edge))
        inner, outer = shapely.intersection(band, inside), shapely.difference(band, inside)
        return (inner, outer) if shapely.is_ccw(shapely.linearrings(edge)) else (outer, inner)
    return (shapely.buffer(line, width_m, single_sided=True), shapely.buffer(line, -width_m, single_sided=True))


def womd_drivable_area(road: RoadMap, lane_width_m: float = LANE_WIDTH_M,
                       edge_strip_m: float = EDGE_STRIP_M) -> shapely.Geometry:
    """The drivable area of a real map, with its road edges as the limit:

        area = (lanes - off_strips) | on_strips

    lanes: every lane centre widened to `lane_width_m` (`metrics.compliance.drivable_area`);
    on_strips / off_strips: the `edge_strip_m` wide strips on the road side and on the other side of
    every road edge. WOMD orients road edges with the road on their left (port side), the convention
    of its Sim Agents off-road metric; an edge whose nearby lane centres lie mostly on its right is
    reversed first. So within a strip of an edge, the edge decides (a lane widened past a curb is cut
    back there, the shoulder up to the curb is added); farther from every edge, the lanes decide;
    where two strips overlap (a narrow median between two carriageways) the road side wins. The
    strips end flat at the edge's end points, so a gap in the edges (a driveway, the map's crop)
    leaves the lanes in charge there. A map without road edges is its lanes alone.
    """
    lanes = [pts for pts in (clean_polyline(p) for p in road.polylines_of_type(RoadType.LANE_CENTER))
             if pts is not None]
    edges = [pts for pts in (clean_polyline(p) for p in road.polylines_of_type(RoadType.ROAD_EDGE))
             if pts is not None]
    if not lanes:
        raise SpecError("road: the map has no lane centre to drive on")
    area = drivable_area(lanes, lane_width_m / 2)
    if edges:
        lane_xy = np.concatenate(lanes)
        tree = shapely.STRtree(shapely.points(lane_xy))
        strips = [_edge_strips(_oriented_edge(e, tree, lane_xy), edge_strip_m) for e in edges]
        on = shapely.union_all([strip[0] for strip in strips])
        off = shapely.union_all([strip[1] for strip in strips])
        area = shapely.union(shapely.difference(area, off), on)
    shapely.prepare(area)
    return area
