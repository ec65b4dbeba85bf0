"""A variant's row: its identity columns, its scores, the escape columns, its outcome.

Rows: `variant`, `index`, one column per axis, `perturbation`, `status` (ok / infeasible / error),
`outcome`, `error`, `policy`, the reactor's scores (`score_rollout`: passed_first, pet_s, min_gap_m,
min_ttc_s, reactor_collided, ..., fidelity_* against the oracle), its arrival at the pair's
conflict area (`reactor_entry_s`, `influencer_entry_s`, seconds after now), the oracle
reactor's own scores prefixed `oracle_`, and, where the reactor or the oracle reactor collided,
whether any reactor could have escaped the influencer's plan (`collision_unavoidable`, `escape`:
`studies.escape`; None where nobody collided).
"""

from __future__ import annotations

import traceback
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from m2i_sim.sim.scene import SimScene
from m2i_sim.sim.types import Rollout
from m2i_sim.studies.escape import check_escapes
from m2i_sim.studies.scoring import RolloutScore, SceneScoring
from m2i_sim.studies.sweep.config import SweepConfig
from m2i_sim.studies.sweep.grid import Variant

# Columns that measure the machine, not the simulation: they differ between identical runs.
TIMING_KEYS = ("wall_time_s", "real_time_factor", "oracle_wall_time_s", "oracle_real_time_factor")


def error_text(err: BaseException) -> str:
    """An error in a row: its type, message and where it was raised."""
    frames = traceback.extract_tb(err.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(err).__name__}: {err}{where}"


def base_row(variant: Variant, config: SweepConfig) -> dict[str, Any]:
    """A variant's row before it runs: its identity columns, status ok, no scores yet."""
    return {"variant": variant.id, "index": variant.index, **dict(variant.values),
            "perturbation": variant.perturbation.name, "status": "ok", "outcome": None, "error": None,
            "policy": config.policy.value}


def _columns(score: RolloutScore) -> dict[str, Any]:
    """A score's columns, with when the influencer and the reactor first enter their conflict area
    (seconds after now; nan: never), read off the PET of its compliance."""
    pet = score.compliance.pet
    return {**score.as_dict(), "influencer_entry_s": pet.entry_a_s, "reactor_entry_s": pet.entry_b_s}


def outcome_of(row: Mapping[str, Any]) -> str:
    """A row's outcome in words: its status when not ok, else collision / reactor first /
    reactor yields / no conflict."""
    if row.get("status") != "ok":
        return str(row.get("status"))
    if row.get("reactor_collided"):
        return "collision (unavoidable)" if row.get("collision_unavoidable") else "collision"
    return {"reactor": "reactor first", "influencer": "reactor yields"}.get(str(row.get("passed_first")),
                                                                            "no conflict")


def scored(variant: Variant, scoring: SceneScoring, result: Rollout,
           reference: Rollout | None) -> tuple[dict[str, Any], dict[str, Rollout]]:
    """A variant's scores (the reactor's, against the oracle's with `reference`, and the oracle
    reactor's own prefixed `oracle_`) and its rollouts by recording label. `scoring` is the swept
    scene's, found once for all its variants (a variant changes only the influencer's plan, not the
    history or routes its paths are read from). Each rollout's compliance (its PET with it) is computed
    once: the reference's serves its own columns and the fidelity."""
    compliance = scoring.compliance(result)
    reference_compliance = (None if reference is None else
                            compliance if reference is result else scoring.compliance(reference))
    scores = _columns(scoring.score(result, reference, compliance=compliance, reference_pet=(
        None if reference_compliance is None else reference_compliance.pet)))
    rollouts = {variant.id: result}
    if reference is not None:
        own = _columns(scoring.score(reference, compliance=reference_compliance))
        scores.update({f"oracle_{k}": v for k, v in own.items()})
        if reference is not result:
            rollouts[f"{variant.id}-oracle"] = reference
    return scores, rollouts


def escape_columns(scene: SimScene, row: Mapping[str, Any]) -> dict[str, Any]:
    """`collision_unavoidable` and `escape` (the first escape that clears the influencer's plan) when
    the reactor or the oracle reactor collided; None otherwise, or without a route to escape along."""
    check = (check_escapes(scene) if row.get("reactor_collided") or row.get("oracle_reactor_collided")
             else None)
    if check is None:
        return {"collision_unavoidable": None, "escape": None}
    return {"collision_unavoidable": check.unavoidable, "escape": check.escape}
