"""Signed distance to a map's road edges, and off-road as Waymo's Sim Agents challenge (WOSAC) defines it.

Road edges are polylines with the road on their left (port side), WOMD's convention. The signed
distance of a point is its distance to the nearest edge segment, positive when the point lies on
that segment's right (off the road), negative on its left. Where the nearest point of the edges is
a vertex shared by two segments (the outside of a bend), the side is decided by both: at a left
bend the point is on the road only when it is left of both segments, at a right bend when it is
left of either (a closed edge, whose first and last points meet, bends there too).

`off_road_wosac` flags a box when any of its four corners has a positive signed distance: WOSAC's
off-road feature (`map_metric_features.compute_distance_to_road_edge`, threshold 0). The
project's default off-road test (`compliance.off_road`, against a drivable area) allows 0.5 m^2 of the
box out instead; both are reported on real maps. WOSAC also stretches heights to tell over- from
underpasses; the project's maps are 2-D, so a bridge's edges count where they cross.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import shapely

from m2i_sim.arrays import check_array
from m2i_sim.errors import ScenarioError
from m2i_sim.scenario.geometry import box_corners

CLOSED_EDGE_M = 1.0  # an edge whose first and last points are this close is a ring (WOSAC: 1 m^2)
VORONOI_NUDGE_M = 1e-4  # road_side: how far samples are nudged where their Voronoi diagram is degenerate


@dataclasses.dataclass(frozen=True, eq=False)
class RoadEdges:
    """Road edges as segments, indexed for nearest-segment queries.

    Attributes (S segments):
      start_m, end_m: (S, 2) segment end points.
      previous, following: (S,) the segment before / after in the same edge (a ring wraps), -1 where none.
      edge:      (S,) which of the polylines given each segment belongs to.
      tree: shapely STRtree over the segments.
    """

    start_m: np.ndarray
    end_m: np.ndarray
    previous: np.ndarray
    following: np.ndarray
    edge: np.ndarray
    tree: shapely.STRtree

    @property
    def num_segments(self) -> int:
        return int(self.start_m.shape[0])

    @staticmethod
    def from_polylines(edges: Sequence[np.ndarray]) -> RoadEdges:
        """Segments of (n_i, 2) edge polylines (repeated vertices dropped, edges of fewer than two distinct
        points skipped). No segment at all is a `ScenarioError`."""
        starts, ends, previous, following, owner = [], [], [], [], []
        count = 0
        for k, edge in enumerate(edges):
            pts = np.asarray(edge, np.float64)
            if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
                raise ScenarioError(f"edges[{k}]: expected finite (n, 2) points, got shape {pts.shape}")
            if len(pts) > 1:
                pts = pts[np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])]
            n = len(pts) - 1
            if n < 1:
                continue
            ring = n >= 2 and np.linalg.norm(pts[0] - pts[-1]) <= CLOSED_EDGE_M
            index = count + np.arange(n)
            before, after = index - 1, index + 1
            before[0], after[-1] = (index[-1], index[0]) if ring else (-1, -1)
            starts.append(pts[:-1])
            ends.append(pts[1:])
            previous.append(before)
            following.append(after)
            owner.append(np.full(n, k))
            count += n
        if not count:
            raise ScenarioError("edges: no road edge with two distinct points")
        start, end = np.concatenate(starts), np.concatenate(ends)
        tree = shapely.STRtree(shapely.linestrings(np.stack([start, end], axis=1)))
        return RoadEdges(start, end, np.concatenate(previous), np.concatenate(following), np.concatenate(owner), tree)

    def signed_distance_m(self, points_m: np.ndarray, max_distance_m: float | None = None) -> np.ndarray:
        """(N, 2) points -> (N,) signed distance to the nearest edge segment (positive: off the road);
        NaN for points farther than `max_distance_m` from every edge (a faster search when given)."""
        found, _, signed = self.nearest(points_m, max_distance_m)
        out = np.full(np.asarray(points_m).reshape(-1, 2).shape[0], np.nan)
        out[found] = signed
        return out

    def nearest(self, points_m: np.ndarray, max_distance_m: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 2) points -> (found (M,) indices of the points with an edge within `max_distance_m` (all when
        None), their nearest segments (M,), their signed distances (M,))."""
        pts = np.asarray(points_m, np.float64).reshape(-1, 2)
        if not len(pts):
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        if not np.isfinite(pts).all():
            raise ScenarioError("points_m: NaN or infinite coordinates")
        found, segment = self.tree.query_nearest(shapely.points(pts), max_distance=max_distance_m,
                                                 all_matches=False)
        return found, segment, self._signed(pts[found], segment)

    def _signed(self, pts: np.ndarray, segment: np.ndarray) -> np.ndarray:
        """Signed distances of (N, 2) points to their nearest segments (N,)."""
        a, b = self.start_m[segment], self.end_m[segment]
        ab = b - a
        t = np.clip(((pts - a) * ab).sum(axis=1) / (ab * ab).sum(axis=1), 0.0, 1.0)
        distance = np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)
        left = _cross(ab, pts - a) > 0
        # at a shared vertex, the neighbouring segment there decides with this one
        for at_vertex, neighbour, before in ((t <= 0.0, self.previous, True), (t >= 1.0, self.following, False)):
            use = at_vertex & (neighbour[segment] >= 0)
            if not use.any():
                continue
            o = neighbour[segment[use]]
            o_dir = self.end_m[o] - self.start_m[o]
            other_left = _cross(o_dir, pts[use] - self.start_m[o]) > 0
            incoming, outgoing = (o_dir, ab[use]) if before else (ab[use], o_dir)
            left_bend = _cross(incoming, outgoing) > 0
            left[use] = np.where(left_bend, left[use] & other_left, left[use] | other_left)
        return np.where(left, -distance, distance)

    def road_side(self, reach_m: float, spacing_m: float = 0.5) -> shapely.Geometry:
        """The points within `reach_m` of the edges that lie on the road side of their nearest edge, as one
        geometry: where `signed_distance_m(p, reach_m) <= 0`.

        Built from the Voronoi cells of the edges sampled every `spacing_m` (a cell holds the points nearest
        to its sample, so nearest to that sample's segment, to within the spacing): each cell, cut to the
        disk of radius `reach_m` around its sample, keeps the part on its segment's road side (the half-plane
        left of the segment line; at a vertex the bend rule of the module docstring combines the two
        half-planes). Exact along the edges themselves, where the half-plane boundary is the edge.
        """
        if not (reach_m > 0 and spacing_m > 0):
            raise ScenarioError(f"reach_m, spacing_m: expected > 0, got {reach_m}, {spacing_m}")
        samples, halfplanes = [], []
        reach = float(reach_m) + 2 * float(spacing_m)  # half-planes reach past every clipped cell
        side = _half_planes(self.start_m, self.end_m, reach)  # (S,) polygons
        for k in range(self.num_segments):
            a, b = self.start_m[k], self.end_m[k]
            n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing_m)))
            fractions = np.arange(n) / n
            samples.append(a + fractions[:, None] * (b - a))
            before = self.previous[k]
            if before < 0:
                first = side[k]
            else:
                left_bend = _cross((self.end_m[before] - self.start_m[before])[None], (b - a)[None])[0] > 0
                first = (shapely.intersection if left_bend else shapely.union)(side[before], side[k])
            halfplanes.extend([first] + [side[k]] * (n - 1))
            if self.following[k] < 0:  # an edge's last point
                samples.append(b[None])
                halfplanes.append(side[k])
        points = np.concatenate(samples)
        points, unique = np.unique(points, axis=0, return_index=True)  # a ring's closing point is its first
        halfplanes = np.asarray(halfplanes, dtype=object)[unique]
        lo, hi = points.min(axis=0) - 2 * reach, points.max(axis=0) + 2 * reach
        cells = _voronoi_cells(points, shapely.box(*lo, *hi))
        disks = shapely.buffer(shapely.points(points), float(reach_m), quad_segs=4)
        pieces = shapely.intersection(shapely.intersection(cells, disks), halfplanes)
        return shapely.union_all(pieces[~shapely.is_empty(pieces)])


