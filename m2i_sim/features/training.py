"""The three kinds of training sample M2I needs, from one labelled dataset Scenario.

- relation: target = first agent of `interacting`, other = second, label = the pair's `RelationLabel`
  (optionally also the reverse order, target = second, its label swapped); with the config's
  `relation_pair_features`, each carries `pair_geometry.pair_features` of its ordered pair.
- marginal: each interacting agent as target (the other as `other`), no conditioning.
- conditional: target = the reactor, conditioned on the influencer's ground-truth future (teacher
  forcing); only scenes with a known, non-NONE relation.
- reactor (the plan-aware reactor, `models/reactor.py`): each interacting agent that the scene lists in
  `tracks_to_predict` as target, conditioned on the other's ground-truth future, with the label of
  the ordered pair (target, other); every scene with a known relation, NONE included. A counterfactual
  variant lists only its responder (the agent that reacted to the changed plan).
"""

from __future__ import annotations

import numpy as np

from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.features.builder import AgentSample, build_sample
from m2i_sim.features.config import FeatureConfig
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, Scenario


def relation_samples(scene: Scenario, config: FeatureConfig, *, both_orders: bool = False) -> list[AgentSample]:
    """One sample for the relation predictor (two with `both_orders`: the pair seen from each agent, the
    label swapped with the order), or [] when the relation is unknown."""
    if scene.relation is None:
        return []
    first, second = (int(i) for i in scene.interacting)
    samples = [build_sample(scene, first, config, other=second)]
    if both_orders:
        samples.append(build_sample(scene, second, config, other=first))
    return samples


def marginal_samples(scene: Scenario, config: FeatureConfig) -> list[AgentSample]:
    """Two samples, one per interacting agent, for the marginal predictor."""
    first, second = (int(i) for i in scene.interacting)
    return [build_sample(scene, first, config, other=second), build_sample(scene, second, config, other=first)]


def ground_truth_future(scene: Scenario, agent: int) -> tuple[np.ndarray, np.ndarray]:
    """(80, 2) scene-frame future positions of `agent` after the current step, and (80,) validity."""
    t = scene.tracks
    steps = np.arange(scene.current_index + 1, scene.current_index + 1 + NUM_FUTURE_STEPS)
    if steps[-1] >= t.num_steps:
        raise ScenarioError(f"Scenario.tracks: {t.num_steps} steps hold no {NUM_FUTURE_STEPS}-step future")
    xy = np.stack([t.x_m[agent, steps], t.y_m[agent, steps]], -1).astype(np.float64)  # (80, 2)
    return xy, t.valid[agent, steps].copy()


def conditional_samples(scene: Scenario, config: FeatureConfig) -> list[AgentSample]:
    """The reactor conditioned on the influencer's true future, or [] for NONE / unknown relations."""
    if not config.conditional:
        raise SpecError("FeatureConfig.conditional: conditional samples need a conditional config")
    if scene.relation is None or scene.relation.is_none:
        return []
    influencer, reactor = scene.relation.influencer, scene.relation.reactor
    future, valid = ground_truth_future(scene, influencer)
    return [build_sample(scene, reactor, config, influencer_future_xy_m=future, influencer_future_valid=valid,
                         other=influencer)]


def reactor_samples(scene: Scenario, config: FeatureConfig) -> list[AgentSample]:
    """The plan-aware reactor's samples: each interacting agent in `tracks_to_predict` given the other's
    true future (both agents of a base scene; a counterfactual variant's responder), or [] when the
    relation is unknown."""
    if not config.conditional:
        raise SpecError("FeatureConfig.conditional: reactor samples need a conditional config")
    if scene.relation is None:
        return []
    pair = [int(i) for i in scene.interacting]
    listed = {int(i) for i in scene.tracks_to_predict}
    samples = []
    for target, other in ((pair[0], pair[1]), (pair[1], pair[0])):
        if target not in listed:
            continue
        future, valid = ground_truth_future(scene, other)
        samples.append(build_sample(scene, target, config, influencer_future_xy_m=future,
                                    influencer_future_valid=valid, other=other))
    return samples
