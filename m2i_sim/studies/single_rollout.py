"""One scene rolled out with one reactor policy beside its reference, scored: what `m2i-sim rollout` runs.

The reference is the reactor the fidelity is measured against: the oracle driver on synthetic scenes,
where it is the ground truth; on a real (WOMD) scene the reactor replaying its logged track
(`reference_kind`): what happened is the truth there, and the oracle on a real map is only a model of
it (`sweep --oracle` takes it as the counterfactual reference, checked by `studies.oracle_check`). The timeline merges the rollout's events (those among
log-replayed agents only are left out: what they do among themselves is in the log, not the closed
loop's doing) with the reactor's fallback plans, yields and resumes, in time order.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from m2i_sim.metrics.rollout_events import fallback_events, yield_events
from m2i_sim.policies.learned import LearnedPolicyConfig
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind, SimScene
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.types import Event, Rollout, RolloutConfig
from m2i_sim.studies.drivable_area import scene_drivable_area, scene_road_edges
from m2i_sim.studies.scoring import RolloutScore, score_rollout


def reference_kind(scene: SimScene) -> PolicyKind:
    """The oracle on synthetic scenes, the log on real ones."""
    return PolicyKind.LOG if scene.context.synthetic is None else PolicyKind.ORACLE


@dataclasses.dataclass(frozen=True, eq=False)
class ScoredRollout:
    """The rollout with reactor policy `kind`, its reference (the same rollout when `kind` is the
    reference's kind) and the rollout's score against it."""

    kind: PolicyKind
    result: Rollout
    reference_kind: PolicyKind
    reference: Rollout
    score: RolloutScore

    @property
    def runs(self) -> dict[str, Rollout]:
        """The rollouts by policy name, for a recording (the reference once)."""
        if self.reference is self.result:
            return {self.kind.value: self.result}
        return {self.kind.value: self.result, self.reference_kind.value: self.reference}

    @property
    def shown_events(self) -> list[Event]:
        """The rollout's events that involve an agent not replaying its log."""
        policies = self.result.policies
        return [event for event in self.result.events if any(policies[a] != "log" for a in event.agents)]

    def timeline(self) -> list[tuple[int, str, str]]:
        """(step, kind, text) in time order: `shown_events`, then (at the same step) the reactor's
        fallback plans, then its yields and resumes."""
        lines = [(e.step, e.kind.value, e.text) for e in self.shown_events]
        lines += fallback_events(self.result) + yield_events(self.result)
        return sorted(lines, key=lambda line: line[0])


def rollout_with_reference(scene: SimScene, kind: PolicyKind, config: RolloutConfig, *, predictor: Any = None,
                           learned: LearnedPolicyConfig | None = None) -> ScoredRollout:
    """Roll the scene out with reactor policy `kind` (learned ones use `predictor` and `learned`),
    then its reference, and score it against the reference (drivable area and road edges included)."""
    result = rollout(scene, make_policies(scene, kind, predictor=predictor, learned=learned), config)
    reference_policy = reference_kind(scene)
    reference = result if kind is reference_policy else rollout(scene, make_policies(scene, reference_policy), config)
    score = score_rollout(scene, result, reference, scene_drivable_area(scene), scene_road_edges(scene))
    return ScoredRollout(kind, result, reference_policy, reference, score)
