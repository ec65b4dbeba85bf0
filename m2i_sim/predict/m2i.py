"""M2I joint prediction of an interacting pair: relation -> marginal (influencer) -> conditional (reactor).

For an ordered pair (a, b) of a scene:
  1. the relation model gives log-probs over `RelationLabel` of (a, b); its argmax names the influencer;
  2. NONE: both agents' marginal samples, combined by the product-of-marginals selector;
  3. otherwise the influencer's N marginal samples (mapped into the scene frame), then the reactor's
     features once per sample with that sample as the influencer future, ONE batched conditional
     forward -> N x M reactor samples and log p(R_j | I_i), then the sample selector keeps the top K.
`predict_pairs` does the same for many pairs with one forward per model for all of them, which is
what evaluation and the closed loop use. The lower-level steps (`relation_log_probs`, `marginals`,
`conditionals`, `combine_*`) are public so that evaluation can reuse every forward it needs.

With a plan-aware reactor model (`reactor.pt`, `models/reactor.py`), `responses` answers "what does
this agent do given the other's plan?" in one forward: the agent's samples and the pair's relation
given the plan. The closed loop's m2i reactor asks that by default (`--reactor plan_aware`); the paper's
three models stay for joint prediction and as the `paper` reactor (`--reactor paper`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from m2i_sim.errors import CheckpointError, ScenarioError, SpecError
from m2i_sim.features import AgentSample, FeatureConfig, SampleBase, build_sample, collate
from m2i_sim.models import ModelKind, ReactorPredictor, RelationPredictor, TrajectoryPredictor
from m2i_sim.predict.checkpoints import (CHECKPOINT_FILES, REACTOR_FILE, check_model_features, checkpoint_dir,
                                         load_model_and_features)
from m2i_sim.predict.selector import select_joint, select_product
from m2i_sim.predict.types import AgentPrediction, JointPrediction
from m2i_sim.scenario.types import Relation, RelationLabel, Scenario

Pair = tuple[int, int]


class MarginalQuery(NamedTuple):
    """Predict `agent` of `scene` marginally; `other` is the other interacting agent (its role in the features).
    `base`, optional: `prepare_sample(scene, agent, ..., other=other)` already made (see `sample_of`)."""

    scene: Scenario
    agent: int
    other: int | None
    base: SampleBase | None = None


class ConditionalQuery(NamedTuple):
    """Predict `reactor` given `influencer` follows `influencer_future_xy_m` ((80, 2), scene frame).
    `base`, optional: `prepare_sample(scene, reactor, ..., other=influencer)` already made."""

    scene: Scenario
    reactor: int
    influencer: int
    influencer_future_xy_m: np.ndarray
    influencer_future_valid: np.ndarray | None = None
    base: SampleBase | None = None


class ReactorResponse(NamedTuple):
    """The plan-aware reactor's answer to a `ConditionalQuery`: the reactor's samples (scene frame) and
    (3,) log-probs over `RelationLabel` of (reactor, influencer) given the influencer's future."""

    prediction: AgentPrediction
    relation_log_probs: np.ndarray


def sample_of(base: SampleBase | None, scene: Scenario, agent: int, config: FeatureConfig, other: int | None,
              **conditioning: np.ndarray | None) -> AgentSample:
    """`build_sample(scene, agent, config, other=other, **conditioning)`, finished from `base` when that was
    prepared for this scene, agent, other and sizes (a closed-loop replan prepares one for the relation and
    the trajectory model: the same output, the geometry built once)."""
    if (base is not None and base.scene is scene and base.agent == agent and base.other == other
            and base.fits(config)):
        return base.sample(config, **conditioning)
    return build_sample(scene, agent, config, other=other, **conditioning)


def conditioned_samples(queries: Sequence[ConditionalQuery], config: FeatureConfig) -> list[AgentSample]:
    """Each query's reactor sample given its influencer future (finished from its `base` when it has one)."""
    return [sample_of(q.base, q.scene, q.reactor, config, q.influencer,
                      influencer_future_xy_m=np.asarray(q.influencer_future_xy_m, np.float64),
                      influencer_future_valid=q.influencer_future_valid)
            for q in queries]


