"""Scoring a `Rollout`: scene compliance of its reactor, and fidelity against the oracle reactor.

This is the "extract from a rollout" half; the maths lives in `metrics.compliance` and
`metrics.counterfactual` as pure functions on arrays. Only the closed-loop part (from "now" on)
is scored.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import shapely

from m2i_sim.metrics.compliance import (
    ComplianceSummary,
    compliance_summary,
    post_encroachment,
)
from m2i_sim.metrics.counterfactual import (
    CounterfactualComparison,
    counterfactual_comparison,
)
from m2i_sim.metrics.road_edges import RoadEdges
from m2i_sim.metrics.rollout_events import fallback_share
from m2i_sim.sim.scene import SimScene
from m2i_sim.sim.types import Rollout

PATH_AHEAD_M = 150.0


def path_ahead(scene: SimScene, agent: int, rollout: Rollout) -> np.ndarray | None:
    """The agent's route from where it is now, for the PET conflict area."""
    route = scene.context.routes[agent]
    if route is None:
        return None
    ci = rollout.current_index
    s_now = float(route.project(np.array([rollout.x_m[agent, ci], rollout.y_m[agent, ci]]))[0])
    s = np.arange(max(s_now - 5.0, 0.0), min(s_now + PATH_AHEAD_M, route.length_m), 1.0)
    x, y, _ = route.pose_at(s)
    return np.stack([x, y], axis=-1)


@dataclasses.dataclass(frozen=True)
class RolloutScore:
    """One rollout, scored. `compliance` is the reactor's scene compliance; `fidelity` compares it with
    the oracle reactor under the same influencer plan (None when no reference was given)."""

    compliance: ComplianceSummary
    fidelity: CounterfactualComparison | None
    reactor_collided: bool
    tracking_error_m: float
    wall_time_s: float
    real_time_factor: float
    fallback_share: float | None = None  # share of a learned reactor's replans that took a fallback plan

    def as_dict(self) -> dict[str, object]:
        c = self.compliance.as_dict()
        out: dict[str, object] = {
            "reactor_collided": self.reactor_collided,
            "passed_first": {0: "influencer", 1: "reactor"}.get(self.compliance.passed_first, "none"),
            "pet_s": c["pet_s"], "min_gap_m": c["min_gap_m"], "min_ttc_s": c["min_ttc_s"],
            "reactor_offroad": (None if self.compliance.reactor_off_road_steps is None
                                else self.compliance.reactor_off_road_steps > 0),
            "reactor_offroad_wosac": (None if self.compliance.reactor_off_road_wosac_steps is None
                                      else self.compliance.reactor_off_road_wosac_steps > 0),
            "reactor_feasible": bool(self.compliance.reactor_accel_ok and self.compliance.reactor_curvature_ok),
            "reactor_max_accel_mps2": c["reactor_max_accel_mps2"],
            "reactor_max_abs_curvature_1pm": c["reactor_max_abs_curvature_1pm"],
            "tracking_error_m": None if math.isnan(self.tracking_error_m) else self.tracking_error_m,
            "wall_time_s": self.wall_time_s, "real_time_factor": self.real_time_factor,
            "reactor_fallback_share": self.fallback_share,
        }
        if self.fidelity is not None:
            f = self.fidelity
            out.update({"fidelity_ade_m": f.ade_m, "fidelity_fde_m": f.fde_m, "order_agrees": f.order_agrees,
                        "oracle_passed_first": {0: "influencer", 1: "reactor"}.get(f.reference_first, "none"),
                        "pet_abs_difference_s": None if math.isnan(f.pet_difference_s) else abs(f.pet_difference_s)})
        return out


def _future(rollout: Rollout):
    cut = slice(rollout.current_index, None)
    return (rollout.xy_m[:, cut], rollout.heading_rad[:, cut], rollout.velocity_mps[:, cut], rollout.valid[:, cut])


def score_rollout(scene: SimScene, rollout: Rollout, reference: Rollout | None = None,
                  area: shapely.Geometry | None = None, road_edges: RoadEdges | None = None) -> RolloutScore:
    """Compliance of the rollout's reactor, and (with `reference`, the oracle reactor's rollout of the
    same scene and plan) its counterfactual fidelity. `road_edges` (real maps: `scene_road_edges`) adds
    the off-road test by WOSAC's definition (`reactor_offroad_wosac`) beside the default one."""
    pair = (rollout.influencer, rollout.reactor)
    paths = (path_ahead(scene, pair[0], rollout), path_ahead(scene, pair[1], rollout))
    xy, heading, velocity, valid = _future(rollout)
    compliance = compliance_summary(xy, heading, velocity, rollout.length_m, rollout.width_m, valid, rollout.t_s[1]
                                    - rollout.t_s[0], pair, area, paths_xy_m=paths, road_edges=road_edges)
    fidelity = None
    if reference is not None:
        rxy, rheading, _, rvalid = _future(reference)
        dt = float(reference.t_s[1] - reference.t_s[0])
        ref_pet = post_encroachment(rxy[pair[0]], rheading[pair[0]], float(reference.length_m[pair[0]]),
                                    float(reference.width_m[pair[0]]), rvalid[pair[0]], rxy[pair[1]],
                                    rheading[pair[1]], float(reference.length_m[pair[1]]),
                                    float(reference.width_m[pair[1]]), rvalid[pair[1]], dt,
                                    path_a_xy_m=paths[0], path_b_xy_m=paths[1])
        fidelity = counterfactual_comparison(xy[pair[1]], valid[pair[1]], rxy[pair[1]], rvalid[pair[1]],
                                             compliance.pet, ref_pet)
    collided = bool(compliance.collided)
    errors = rollout.tracking_error_m[rollout.reactor]
    tracking = float(np.nanmean(errors)) if np.isfinite(errors).any() else float("nan")
    horizon_s = float(rollout.t_s[-1] - rollout.t_s[rollout.current_index])
    return RolloutScore(compliance, fidelity, collided, tracking, rollout.wall_time_s,
                        horizon_s / max(rollout.wall_time_s, 1e-9), fallback_share(rollout))

