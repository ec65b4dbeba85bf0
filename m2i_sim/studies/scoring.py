"""Scoring a `Rollout`: scene compliance of its reactor, and fidelity against the oracle reactor.

The maths lives in `metrics.compliance` and `metrics.counterfactual` as pure functions on arrays,
reached through the thin adapters of `metrics.rollout_metrics`; here are the scene's part of it
(the pair's routes ahead of "now", for the PET conflict area) and the combined score. Only the
closed-loop part (from "now" on) is scored. Each result is computed once per rollout: a
`SceneScoring` finds a scene's paths once for all its rollouts (and its plan variants', which share
its history), the collisions are the rollout's own COLLISION events, and a reference's PET or
compliance, once computed, is handed on (`score(..., reference_pet=...)`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import shapely

from m2i_sim.metrics.compliance import ComplianceSummary, PetResult
from m2i_sim.metrics.counterfactual import CounterfactualComparison
from m2i_sim.metrics.road_edges import RoadEdges
from m2i_sim.metrics.rollout_events import fallback_share
from m2i_sim.metrics.rollout_metrics import (Paths, rollout_compliance, rollout_fidelity, rollout_pet,
                                             rollout_wosac_interaction)
from m2i_sim.sim.scene import SimScene
from m2i_sim.sim.types import Rollout

PATH_AHEAD_M = 150.0


def path_ahead(scene: SimScene, agent: int) -> np.ndarray | None:
    """The agent's route from where it is now (the scene's history at "now"), for the PET conflict
    area; None without a route."""
    route = scene.context.routes[agent]
    if route is None:
        return None
    history, ci = scene.history, scene.current_index
    s_now = float(route.project(np.array([history.x_m[agent, ci], history.y_m[agent, ci]]))[0])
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
    # WOSAC's definitions (metrics.wosac_interaction): rounded-corner collision, TTC to the object in front
    reactor_collided_wosac: bool = False
    min_ttc_wosac_s: float = math.inf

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
            "reactor_collided_wosac": self.reactor_collided_wosac, "min_ttc_wosac_s": self.min_ttc_wosac_s,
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


@dataclasses.dataclass(frozen=True, eq=False)
class SceneScoring:
    """What scoring a scene's rollouts needs besides the rollouts, found once: the pair's paths ahead
    of "now" (`path_ahead`; plan variants of the scene share them: same history and routes), the
    drivable area and, on real maps, the road edges (WOSAC's off-road test)."""

    paths_xy_m: Paths
    area: shapely.Geometry | None = None
    road_edges: RoadEdges | None = None

    @staticmethod
    def of(scene: SimScene, area: shapely.Geometry | None = None, road_edges: RoadEdges | None = None) -> SceneScoring:
        return SceneScoring((path_ahead(scene, scene.influencer), path_ahead(scene, scene.reactor)), area, road_edges)

    def compliance(self, rollout: Rollout) -> ComplianceSummary:
        """The reactor's scene compliance (`rollout_metrics.rollout_compliance`)."""
        return rollout_compliance(rollout, self.paths_xy_m, self.area, self.road_edges)

    def pet(self, rollout: Rollout) -> PetResult:
        """The pair's PET alone (what a reference contributes to another rollout's fidelity)."""
        return rollout_pet(rollout, self.paths_xy_m)

    def score(self, rollout: Rollout, reference: Rollout | None = None, *,
              compliance: ComplianceSummary | None = None, reference_pet: PetResult | None = None) -> RolloutScore:
        """The rollout's score, against `reference` (the oracle reactor's rollout of the same scene and
        plan) when given. `compliance` (the rollout's) and `reference_pet` (the reference's, e.g. its
        compliance's `pet`) are used as given, computed here otherwise."""
        if compliance is None:
            compliance = self.compliance(rollout)
        fidelity = None
        if reference is not None:
            if reference_pet is None:
                reference_pet = compliance.pet if reference is rollout else self.pet(reference)
            fidelity = rollout_fidelity(rollout, reference, compliance.pet, reference_pet)
        errors = rollout.tracking_error_m[rollout.reactor]
        tracking = float(np.nanmean(errors)) if np.isfinite(errors).any() else float("nan")
        horizon_s = float(rollout.t_s[-1] - rollout.t_s[rollout.current_index])
        collided_wosac, ttc_wosac_s = rollout_wosac_interaction(rollout)
        return RolloutScore(compliance, fidelity, bool(compliance.collided), tracking, rollout.wall_time_s,
                            horizon_s / max(rollout.wall_time_s, 1e-9), fallback_share(rollout),
                            collided_wosac, ttc_wosac_s)


def score_rollout(scene: SimScene, rollout: Rollout, reference: Rollout | None = None,
                  area: shapely.Geometry | None = None, road_edges: RoadEdges | None = None) -> RolloutScore:
    """Compliance of the rollout's reactor, and (with `reference`, the oracle reactor's rollout of the
    same scene and plan) its counterfactual fidelity. `road_edges` (real maps: `scene_road_edges`) adds
    the off-road test by WOSAC's definition (`reactor_offroad_wosac`) beside the default one. Scoring
    several rollouts of a scene: `SceneScoring`."""
    return SceneScoring.of(scene, area, road_edges).score(rollout, reference)