def _voronoi_cells(points: np.ndarray, extent: shapely.Geometry) -> np.ndarray:
    """(N,) the Voronoi cell of each of the (N, 2) distinct points, in their order, within `extent`.

    Points on one circle (the vertices of a ring edge sampled about its centre) make GEOS's diagram
    degenerate: cells come back overlapping, out of order or self-touching (a 19 m ring's road side then
    took in its outside; about (0, 0) GEOS raised a TopologyException). When some cell is invalid or does
    not hold its own point, the diagram is redrawn from the points nudged by up to `VORONOI_NUDGE_M` (from
    a fixed generator), which breaks the tie; each cell then stands for its original point."""
    def diagram(sites: np.ndarray) -> np.ndarray:
        return shapely.get_parts(shapely.voronoi_polygons(shapely.multipoints(sites), ordered=True,
                                                          extend_to=extent))

    def sound(cells: np.ndarray, sites: np.ndarray) -> bool:
        return (len(cells) == len(sites) and bool(shapely.is_valid(cells).all())
                and bool(shapely.contains_xy(cells, sites[:, 0], sites[:, 1]).all()))

    cells = diagram(points)
    if sound(cells, points):
        return cells
    nudged = points + VORONOI_NUDGE_M * np.random.default_rng(0).uniform(-1.0, 1.0, points.shape)
    cells = diagram(nudged)
    if not sound(cells, nudged):
        raise ScenarioError(f"road edges: no Voronoi diagram of their {len(points)} samples holds each sample "
                            f"in its own cell")
    return cells


def _half_planes(start_m: np.ndarray, end_m: np.ndarray, reach_m: float) -> np.ndarray:
    """(S,) rectangles covering `reach_m` to the left of each segment's line, `reach_m` beyond its ends."""
    d = end_m - start_m
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)  # the left normal
    a, b = start_m - reach_m * d, end_m + reach_m * d
    return shapely.polygons(np.stack([a, b, b + reach_m * n, a + reach_m * n], axis=1))


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]


def off_road_wosac(xy_m: np.ndarray, heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                   valid: np.ndarray, edges: RoadEdges) -> np.ndarray:
    """(A, T) bool: some corner of the box is on the off-road side of its nearest road edge (WOSAC's
    definition); False at invalid steps. Shapes as `compliance.off_road`."""
    dims: dict[str, int] = {}
    xy = check_array("xy_m", xy_m, ("A", "T", 2), dtype=np.float64, dims=dims, finite=False,
                     error=ScenarioError)  # (A, T, 2)
    valid = check_array("valid", valid, ("A", "T"), dtype=bool, dims=dims, error=ScenarioError)  # (A, T)
    a, t = np.nonzero(valid)
    out = np.zeros(valid.shape, bool)
    if not len(a):
        return out
    corners = box_corners(xy[a, t, 0], xy[a, t, 1], np.asarray(heading_rad, np.float64)[a, t],
                          np.asarray(length_m, np.float64)[a], np.asarray(width_m, np.float64)[a])  # (N, 4, 2)
    distance = edges.signed_distance_m(corners.reshape(-1, 2)).reshape(len(a), 4)
    out[a, t] = (distance > 0).any(axis=1)
    return out
