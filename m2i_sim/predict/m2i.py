"""M2I joint prediction of an interacting pair: relation -> marginal (influencer) -> conditional (reactor).

For an ordered pair (a, b) of a scene:
  1. the relation model gives log-probs over `RelationLabel` of (a, b); its argmax names the influencer;
  2. NONE: both agents' marginal samples, combined by the product-of-marginals selector;
  3. otherwise the influencer's N marginal samples (mapped into the scene frame), then the reactor's
     features once per sample with that sample as the influencer future, ONE batched conditional
     forward -> N x M reactor samples and log p(R_j | I_i), then the sample selector keeps the top K.
That is the paper's selector (`selector.PAPER_SELECTOR`). By default (`JointSelector()`) the selector ranks
the joint samples of all three relations at once, each scored with its relation's log-probability added
(`combine_mixture`: both agents' marginals, the conditionals in both directions), and puts samples whose
two boxes overlap after the clear ones; on held-out scenes that beats the paper's selector on minFDE, OR
and mAP (README, Measured).
`predict_pairs` does the same for many pairs with one forward per model for all of them, which is
what evaluation and the closed loop use. The lower-level steps (`relation_log_probs`, `marginals`,
`conditionals`, `combine_*`) are public so that evaluation can reuse every forward it needs.

With a plan-aware reactor model (`reactor.pt`, `models/reactor.py`), `responses` answers "what does
this agent do given the other's plan?" in one forward: the agent's samples and the pair's relation
given the plan. The closed loop's m2i reactor asks that by default (`--reactor plan_aware`); the paper's
three models stay for joint prediction and as the `paper` reactor (`--reactor paper`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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
from m2i_sim.predict.selector import (JointSelector, PairFootprint, RelationUse, colliding, keep_best, select_joint,
                                      select_product)
from m2i_sim.predict.types import AgentPrediction, JointPrediction, logsumexp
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


def footprint_of(scene: Scenario, pair: Pair) -> PairFootprint:
    """The pair's boxes now, for the selector's collision test."""
    t, now, rows = scene.tracks, int(scene.current_index), list(pair)
    return PairFootprint(length_m=t.length_m[rows], width_m=t.width_m[rows], heading_rad=t.heading_rad[rows, now])


def _kept_joint(pair: Pair, first_xy_m: np.ndarray, second_xy_m: np.ndarray, scores: np.ndarray, k: int,
                footprint: PairFootprint | None, relation: Relation,
                relation_log_probs: np.ndarray | None) -> JointPrediction:
    """The K best of C candidate joint samples ((C, T_f, 2) per agent of `pair`, (C,) unnormalised log-probs),
    renormalised over the K; with a `footprint`, colliding candidates go after every clear one."""
    demoted = colliding(first_xy_m, second_xy_m, footprint) if footprint is not None else None
    order = keep_best(scores, k, demoted)  # (K,)
    kept = scores[order]
    total = float(logsumexp(kept))
    if not np.isfinite(total):
        raise SpecError("joint samples: every kept joint sample has probability 0")
    return JointPrediction(agents=np.asarray(pair, np.int64),
                           trajectories=np.stack([first_xy_m[order], second_xy_m[order]], axis=1),  # (K, 2, T_f, 2)
                           log_probs=kept - total, relation=relation, relation_log_probs=relation_log_probs)


def _product_candidates(first: AgentPrediction, second: AgentPrediction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All N x M samples of two independent marginals, most likely first: (C, T_f, 2) twice and (C,) log p."""
    every = select_product(first.log_probs, second.log_probs, first.num_samples * second.num_samples)
    return first.trajectories[every.first], second.trajectories[every.second], every.joint_log_probs


