"""The plan-aware reactor: one encoder, two heads, one forward per replan.

A what-if simulator asks one question of the agent that is not scripted: "given this plan of the
other agent, what do you do?". `ReactorPredictor` answers it in one pass. Its input is a
conditional sample (the target's scene plus the other agent's plan as the influencer-future
polyline and raster channels, as for the paper's conditional model); its outputs are
  - the relation of the ordered pair (target, other) *given the plan*: log-probs over
    `RelationLabel` (FIRST_INFLUENCES: the target goes first; SECOND_INFLUENCES: it yields;
    NONE: the plan does not touch it), from Linear(3 hidden, relation_hidden) -> LayerNorm -> ReLU ->
    Linear(relation_hidden, 3) over the fused context, the other agent's history embedding
    (polyline 1) and the plan's embedding (polyline 2);
  - the target's N trajectory modes with scores (the DenseTNT head of `TrajectoryPredictor`), given that
    relation: the head reads the fused context plus an embedding of the relation (`relation_embedding`,
    zero at initialisation, so a model initialised from the conditional one starts as it). Training feeds
    the true relation (teacher forcing; "unknown" has its own embedding); inference the predicted one,
    so the modes commit to one answer (yield, or go first) instead of mixing both.
It is trained on both agents of every pair (the one that passes first and NONE pairs included),
each conditioned on the other's true future, and on the oracle's answers to changed plans
(`scenario.synthetic.counterfactual`), so it learns to go first when the plan leaves room and to
yield when it does not. Loss: the trajectory head's (goal NLL + smooth-L1), plus
`RELATION_LOSS_WEIGHT` x the relation cross-entropy, plus `PLAN_CLEARANCE_WEIGHT` x a clearance term
on the modes it would predict: the trajectories completed from its `num_modes` best-scored goals are
penalised by relu(PLAN_CLEARANCE_M - d)^2 integrated over time (m^2 s), where d is their distance to the
plan at the same step. The
ground truth never overlaps the plan, but a mode completed towards any other goal may (a follower's
most likely mode running into the braking lead it is given): the term teaches the completion to reach
its goal in time behind or ahead of the plan.
With `goal_conflict_weight` > 0 (`TrainConfig.goal_conflict_weight`, a training choice: the checkpoint's weights
are used the same way) the goal *scorer* is taught the same: the loss adds that weight x the expected clearance
violation under the goal distribution, sum_k p_k v_k over the `GOAL_CONFLICT_CANDIDATES` best-scored goals,
where v_k is the (detached) violation of the trajectory completed towards goal k. The clearance term alone
moves the completions, not which goal is likely, so a follower could still put most of its probability on a
goal past the car ahead and brake only once it is close (the issue-15 trace of `cut-in-ahead`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from m2i_sim.errors import SpecError
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.predictors import Batch, TrajectoryPredictor, trim_padding

RELATION_LOSS_WEIGHT = 1.0
PLAN_CLEARANCE_M = 3.0  # centre distance below which a mode and the plan at the same step count as too close
PLAN_CLEARANCE_WEIGHT = 1.0
GOAL_CONFLICT_CANDIDATES = 16  # best-scored goals whose completions the goal-conflict term scores
# The builder's polyline order: target history, other's history (a masked polyline, embedded as zeros, when the
# other agent has no history line in the window), the other's plan, context.
PLAN_POLYLINE = 2
UNKNOWN_RELATION = 3  # the relation embedding's index for a sample without a relation label


class ReactorPredictor(TrajectoryPredictor):
    """Trajectory modes and the pair's relation of a target agent given the other agent's plan."""

    def __init__(self, config: ModelConfig, goal_conflict_weight: float = 0.0) -> None:
        super().__init__(config)
        if isinstance(goal_conflict_weight, bool) or not (isinstance(goal_conflict_weight, (int, float))
                                                         and goal_conflict_weight >= 0):
            raise SpecError(f"goal_conflict_weight: expected a number >= 0, got {goal_conflict_weight!r}")
        self.goal_conflict_weight = float(goal_conflict_weight)
        self.relation_head = nn.Sequential(nn.Linear(3 * config.hidden, config.relation_hidden),
                                           nn.LayerNorm(config.relation_hidden), nn.ReLU(),
                                           nn.Linear(config.relation_hidden, 3))
        # (4, hidden): FIRST_INFLUENCES, SECOND_INFLUENCES, NONE, and UNKNOWN_RELATION (an unlabelled sample)
        self.relation_embedding = nn.Embedding(UNKNOWN_RELATION + 1, config.hidden)
        nn.init.zeros_(self.relation_embedding.weight)

    def _given(self, context: torch.Tensor, relation: torch.Tensor) -> torch.Tensor:
        """(B, H) context + the embedding of (B,) relation labels (-1: unknown)."""
        index = torch.where(relation >= 0, relation, torch.full_like(relation, UNKNOWN_RELATION))
        return context + self.relation_embedding(index)

    def _relation_logits(self, context: torch.Tensor, polylines: torch.Tensor) -> torch.Tensor:
        B, P, H = polylines.shape  # (B, P, H)
        parts = [polylines[:, k] if P > k else context.new_zeros(B, H) for k in (1, PLAN_POLYLINE)]
        return self.relation_head(torch.cat([context, *parts], dim=-1))  # (B, 3)

    def relation_logits(self, batch: Batch) -> torch.Tensor:
        """-> (B, 3) logits over `RelationLabel` of (target, other) given the plan."""
        t = self._tensors(batch)
        context, polylines, _ = self.encoder(t)
        return self._relation_logits(context, polylines)

    def loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        t = self._tensors(batch)
        context, polylines, mask = self.encoder(t)  # (B, H), (B, P, H), (B, P)
        logits = self._relation_logits(context, polylines)  # (B, 3)
        label = t["relation_label"]  # (B,)
        given = self._given(context, label)  # teacher forcing: the modes of the true relation
        trajectory_loss, metrics, goal_log_probs = self.head.loss_and_goal_log_probs(given, polylines, mask, t)
        modes = self.config.num_modes
        conflicting = self.goal_conflict_weight > 0
        # the best-scored goals' completions: the first num_modes for the clearance term, more for the conflict one
        violation, real, index = self._violations(given, goal_log_probs, t,
                                                  max(modes, GOAL_CONFLICT_CANDIDATES) if conflicting else modes)
        clearance = ((violation[:, :modes] * real[:, :modes]).sum()
                     / real[:, :modes].sum().clamp(min=1))  # m^2 s per mode
        known = label >= 0
        relation_loss = (F.cross_entropy(logits, label, ignore_index=-1) if bool(known.any())
                         else logits.sum() * 0.0)
        loss = trajectory_loss + RELATION_LOSS_WEIGHT * relation_loss + PLAN_CLEARANCE_WEIGHT * clearance
        extra = {}
        if conflicting:
            conflict = self._goal_conflict(goal_log_probs, violation, real, index)
            loss = loss + self.goal_conflict_weight * conflict
            extra["goal_conflict"] = float(conflict.detach())
        accuracy = ((logits.argmax(dim=1) == label) & known).sum() / known.sum().clamp(min=1)
        return loss, {"loss": float(loss.detach()), **metrics, "relation_ce": float(relation_loss.detach()),
                      "relation_accuracy": float(accuracy), "plan_clearance": float(clearance.detach()), **extra}

    def _violations(self, context: torch.Tensor, goal_log_probs: torch.Tensor, t: dict[str, torch.Tensor],
                    k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The completions towards the `k` best-scored goals against the plan -> their violations (B, K), m^2 s
        closer than PLAN_CLEARANCE_M to the plan at the same step; which of them are real goals with a known
        plan (B, K); and the goals' indices (B, K)."""
        k = min(k, goal_log_probs.shape[1])
        best = goal_log_probs.detach().topk(k, dim=1)  # (B, K) indices and log-probs
        rows = torch.arange(goal_log_probs.shape[0], device=goal_log_probs.device)[:, None]
        trajectories = self.head.complete(context, t["goals_m"][rows, best.indices], self.head.plan_input(t),
                                          t["speed_mps"])  # (B, K, T_f, 2)
        plan = t["influencer_future_m"]  # (B, T_f, 2), zeros where the plan is unknown
        known = t["has_influencer"][:, None] & (plan.abs().sum(-1) > 0)  # (B, T_f)
        known = known[:, None, :] & torch.isfinite(best.values)[..., None]  # (B, K, T_f): real goals only
        distance = (trajectories - plan[:, None]).norm(dim=-1)  # (B, K, T_f)
        penalty = F.relu(PLAN_CLEARANCE_M - distance).square()
        per_mode = (penalty * known).sum(dim=-1) * self.config.dt_s  # (B, K): m^2 s too close
        return per_mode, known.any(dim=-1), best.indices

    @staticmethod
    def _goal_conflict(goal_log_probs: torch.Tensor, violation: torch.Tensor, real: torch.Tensor,
                       index: torch.Tensor) -> torch.Tensor:
        """sum_k p_k v_k over the scored goals `index` (B, K) with their violations (B, K) (detached: only the
        scorer learns from it), averaged over the samples with a known plan."""
        probs = goal_log_probs.gather(1, index).exp()  # (B, K), probabilities over all candidates
        expected = (probs * violation.detach() * real).sum(dim=1)  # (B,)
        has_plan = real.any(dim=1)  # (B,)
        return (expected * has_plan).sum() / has_plan.sum().clamp(min=1)

    @torch.inference_mode()
    def respond(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The inference path, one encoder pass -> trajectories (B, N, T_f, 2) in the target's frame,
        their log-probs (B, N), and the relation log-probs (B, 3) over `RelationLabel`."""
        t = trim_padding(self._tensors(batch))
        context, polylines, mask = self.encoder(t)
        relation = self._relation_logits(context, polylines).log_softmax(dim=1)  # (B, 3)
        given = self._given(context, relation.argmax(dim=1))  # the modes of the predicted relation
        trajectories, log_probs = self.head.predict(given, polylines, mask, t)
        return trajectories, log_probs, relation

    @torch.inference_mode()
    def predict(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """-> trajectories (B, N, T_f, 2), log-probs (B, N): `respond` without the relation."""
        trajectories, log_probs, _ = self.respond(batch)
        return trajectories, log_probs