def resolve_pair(scene: Scenario, pair: Sequence[int] | None) -> Pair:
    """The ordered pair to predict: `pair`, or the scene's `interacting` pair."""
    if pair is None:
        return int(scene.interacting[0]), int(scene.interacting[1])
    if len(pair) != 2:
        raise ScenarioError(f"pair: expected two agent indices, got {pair!r}")
    first, second = (int(i) for i in pair)
    n = scene.tracks.num_agents
    if not (0 <= first < n and 0 <= second < n) or first == second:
        raise ScenarioError(f"pair: expected two distinct agent indices below {n}, got {[first, second]}")
    return first, second


def run_trajectory_model(model: TrajectoryPredictor, config: FeatureConfig,
                         samples: Sequence[AgentSample], max_batch: int) -> list[AgentPrediction]:
    """Collate `samples`, run `model.predict` (one call per `max_batch` samples), map back to the scene frame."""
    out: list[AgentPrediction] = []
    for start in range(0, len(samples), max_batch):
        chunk = samples[start:start + max_batch]
        trajectories, log_probs = model.predict(collate(chunk, config))  # (B, N, T_f, 2), (B, N) agent frames
        trajectories = trajectories.detach().cpu().numpy().astype(np.float64)
        log_probs = log_probs.detach().cpu().numpy().astype(np.float64)
        for sample, traj, lp in zip(chunk, trajectories, log_probs):
            out.append(AgentPrediction(agent=sample.agent, trajectories=sample.frame.points_to_scene(traj),
                                          log_probs=lp))
    return out


def combine_independent(pair: Pair, first: AgentPrediction, second: AgentPrediction, k: int,
                        relation_log_probs: np.ndarray | None = None,
                        relation: Relation | None = None) -> JointPrediction:
    """Top-K of the N x M product of two marginals (the NONE branch and the Baseline Marginal)."""
    selection = select_product(first.log_probs, second.log_probs, k)
    trajectories = np.stack([first.trajectories[selection.first], second.trajectories[selection.second]], axis=1)
    return JointPrediction(agents=np.asarray(pair, np.int64), trajectories=trajectories,  # (K, 2, T_f, 2)
                           log_probs=selection.log_probs, relation=relation or Relation.none(),
                           relation_log_probs=relation_log_probs)


def combine_conditional(pair: Pair, relation: Relation, influencer: AgentPrediction,
                        reactor: Sequence[AgentPrediction], k: int,
                        relation_log_probs: np.ndarray | None = None) -> JointPrediction:
    """Top-K of N x M joint samples: reactor[i] are the reactor's samples given influencer sample i."""
    if relation.is_none or {relation.influencer, relation.reactor} != set(pair):
        raise SpecError(f"relation: {relation} does not name an influencer of the pair {list(pair)}")
    if len(reactor) != influencer.num_samples:
        raise SpecError(f"reactor: expected {influencer.num_samples} conditional predictions, got {len(reactor)}")
    reactor_traj = np.stack([r.trajectories for r in reactor])  # (N, M, T_f, 2)
    reactor_lp = np.stack([r.log_probs for r in reactor])  # (N, M)
    selection = select_joint(influencer.log_probs, reactor_lp, k)
    inf_traj = influencer.trajectories[selection.first]  # (K, T_f, 2)
    rea_traj = reactor_traj[selection.first, selection.second]  # (K, T_f, 2)
    ordered = (inf_traj, rea_traj) if pair[0] == relation.influencer else (rea_traj, inf_traj)
    return JointPrediction(agents=np.asarray(pair, np.int64), trajectories=np.stack(ordered, axis=1),
                           log_probs=selection.log_probs, relation=relation, relation_log_probs=relation_log_probs)


def run_marginal_queries(model: TrajectoryPredictor, config: FeatureConfig, queries: Sequence[MarginalQuery],
                         max_batch: int) -> list[AgentPrediction]:
    """N marginal samples per query, scene frame (one forward per `max_batch` queries)."""
    samples = [sample_of(q.base, q.scene, q.agent, config, q.other) for q in queries]
    return run_trajectory_model(model, config, samples, max_batch)