def _conditional_candidates(lead: AgentPrediction, follow: Sequence[AgentPrediction],
                            name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All N x M samples (lead sample i, follow[i]'s sample j), most likely first: lead's (C, T_f, 2), the
    follower's (C, T_f, 2), (C,) log p(lead_i) + log p(follow_j | lead_i)."""
    if len(follow) != lead.num_samples:
        raise SpecError(f"{name}: expected {lead.num_samples} conditional predictions, got {len(follow)}")
    follow_traj = np.stack([r.trajectories for r in follow])  # (N, M, T_f, 2)
    follow_lp = np.stack([r.log_probs for r in follow])  # (N, M)
    every = select_joint(lead.log_probs, follow_lp, follow_lp.size)
    return lead.trajectories[every.first], follow_traj[every.first, every.second], every.joint_log_probs


def combine_independent(pair: Pair, first: AgentPrediction, second: AgentPrediction, k: int,
                        relation_log_probs: np.ndarray | None = None, relation: Relation | None = None,
                        footprint: PairFootprint | None = None) -> JointPrediction:
    """Top-K of the N x M product of two marginals (the NONE branch and the Baseline Marginal); with a
    `footprint`, colliding joint samples go last."""
    first_xy, second_xy, scores = _product_candidates(first, second)
    return _kept_joint(pair, first_xy, second_xy, scores, k, footprint, relation or Relation.none(),
                       relation_log_probs)


def combine_conditional(pair: Pair, relation: Relation, influencer: AgentPrediction,
                        reactor: Sequence[AgentPrediction], k: int,
                        relation_log_probs: np.ndarray | None = None,
                        footprint: PairFootprint | None = None) -> JointPrediction:
    """Top-K of N x M joint samples: reactor[i] are the reactor's samples given influencer sample i; with a
    `footprint`, colliding joint samples go last."""
    if relation.is_none or {relation.influencer, relation.reactor} != set(pair):
        raise SpecError(f"relation: {relation} does not name an influencer of the pair {list(pair)}")
    inf_xy, rea_xy, scores = _conditional_candidates(influencer, reactor, "reactor")
    first_xy, second_xy = (inf_xy, rea_xy) if pair[0] == relation.influencer else (rea_xy, inf_xy)
    return _kept_joint(pair, first_xy, second_xy, scores, k, footprint, relation, relation_log_probs)


def combine_mixture(pair: Pair, relation_log_probs: np.ndarray, first: AgentPrediction, second: AgentPrediction,
                    second_given_first: Sequence[AgentPrediction], first_given_second: Sequence[AgentPrediction],
                    k: int, footprint: PairFootprint | None = None) -> JointPrediction:
    """Top-K joint samples of the relation mixture P(Y_a, Y_b) = sum over r of P(r) P(Y_a, Y_b | r).

    The three hypotheses each give N x M candidates: NONE the product of the marginals, FIRST_INFLUENCES
    `first`'s samples with `second_given_first[i]` (the second agent's samples given first's sample i),
    SECOND_INFLUENCES the reverse; a candidate scores log P(r) + its log-probability under r, and the K best
    of all 3 N M are kept (with a `footprint`, colliding ones last) and renormalised. With a certain relation
    this is `combine_conditional` / `combine_independent`; with an uncertain one the kept samples hedge
    between the hypotheses instead of betting everything on the argmax. The prediction's `relation` is the
    argmax.
    """
    rel_lp = np.asarray(relation_log_probs, np.float64)
    if rel_lp.shape != (3,) or np.isnan(rel_lp).any() or (rel_lp == np.inf).any():
        raise SpecError(f"relation_log_probs: expected 3 log-probabilities, got {rel_lp!r}")
    none_a, none_b, none_lp = _product_candidates(first, second)
    a_lead, b_follow, a_lp = _conditional_candidates(first, second_given_first, "second_given_first")
    b_lead, a_follow, b_lp = _conditional_candidates(second, first_given_second, "first_given_second")
    first_xy = np.concatenate([none_a, a_lead, a_follow])  # (3 C, T_f, 2)
    second_xy = np.concatenate([none_b, b_follow, b_lead])
    scores = np.concatenate([rel_lp[RelationLabel.NONE] + none_lp, rel_lp[RelationLabel.FIRST_INFLUENCES] + a_lp,
                             rel_lp[RelationLabel.SECOND_INFLUENCES] + b_lp])  # (3 C,)
    relation = Relation.from_label(RelationLabel(int(np.argmax(rel_lp))), *pair)
    return _kept_joint(pair, first_xy, second_xy, scores, k, footprint, relation, rel_lp)


def combine_joint(selector: JointSelector, scene: Scenario, pair: Pair, relation: Relation,
                  relation_log_probs: np.ndarray | None, marginals: Mapping[int, AgentPrediction],
                  given: Mapping[int, Sequence[AgentPrediction]], k: int) -> JointPrediction:
    """The K joint samples `selector` makes of one pair's predictions.

    `marginals[agent]`: an agent's marginal samples (both agents for NONE or the mixture); `given[agent]`: the
    other agent's samples given each of `agent`'s N samples (the influencer's, or both for the mixture). The
    mixture needs `relation_log_probs`; without them (a relation given, not predicted) `relation` decides."""
    footprint = footprint_of(scene, pair) if selector.drop_colliding else None
    a, b = pair
    if selector.relation_use is RelationUse.MIXTURE and relation_log_probs is not None:
        return combine_mixture(pair, relation_log_probs, marginals[a], marginals[b], given[a], given[b], k, footprint)
    if relation.is_none:
        return combine_independent(pair, marginals[a], marginals[b], k, relation_log_probs, footprint=footprint)
    return combine_conditional(pair, relation, marginals[relation.influencer], given[relation.influencer], k,
                               relation_log_probs, footprint)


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
      selector: how `predict_pairs` forms the joint samples (default: the relation mixture, colliding
        samples last; `selector.PAPER_SELECTOR` is the paper's argmax relation).
    """

    def __init__(self, relation_model: RelationPredictor, marginal_model: TrajectoryPredictor,
                 conditional_model: TrajectoryPredictor, relation_features: FeatureConfig,
                 marginal_features: FeatureConfig, conditional_features: FeatureConfig, *,
                 num_joint_samples: int = 6, max_batch: int = 512, checkpoint_dir: Path | None = None,
                 reactor_model: ReactorPredictor | None = None, reactor_features: FeatureConfig | None = None,
                 selector: JointSelector = JointSelector()) -> None:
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
        if not isinstance(selector, JointSelector):
            raise SpecError(f"selector: expected a JointSelector, got {type(selector).__name__}")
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
        self.selector = selector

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
                         num_joint_samples: int = 6, max_batch: int = 512,
                         selector: JointSelector = JointSelector()) -> M2IPredictor:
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
                   checkpoint_dir=directory, reactor_model=reactor, reactor_features=reactor_f, selector=selector)

    # ------------------------------------------------------------------ the steps, batched
    @torch.inference_mode()
    def relation_log_probs(self, items: Sequence[tuple[Scenario, Pair]],
                           bases: Sequence[SampleBase | None] | None = None, *,
                           both_orders: bool = True) -> np.ndarray:
        """(B, 3) log-probs over `RelationLabel` of each ordered pair (one relation forward per max_batch);
        `bases`, optional, one per item: `prepare_sample(scene, first, ..., other=second)` already made.

        `both_orders`: the model also reads each pair from its second agent (its own agent-centric sample, the
        FIRST and SECOND log-probs swapped back) and the two views' log-probs are averaged and renormalised,
        their geometric mean; on 1,000 held-out scenes this lifts a one-order model's accuracy from 0.654 to
        0.687 and the shipped both-order model's from 0.750 to 0.760 (README, Measured). The two views are one
        model's reads of one scene, so their product would count its evidence twice: the product's mean
        confidence is 0.866 where it is right in 0.760, the geometric mean's 0.764 (the same argmax). False: the
        first agent's view only, half the features and forwards (the paper reactor's closed-loop gate)."""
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
        joint = 0.5 * (forward + swapped)  # (B, 3) the geometric mean of the two views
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

        # marginals: both agents for NONE or the mixture, the influencer only otherwise; one marginal forward
        mixed = [self.selector.relation_use is RelationUse.MIXTURE and override is None for override in overrides]
        queries, owner = [], []
        for i, ((scene, _), (a, b), rel) in enumerate(zip(items, pairs, relations)):
            wanted = [(a, b), (b, a)] if rel.is_none or mixed[i] else [(rel.influencer, rel.reactor)]
            for agent, other in wanted:
                queries.append(MarginalQuery(scene, agent, other))
                owner.append(i)
        per_item: list[dict[int, AgentPrediction]] = [{} for _ in items]
        for i, prediction in zip(owner, self.marginals(queries)):
            per_item[i][prediction.agent] = prediction

        # conditionals: the reactor given each of the influencer's N samples (both directions for the
        # mixture); one conditional forward
        cond_queries, cond_keys = [], []
        for i, ((scene, _), (a, b), rel) in enumerate(zip(items, pairs, relations)):
            directions = [(a, b), (b, a)] if mixed[i] else [] if rel.is_none else [(rel.influencer, rel.reactor)]
            for influencer, reactor in directions:
                for n, future in enumerate(per_item[i][influencer].trajectories):  # (T_f, 2) scene frame
                    cond_queries.append(ConditionalQuery(scene, reactor, influencer, future))
                    cond_keys.append((i, influencer, n))
        given: list[dict[int, list[AgentPrediction]]] = [{} for _ in items]
        for (i, influencer, _), prediction in zip(cond_keys, self.conditionals(cond_queries)):
            given[i].setdefault(influencer, []).append(prediction)
        return [combine_joint(self.selector, scene, pair, rel, relation_lp[i], per_item[i], given[i],
                              self.num_joint_samples)
                for i, ((scene, _), pair, rel) in enumerate(zip(items, pairs, relations))]
