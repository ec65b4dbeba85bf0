"""The drivable area of a scene's map, for the off-road check.

Synthetic scenes: every lane centre widened to a lane. Real (WOMD) scenes: the region the road
edges bound, the lanes where no edge is near (`womd_drivable_area`).
"""

from __future__ import annotations

import numpy as np
import shapely

from m2i_sim.errors import SpecError
from m2i_sim.metrics.compliance import drivable_area
from m2i_sim.metrics.road_edges import RoadEdges
from m2i_sim.scenario.synthetic import layouts
from m2i_sim.scenario.types import RoadMap, RoadType
from m2i_sim.sim.scene import SimScene
from m2i_sim.sim.womd_scene import LANE_WIDTH_M, clean_polyline

EDGE_REACH_M = 25.0  # within this distance of a road edge the nearest edge decides; farther, the lanes do
EDGE_ORIENT_RADIUS_M = 8.0  # lane points this close to their nearest edge vote on which side of it the road is
LANE_SAMPLE_M = 2.0  # lane centres are resampled this finely for the vote


def scene_drivable_area(scene: SimScene) -> shapely.Geometry:
    """The drivable area. Synthetic scenes: every lane centre of the map widened to a lane. Real scenes
    (no synthetic routes): the road side of the road edges, and the lanes far from every edge
    (`womd_drivable_area`; the lanes alone where the map has no road edge)."""
    if scene.context.synthetic is None:
        return womd_drivable_area(scene.context.road)
    lanes = scene.context.road.polylines_of_type(RoadType.LANE_CENTER)
    return drivable_area(lanes, layouts.LANE_WIDTH_M / 2)


def scene_road_edges(scene: SimScene) -> RoadEdges | None:
    """A real scene's road edges as they come (WOSAC's off-road test reads them so), or None (a synthetic
    scene, or a map without road edges)."""
    if scene.context.synthetic is not None:
        return None
    edges = _clean_polylines(scene.context.road, RoadType.ROAD_EDGE)
    return RoadEdges.from_polylines(edges) if edges else None


def _clean_polylines(road: RoadMap, kind: RoadType) -> list[np.ndarray]:
    """The map's polylines of one type, cleaned (`clean_polyline`), the degenerate ones left out."""
    return [pts for pts in (clean_polyline(p) for p in road.polylines_of_type(kind)) if pts is not None]


def oriented_edges(edges: list[np.ndarray], lanes: list[np.ndarray]) -> list[np.ndarray]:
    """The edges with the road on their left: WOMD's convention (its Sim Agents off-road metric relies on
    it), kept unless the lane centre points whose nearest edge this one is, within
    `EDGE_ORIENT_RADIUS_M`, lie mostly on its right (then it is reversed: a converted map may orient its
    edges otherwise). Only the points nearest to an edge vote on it, so lanes across a median vote on
    their own side's edge, not on the far one."""
    if not edges or not lanes:
        return list(edges)
    lane_xy = np.concatenate([_resampled(lane, LANE_SAMPLE_M) for lane in lanes])
    road = RoadEdges.from_polylines(edges)
    _, segment, signed = road.nearest(lane_xy, EDGE_ORIENT_RADIUS_M)
    votes_left = np.bincount(road.edge[segment], weights=signed < 0, minlength=len(edges))
    votes_right = np.bincount(road.edge[segment], weights=signed > 0, minlength=len(edges))
    return [e[::-1] if votes_right[k] > votes_left[k] else e for k, e in enumerate(edges)]


def _resampled(polyline: np.ndarray, step_m: float) -> np.ndarray:
    """The polyline's points every `step_m` of arc length (its ends included)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    at = np.append(np.arange(0.0, s[-1], step_m), s[-1])
    return np.stack([np.interp(at, s, polyline[:, 0]), np.interp(at, s, polyline[:, 1])], axis=1)


def womd_drivable_area(road: RoadMap, lane_width_m: float = LANE_WIDTH_M,
                       edge_reach_m: float = EDGE_REACH_M) -> shapely.Geometry:
    """The drivable area of a real map, bounded by its road edges:

        area = road_side(edges, edge_reach_m) | (lanes - within edge_reach_m of an edge)

    Within `edge_reach_m` of a road edge, a point is road when it lies on the road side (the left, WOMD's
    convention; see `oriented_edges`) of its nearest edge (`metrics.road_edges.RoadEdges.road_side`): the
    region the edges bound, shoulders, parking lanes and wide lanes included, islands and medians cut out,
    as Waymo's Sim Agents metric sees it. Farther from every edge (the middle of a very wide road, a gap
    in the edges, past the map's crop) the lanes decide: every lane centre widened to `lane_width_m`. A
    map without road edges is its lanes alone.
    """
    lanes = _clean_polylines(road, RoadType.LANE_CENTER)
    edges = _clean_polylines(road, RoadType.ROAD_EDGE)
    if not lanes:
        raise SpecError("road: the map has no lane centre to drive on")
    area = drivable_area(lanes, lane_width_m / 2)
    if edges:
        edges = oriented_edges(edges, lanes)
        near = shapely.buffer(shapely.multilinestrings([shapely.linestrings(e) for e in edges]), edge_reach_m)
        region = RoadEdges.from_polylines(edges).road_side(edge_reach_m)
        area = shapely.union(region, shapely.difference(area, near))
    shapely.prepare(area)
    return area