class M2IPredictor:
    """The three M2I models with the feature configs they were trained on.

    Args:
      relation_model, marginal_model, conditional_model: trained predictors (put in eval mode here).
      relation_features, marginal_features, conditional_features: their `FeatureConfig`s (the first two
        unconditional, the last conditional).
      num_joint_samples: K kept by the sample selector (paper: 6).
      max_batch: the most samples per model call (larger requests are split; pick it above the
        N * pairs of a typical request so that a pair's N conditional queries go in one forward).
      checkpoint_dir: where the models came from (reported by evaluation), if from disk.
      reactor_model, reactor_features: the plan-aware reactor and its (conditional) feature config, or
        None when there is none (then `responses` raises).
    """

    def __init__(self, relation_model: RelationPredictor, marginal_model: TrajectoryPredictor,
                 conditional_model: TrajectoryPredictor, relation_features: FeatureConfig,
                 marginal_features: FeatureConfig, conditional_features: FeatureConfig, *,
                 num_joint_samples: int = 6, max_batch: int = 512, checkpoint_dir: Path | None = None,
                 reactor_model: ReactorPredictor | None = None, reactor_features: FeatureConfig | None = None) -> None:
        for name, model, cls in (("relation_model", relation_model, RelationPredictor),
                                 ("marginal_model", marginal_model, TrajectoryPredictor),
                                 ("conditional_model", conditional_model, TrajectoryPredictor)):
            if not isinstance(model, cls):
                raise SpecError(f"{name}: expected a {cls.__name__}, got {type(model).__name__}")
        check_model_features(relation_model.config, relation_features, "relation_features", conditional=False)
        check_model_features(marginal_model.config, marginal_features, "marginal_features", conditional=False)
        check_model_features(conditional_model.config, conditional_features, "conditional_features", conditional=True)
        if (reactor_model is None) != (reactor_features is None):
            raise SpecError("reactor_model, reactor_features: give both or neither")
        if reactor_model is not None:
            if not isinstance(reactor_model, ReactorPredictor):
                raise SpecError(f"reactor_model: expected a ReactorPredictor, got {type(reactor_model).__name__}")
            check_model_features(reactor_model.config, reactor_features, "reactor_features", conditional=True)
        for name, value in (("num_joint_samples", num_joint_samples), ("max_batch", max_batch)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SpecError(f"{name}: expected a positive int, got {value!r}")
        self.relation_model = relation_model.eval()
        self.marginal_model = marginal_model.eval()
        self.conditional_model = conditional_model.eval()
        self.relation_features = relation_features
        self.marginal_features = marginal_features
        self.conditional_features = conditional_features
        self.num_joint_samples = num_joint_samples
        self.max_batch = max_batch
        self.checkpoint_dir = checkpoint_dir
        self.reactor_model = reactor_model.eval() if reactor_model is not None else None
        self.reactor_features = reactor_features

    @property
    def has_reactor(self) -> bool:
        """Whether the plan-aware reactor model is loaded (`responses` works)."""
        return self.reactor_model is not None

    def require_reactor(self) -> None:
        """Raise `CheckpointError` (how to get one) when there is no plan-aware reactor model."""
        if not self.has_reactor:
            where = self.checkpoint_dir if self.checkpoint_dir is not None else "this predictor"
            raise CheckpointError(f"{where}: no plan-aware reactor ({REACTOR_FILE}); train one with `m2i-sim train "
                                  f"reactor` and put it beside the other checkpoints, or use the paper's reactor "
                                  f"(--reactor paper)")

    @classmethod
    def from_checkpoints(cls, directory: str | Path | None = None, *, map_location: str = "cpu",
                         num_joint_samples: int = 6, max_batch: int = 512) -> M2IPredictor:
        """Load relation.pt, marginal.pt and conditional.pt from `directory` (default: the shipped ones), and
        reactor.pt, the plan-aware reactor, where the directory has one.

        Raises `CheckpointError` naming the directory or file when something is missing or does not fit.
        """
        directory = checkpoint_dir(directory)
        loaded: dict[ModelKind, tuple[nn.Module, FeatureConfig]] = {}
        for kind, name in CHECKPOINT_FILES.items():
            model, features, _ = load_model_and_features(directory / name, kind, map_location,
                                                         conditional=kind is ModelKind.CONDITIONAL)
            loaded[kind] = (model, features)
        (rel, rel_f), (mar, mar_f), (con, con_f) = (loaded[k] for k in CHECKPOINT_FILES)
        reactor, reactor_f = None, None
        if (directory / REACTOR_FILE).is_file():
            reactor, reactor_f, _ = load_model_and_features(directory / REACTOR_FILE, ModelKind.REACTOR, map_location,
                                                            conditional=True)
        return cls(rel, mar, con, rel_f, mar_f, con_f, num_joint_samples=num_joint_samples, max_batch=max_batch,
                   checkpoint_dir=directory, reactor_model=reactor, reactor_features=reactor_f)

    # ------------------------------------------------------------------ the steps, batched
    @torch.inference_mode()
    def relation_log_probs(self, items: Sequence[tuple[Scenario, Pair]],
                           bases: Sequence[SampleBase | None] | None = None, *,
                           both_orders: bool = True) -> np.ndarray:
        """(B, 3) log-probs over `RelationLabel` of each ordered pair (one relation forward per max_batch);
        `bases`, optional, one per item: `prepare_sample(scene, first, ..., other=second)` already made.

        `both_orders`: the model also reads each pair from its second agent (its own agent-centric sample, the
        FIRST and SECOND log-probs swapped back) and the two views' log-probs are summed and renormalised, a
        product of the two; on 1,000 held-out scenes this lifts a one-order model's accuracy from 0.654 to
        0.687 and the shipped both-order model's from 0.750 to 0.760 (README, Measured). False: the first agent's
        view only, half the features and forwards (the paper reactor's closed-loop gate)."""
        if not items:
            return np.zeros((0, 3))
        bases = list(bases) if bases is not None else [None] * len(items)
        if len(bases) != len(items):
            raise SpecError(f"bases: expected {len(items)} entries (one per item), got {len(bases)}")
        samples = [sample_of(base, scene, first, self.relation_features, second)
                   for base, (scene, (first, second)) in zip(bases, items)]
        if both_orders:
            samples += [sample_of(None, scene, second, self.relation_features, first)
                        for scene, (first, second) in items]
        out = []
        for start in range(0, len(samples), self.max_batch):
            batch = collate(samples[start:start + self.max_batch], self.relation_features)
            out.append(self.relation_model.predict(batch).detach().cpu().numpy().astype(np.float64))  # (B, 3)
        log_probs = np.concatenate(out)  # (B, 3), or (2B, 3) with both orders
        if not both_orders:
            return log_probs
        forward, reverse = log_probs[:len(items)], log_probs[len(items):]
        swapped = reverse[:, [RelationLabel.SECOND_INFLUENCES, RelationLabel.FIRST_INFLUENCES, RelationLabel.NONE]]
        joint = forward + swapped  # (B, 3)
        return joint - np.logaddexp.reduce(joint, axis=1, keepdims=True)

    def marginals(self, queries: Sequence[MarginalQuery]) -> list[AgentPrediction]:
        """N marginal samples per query, scene frame (one marginal forward per max_batch)."""
        if not queries:
            return []
        return run_marginal_queries(self.marginal_model, self.marginal_features, queries, self.max_batch)

    def conditionals(self, queries: Sequence[ConditionalQuery]) -> list[AgentPrediction]:
        """The reactor's samples given each query's influencer future (one conditional forward per max_batch)."""
        if not queries:
            return []
        samples = conditioned_samples(queries, self.conditional_features)
        return run_trajectory_model(self.conditional_model, self.conditional_features, samples, self.max_batch)

    @torch.inference_mode()
    def responses(self, queries: Sequence[ConditionalQuery]) -> list[ReactorResponse]:
        """The plan-aware reactor's samples and relation for each query, one forward per max_batch."""
        if not queries:
            return []
        self.require_reactor()
        assert self.reactor_model is not None and self.reactor_features is not None
        config = self.reactor_features
        samples = conditioned_samples(queries, config)
        out: list[ReactorResponse] = []
        for start in range(0, len(samples), self.max_batch):
            chunk = samples[start:start + self.max_batch]
            trajectories, log_probs, relation = self.reactor_model.respond(collate(chunk, config))
            trajectories = trajectories.cpu().numpy().astype(np.float64)  # (B, N, T_f, 2) agent frames
            log_probs = log_probs.cpu().numpy().astype(np.float64)
            relation = relation.cpu().numpy().astype(np.float64)  # (B, 3)
            for sample, traj, lp, rel in zip(chunk, trajectories, log_probs, relation):
                prediction = AgentPrediction(agent=sample.agent, trajectories=sample.frame.points_to_scene(traj),
                                                log_probs=lp)
                out.append(ReactorResponse(prediction, rel))
        return out

    # ------------------------------------------------------------------ joint prediction
    def predict_pair(self, scene: Scenario, pair: Sequence[int] | None = None, *,
                     relation_override: Relation | None = None) -> JointPrediction:
        """Joint prediction of the ordered pair (default: `scene.interacting`).

        `relation_override` skips the relation model and uses the given relation (e.g. the ground
        truth); the prediction's `relation_log_probs` is then None.
        """
        return self.predict_pairs([(scene, pair)], relation_override=[relation_override])[0]

    def predict_pairs(self, items: Sequence[tuple[Scenario, Sequence[int] | None]], *,
                      relation_override: Sequence[Relation | None] | None = None) -> list[JointPrediction]:
        """`predict_pair` for many (scene, pair) items with one forward per model for all of them."""
        pairs = [resolve_pair(scene, pair) for scene, pair in items]
        overrides = list(relation_override) if relation_override is not None else [None] * len(items)
        if len(overrides) != len(items):
            raise SpecError(f"relation_override: expected {len(items)} entries (one per item), got {len(overrides)}")
        asked = [i for i, o in enumerate(overrides) if o is None]
        log_probs = self.relation_log_probs([(items[i][0], pairs[i]) for i in asked])  # (B', 3)
        row_of = {item: row for row, item in enumerate(asked)}
        relations: list[Relation] = []
        relation_lp: list[np.ndarray | None] = [None] * len(items)
        for i, override in enumerate(overrides):
            if override is not None:
                if not isinstance(override, Relation):
                    raise SpecError(f"relation_override[{i}]: expected a Relation or None, "
                                    f"got {type(override).__name__}")
                relation = override
            else:
                relation_lp[i] = log_probs[row_of[i]]
                relation = Relation.from_label(RelationLabel(int(np.argmax(relation_lp[i]))), *pairs[i])
            if not relation.is_none and {relation.influencer, relation.reactor} != set(pairs[i]):
                raise SpecError(f"relation_override[{i}]: {relation} does not concern the pair {list(pairs[i])}")
            relations.append(relation)

        # marginals: both agents for NONE, the influencer only otherwise; one marginal forward
        queries, owner = [], []
        for i, ((scene, _), (a, b), rel) in enumerate(zip(items, pairs, relations)):
            wanted = [(a, b), (b, a)] if rel.is_none else [(rel.influencer, rel.reactor)]
            for agent, other in wanted:
                queries.append(MarginalQuery(scene, agent, other))
                owner.append(i)
        marginals = self.marginals(queries)
        per_item: list[list[AgentPrediction]] = [[] for _ in items]
        for i, prediction in zip(owner, marginals):
            per_item[i].append(prediction)

        # conditionals: the reactor given each of the influencer's N samples; one conditional forward
        cond_queries, cond_owner = [], []
        for i, ((scene, _), rel) in enumerate(zip(items, relations)):
            if rel.is_none:
                continue
            for future in per_item[i][0].trajectories:  # (T_f, 2) scene frame
                cond_queries.append(ConditionalQuery(scene, rel.reactor, rel.influencer, future))
                cond_owner.append(i)
        conditionals = self.conditionals(cond_queries)
        per_item_cond: list[list[AgentPrediction]] = [[] for _ in items]
        for i, prediction in zip(cond_owner, conditionals):
            per_item_cond[i].append(prediction)

        out = []
        for i, (pair, rel) in enumerate(zip(pairs, relations)):
            if rel.is_none:
                out.append(combine_independent(pair, per_item[i][0], per_item[i][1], self.num_joint_samples,
                                               relation_lp[i]))
            else:
                out.append(combine_conditional(pair, rel, per_item[i][0], per_item_cond[i], self.num_joint_samples,
                                               relation_lp[i]))
        return out
