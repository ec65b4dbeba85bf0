"""Can the oracle be trusted on a real scene? It drives the reactor under the logged influencer plan and
is held against the log.

The oracle driver is the counterfactual reference of a sweep (`sweep --oracle`). On a synthetic layout
it is the ground truth by construction; on a real map it is a model of the reactor, and the one thing a
log can check is whether it reproduces the log's own outcome: under the unperturbed plan the oracle
reactor should pass the pair's conflict in the logged order and collide with nobody. `oracle_log_check`
says whether it does (`reproduces_log`), with its ADE / FDE against the logged track for scale.
"""

from __future__ import annotations

from typing import Any

from m2i_sim.sim.scene import PolicyKind, SimScene
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.studies.single_rollout import rollout_with_reference


def oracle_log_check(scene: SimScene, config: RolloutConfig) -> dict[str, Any] | None:
    """On a real scene (one with a log and no synthetic oracle): the oracle reactor's rollout under the
    scene's influencer plan, scored against the reactor's log. None on synthetic scenes."""
    if scene.log is None or scene.context.synthetic is not None:
        return None
    scores = rollout_with_reference(scene, PolicyKind.ORACLE, config).score.as_dict()
    order, collided = scores.get("order_agrees"), bool(scores.get("reactor_collided"))
    return {"order_agrees": order, "collided": collided, "ade_m": scores.get("fidelity_ade_m"),
            "fde_m": scores.get("fidelity_fde_m"), "reproduces_log": order is True and not collided}
