"""Thin adapters from a `Rollout` to the pure metric functions (waymax style: extract, then compute).

Each takes the arrays of a rollout's closed-loop part (its `tracks` from `current_index` on) out of
the rollout and calls a pure function of `compliance` or `counterfactual`; what the closed loop has
found already is read, not searched again: the COLLISION events are the runs of overlapping
footprints after "now" (`collision_onsets`). Only the (influencer, reactor) pair is scored.
"""

from __future__ import annotations

import numpy as np
import shapely

from m2i_sim.metrics.compliance import ComplianceSummary, PetResult, compliance_summary, post_encroachment
from m2i_sim.metrics.counterfactual import CounterfactualComparison, counterfactual_comparison
from m2i_sim.metrics.road_edges import RoadEdges
from m2i_sim.metrics.wosac_interaction import rounded_box_collisions, ttc_to_object_in_front_s
from m2i_sim.scenario.geometry import Boxes
from m2i_sim.scenario.types import Tracks
from m2i_sim.sim.types import EventKind, Rollout

Paths = tuple[np.ndarray | None, np.ndarray | None]  # (influencer's, reactor's) intended path, (n, 2) each


def closed_loop_tracks(rollout: Rollout) -> Tracks:
    """(A, T - current_index) the rollout's states from "now" on (views)."""
    return rollout.tracks.since(rollout.current_index)


def collision_onsets(rollout: Rollout) -> np.ndarray:
    """(K, 3) int64 rows (a, b, t), a < b: the rollout's COLLISION events, t counted from "now" (the
    `collision_onsets` of `compliance_summary`)."""
    rows = [(min(e.agents), max(e.agents), e.step - rollout.current_index) for e in rollout.events
            if e.kind is EventKind.COLLISION]
    return np.array(rows, np.int64).reshape(-1, 3)


def rollout_compliance(rollout: Rollout, paths_xy_m: Paths | None = None, area: shapely.Geometry | None = None,
                       road_edges: RoadEdges | None = None) -> ComplianceSummary:
    """`compliance_summary` of the rollout's closed-loop part for its (influencer, reactor) pair, its
    collisions read off its events."""
    t = closed_loop_tracks(rollout)
    return compliance_summary(Boxes(t.xy_m, t.heading_rad, t.length_m, t.width_m), t.velocity_mps, t.valid,
                              rollout.dt_s, (rollout.influencer, rollout.reactor), area, paths_xy_m=paths_xy_m,
                              road_edges=road_edges, collision_onsets=collision_onsets(rollout))


def rollout_pet(rollout: Rollout, paths_xy_m: Paths | None = None) -> PetResult:
    """`post_encroachment` of the rollout's closed-loop part, a = influencer, b = reactor (the PET of
    `rollout_compliance`, without the rest of it)."""
    t = closed_loop_tracks(rollout)
    a, b = rollout.influencer, rollout.reactor
    paths = paths_xy_m if paths_xy_m is not None else (None, None)
    xy = t.xy_m  # (A, F, 2)
    return post_encroachment(Boxes(xy[a], t.heading_rad[a], float(t.length_m[a]), float(t.width_m[a])), t.valid[a],
                             Boxes(xy[b], t.heading_rad[b], float(t.length_m[b]), float(t.width_m[b])), t.valid[b],
                             rollout.dt_s, path_a_xy_m=paths[0], path_b_xy_m=paths[1])


def rollout_fidelity(rollout: Rollout, reference: Rollout, pet: PetResult,
                     reference_pet: PetResult) -> CounterfactualComparison:
    """`counterfactual_comparison` of the rollout's reactor against the reference's (the oracle
    reactor under the same plan), given both rollouts' PETs (`rollout_pet`, or their compliance's)."""
    r = rollout.reactor
    mine, theirs = closed_loop_tracks(rollout), closed_loop_tracks(reference)
    return counterfactual_comparison(mine.xy_m[r], mine.valid[r], theirs.xy_m[r], theirs.valid[r], pet, reference_pet)


def rollout_wosac_interaction(rollout: Rollout) -> tuple[bool, float]:
    """The reactor by WOSAC's interaction definitions over the closed-loop part (`metrics.wosac_interaction`):
    whether its rounded box collides with another object, and its least time to collision with the object
    in front, seconds (capped at `MAX_TTC_S`)."""
    t, r = closed_loop_tracks(rollout), rollout.reactor
    xy = t.xy_m  # (A, F, 2)
    collided = rounded_box_collisions(xy, t.heading_rad, t.length_m, t.width_m, t.valid, [r])  # (1, F)
    ttc = ttc_to_object_in_front_s(xy, t.heading_rad, t.speed_mps, t.length_m, t.width_m, t.valid, [r])  # (1, F)
    return bool(collided.any()), float(ttc.min())
