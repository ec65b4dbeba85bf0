"""Scene compliance as pure numpy (and shapely 2): collisions, gaps, time to collision,
post-encroachment time, off-road, kinematic feasibility, route progress, and a one-rollout summary.

Shapes: A = agents of one rollout, T = steps `dt_s` apart. Step t is at time t * dt_s, counted from
the first step of the arrays given. Positions are metres, headings radians (counter-clockwise from
+x), velocities m/s. Every function on tracks takes `valid` (A, T) bool: the entries of invalid
steps may hold anything (NaN included) and never reach a result; valid entries must be finite,
and a `ScenarioError` names the argument when they are not (or when a shape is wrong).

Layout, waymax style: the maths are pure functions on arrays, one module each: `overlap`
(`footprints`, `overlaps`, `min_gap_m`), `ttc` (`overlap_interval_s`, `time_to_collision_s`), `pet`
(`post_encroachment`), `road` (`drivable_area`, `off_road`), `dynamics` (`kinematics`,
`feasibility`), `progress` (`progress_m`); `checks` validates their inputs. Results with several
parts are frozen dataclasses; `summary.compliance_summary` combines them for one rollout and an
(influencer, reactor) pair into plain numbers. Import everything from this package.

Conventions:
- Footprints are oriented boxes, `length_m` along the heading. Boxes that only touch do not overlap
  (`overlaps`, `time_to_collision_s`, the PET occupancy test) but are 0 m apart (`min_gap_m`).
  `Boxes` (from `scenario.geometry`, re-exported here) carries centres, headings and sizes where a
  function takes two agents' boxes (`overlap_interval_s`, `post_encroachment`) or all agents'
  (`compliance_summary`).
- Pairwise results are (A, A) or (A, A, T) and symmetric. The diagonal (an agent with itself) is
  False for overlaps and inf for gaps and TTC, so `gap[i].min()` is agent i's gap to the others.
- inf means "never": no step where both agents are valid, no collision within the TTC horizon, the
  second agent never reaching the conflict area. nan means "not defined": no conflict area, a
  kinematic quantity without enough valid neighbours. `as_dict()` writes both as None.
- TTC is exact, not sampled: under constant velocity with headings held, the separating-axis gaps
  of two boxes are linear in time, so the set of times at which they overlap is an open interval
  found in closed form (`overlap_interval_s`). TTC is its start, clamped at 0 (0 = overlapping now).
- PET: see `post_encroachment`. Times are sampled steps, so PET is a multiple of `dt_s`, and
  pet_s <= 0 exactly when both agents were inside the conflict area at one common step.
- Kinematics come from positions only (central finite differences) and are defined at steps whose
  neighbours are valid; undefined entries are NaN and False in the matching mask.
"""

from __future__ import annotations

from m2i_sim.json_values import dataclass_json
from m2i_sim.metrics.compliance.dynamics import (
    WAYMAX_ACCEL_LIMIT_MPS2,
    WAYMAX_CURVATURE_LIMIT_1PM,
    Feasibility,
    Kinematics,
    feasibility,
    kinematics,
)
from m2i_sim.metrics.compliance.overlap import TOUCH_TOLERANCE_M, footprints, min_gap_m, overlaps
from m2i_sim.metrics.compliance.pet import PetResult, post_encroachment
from m2i_sim.metrics.compliance.progress import progress_m
from m2i_sim.metrics.compliance.road import drivable_area, off_road
from m2i_sim.metrics.compliance.summary import ComplianceSummary, compliance_summary
from m2i_sim.metrics.compliance.ttc import overlap_interval_s, time_to_collision_s
from m2i_sim.scenario.geometry import Boxes

__all__ = [
    "TOUCH_TOLERANCE_M",
    "WAYMAX_ACCEL_LIMIT_MPS2",
    "WAYMAX_CURVATURE_LIMIT_1PM",
    "Boxes",
    "ComplianceSummary",
    "Feasibility",
    "Kinematics",
    "PetResult",
    "compliance_summary",
    "dataclass_json",
    "drivable_area",
    "feasibility",
    "footprints",
    "kinematics",
    "min_gap_m",
    "off_road",
    "overlap_interval_s",
    "overlaps",
    "post_encroachment",
    "progress_m",
    "time_to_collision_s",
]
