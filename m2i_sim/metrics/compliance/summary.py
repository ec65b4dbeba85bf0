"""One rollout's compliance for its (influencer, reactor) pair, combined into plain numbers."""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from m2i_sim.arrays import check_array
from m2i_sim.errors import ScenarioError
from m2i_sim.json_values import json_value
from m2i_sim.metrics.compliance.checks import check_dt, check_index, check_tracks
from m2i_sim.metrics.compliance.dynamics import (WAYMAX_ACCEL_LIMIT_MPS2, WAYMAX_CURVATURE_LIMIT_1PM, feasibility,
                                                 kinematics)
from m2i_sim.metrics.compliance.overlap import min_gap_m
from m2i_sim.metrics.compliance.pet import PetResult, post_encroachment
from m2i_sim.metrics.compliance.road import off_road
from m2i_sim.metrics.compliance.ttc import time_to_collision_s
from m2i_sim.metrics.road_edges import RoadEdges, off_road_wosac
from m2i_sim.scenario.geometry import Boxes, overlap_onsets


@dataclasses.dataclass(frozen=True)
class ComplianceSummary:
    """Scene compliance of one rollout for its (influencer, reactor) pair, as plain numbers.

    collided: the reactor overlaps some agent at some step; first_collision_s: the first such time
    (nan if none); pair_collision: the reactor overlaps the influencer at some step;
    num_colliding_pairs: pairs of any agents that overlap at some step.
    min_gap_m, min_ttc_s: of the pair over all steps (0 once they overlap; inf: never valid together /
    never on a collision course within the TTC horizon). pet: `post_encroachment` with a = influencer,
    b = reactor; pet_s and passed_first (0 for the influencer, 1 for the reactor, -1 for no conflict)
    are read off it.
    reactor_off_road_steps: None without a drivable area. reactor_off_road_wosac_steps: the steps off the
    road by Waymo's Sim Agents definition (`road_edges.off_road_wosac`), None without road edges.
    reactor_*: `feasibility` of the reactor.
    """

    influencer: int
    reactor: int
    collided: bool
    first_collision_s: float
    pair_collision: bool
    num_colliding_pairs: int
    min_gap_m: float
    min_ttc_s: float
    pet: PetResult
    reactor_off_road_steps: int | None
    reactor_max_accel_mps2: float
    reactor_max_abs_lon_accel_mps2: float
    reactor_max_abs_curvature_1pm: float
    reactor_max_jerk_mps3: float
    reactor_accel_ok: bool
    reactor_curvature_ok: bool
    reactor_off_road_wosac_steps: int | None = None

    @property
    def pet_s(self) -> float:
        return self.pet.pet_s

    @property
    def passed_first(self) -> int:
        return self.pet.first

    def as_dict(self) -> dict[str, object]:
        """JSON-ready fields (inf / nan -> None), with the PET as `pet_s` and `passed_first`."""
        out = {f.name: json_value(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "pet"}
        out["pet_s"], out["passed_first"] = json_value(self.pet_s), json_value(self.passed_first)
        return out


def _checked_onsets(value: object, n_agents: int, n_steps: int) -> np.ndarray:
    """`collision_onsets` checked: (K, 3) int rows (a, b, t) with 0 <= a < b < n_agents, 0 <= t < n_steps."""
    onsets = check_array("collision_onsets", value, ("K", 3), kinds="iu", error=ScenarioError).astype(np.int64)
    bad = ~((onsets[:, 0] >= 0) & (onsets[:, 0] < onsets[:, 1]) & (onsets[:, 1] < n_agents)
            & (onsets[:, 2] >= 0) & (onsets[:, 2] < n_steps))
    if bad.any():
        raise ScenarioError(f"collision_onsets: row {int(np.argmax(bad))} is {onsets[bad][0].tolist()}, expected "
                            f"(a, b, t) with 0 <= a < b < {n_agents} and 0 <= t < {n_steps}")
    return onsets


def compliance_summary(boxes: Boxes, velocity_mps: np.ndarray, valid: np.ndarray, dt_s: float, pair: tuple[int, int],
                       area: shapely.Geometry | None = None, *, ttc_horizon_s: float = 5.0,
                       paths_xy_m: tuple[np.ndarray | None, np.ndarray | None] | None = None,
                       off_road_tolerance_m2: float = 0.5, accel_limit_mps2: float = WAYMAX_ACCEL_LIMIT_MPS2,
                       curvature_limit_1pm: float = WAYMAX_CURVATURE_LIMIT_1PM,
                       road_edges: RoadEdges | None = None,
                       collision_onsets: np.ndarray | None = None) -> ComplianceSummary:
    """Compliance of one rollout of A agents over T steps, `pair` = (influencer, reactor).
    With `road_edges` the reactor's off-road steps are also counted by WOSAC's definition.

    `boxes`: the agents' footprints in the layout of tracks (not broadcast): center_m (A, T, 2),
    heading_rad (A, T), length_m and width_m (A,) metres; velocity_mps (A, T, 2); valid (A, T) bool.
    They are checked as `time_to_collision_s` checks its tracks (a bad one is named xy_m, heading_rad,
    length_m, width_m, velocity_mps or valid).
    `paths_xy_m` = (influencer path, reactor path), each (n, 2) or None, is passed to
    `post_encroachment` (see there: it lets a reactor that stops short still count as yielding).
    `collision_onsets`: (K, 3) int rows (a, b, t), a < b, the first step t (counted from the first
    of the arrays given) of each run of overlapping footprints, as a rollout's COLLISION events
    record them (`scenario.geometry.overlap_onsets`, which is called here when None).
    """
    xy, heading, length, width, valid, velocity = check_tracks(boxes.center_m, boxes.heading_rad, boxes.length_m,
                                                               boxes.width_m, valid, velocity_mps)
    dt_s = check_dt("dt_s", dt_s)
    n_agents = valid.shape[0]
    if len(pair) != 2:
        raise ScenarioError(f"pair: expected (influencer, reactor), got {pair!r}")
    inf_i, rea = check_index("pair[0]", pair[0], n_agents), check_index("pair[1]", pair[1], n_agents)
    if inf_i == rea:
        raise ScenarioError(f"pair: influencer and reactor must differ, got {pair!r}")
    args = (xy, heading, length, width, valid)

    onsets = (overlap_onsets(*args) if collision_onsets is None
              else _checked_onsets(collision_onsets, *valid.shape))  # (K, 3)
    reactor_onset_steps = onsets[(onsets[:, 0] == rea) | (onsets[:, 1] == rea), 2]  # (K_r,)
    pair_onsets = (onsets[:, 0] == min(inf_i, rea)) & (onsets[:, 1] == max(inf_i, rea))  # (K,)
    sub = [inf_i, rea]
    gap = min_gap_m(xy[sub], heading[sub], length[sub], width[sub], valid[sub])
    ttc = time_to_collision_s(xy[sub], heading[sub], velocity[sub], length[sub],
                              width[sub], valid[sub], horizon_s=ttc_horizon_s)
    paths = paths_xy_m if paths_xy_m is not None else (None, None)
    pet = post_encroachment(Boxes(xy[inf_i], heading[inf_i], length[inf_i], width[inf_i]), valid[inf_i],
                            Boxes(xy[rea], heading[rea], length[rea], width[rea]), valid[rea], dt_s,
                            path_a_xy_m=paths[0], path_b_xy_m=paths[1])
    off_road_steps = None
    if area is not None:
        off = off_road(*(x[[rea]] for x in args), area=area, tolerance_m2=off_road_tolerance_m2)
        off_road_steps = int(off.sum())
    wosac_steps = None
    if road_edges is not None:
        wosac_steps = int(off_road_wosac(*(x[[rea]] for x in args), edges=road_edges).sum())
    feas = feasibility(kinematics(xy[[rea]], valid[[rea]], dt_s), accel_limit_mps2, curvature_limit_1pm)
    return ComplianceSummary(
        influencer=inf_i, reactor=rea,
        collided=bool(len(reactor_onset_steps)),
        first_collision_s=(float(reactor_onset_steps.min() * dt_s) if len(reactor_onset_steps)
                           else float("nan")),
        pair_collision=bool(pair_onsets.any()),
        num_colliding_pairs=len({(a, b) for a, b, _ in onsets.tolist()}),
        min_gap_m=float(gap[0, 1]), min_ttc_s=float(ttc[0, 1].min(initial=np.inf)),
        pet=pet,
        reactor_off_road_steps=off_road_steps, reactor_off_road_wosac_steps=wosac_steps,
        reactor_max_accel_mps2=float(feas.max_accel_mps2[0]),
        reactor_max_abs_lon_accel_mps2=float(feas.max_abs_lon_accel_mps2[0]),
        reactor_max_abs_curvature_1pm=float(feas.max_abs_curvature_1pm[0]),
        reactor_max_jerk_mps3=float(feas.max_jerk_mps3[0]),
        reactor_accel_ok=bool(feas.accel_ok[0]), reactor_curvature_ok=bool(feas.curvature_ok[0]))
