"""Baseline Joint (M2I paper, appendix): score goal PAIRS directly instead of factoring the joint.

1. One shared context encoder + DenseTNT goal scorer runs on both agents of the pair, each in its
   own frame (one pass over 2B samples).
2. Each agent keeps its top-k goal candidates by goal log-prob. The paper uses k = 80; on CPU we
   default to k = `DEFAULT_TOP_K` = 16 (256 pairs instead of 6,400), settable as `model.top_k`
   (no parameters depend on it, so a checkpoint loads with any k).
3. The k^2 pairs are scored by an MLP over (context_a, goal_a, context_b, goal_b) plus the pair's
   geometry (goal_b mapped into a's frame, relative to goal_a) and the two goal log-probs; the
   MLP's score is added to the factored prior log p(goal_a) + log p(goal_b) (detached: the goal
   scorer learns only from the goal NLL), and a log-softmax over the k^2 pairs gives the joint
   distribution. Without the prior the MLP alone learns the pair distribution much more slowly.
4. The top K = `config.num_modes` pairs are kept, and each agent's trajectory is completed from its
   goal by the DenseTNT completion MLP; the K log-probs are renormalised over the kept pairs.
Loss: per-agent goal NLL + NLL of the ground-truth goal pair (each agent's candidate nearest its
true final position; during training it is put into the top-k when the scorer missed it) +
smooth-L1 of both agents' trajectories completed from their ground-truth goals.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from m2i_sim.errors import SpecError
from m2i_sim.features.pair import PairBatch
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.dense_tnt import DenseTNTHead
from m2i_sim.models.encoder import ContextEncoder
from m2i_sim.models.predictors import check_batch, to_tensors

DEFAULT_TOP_K = 16  # goals kept per agent (paper: 80); see the module docstring
_LOGPROB_FLOOR = -30.0  # -inf log-probs of padded candidates, as an MLP input


def _cat(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {key: torch.cat([a[key], b[key]], dim=0) for key in a}


class JointBaselinePredictor(nn.Module):
    """K joint goal-pair trajectories with log-probs for the interacting pair of a `PairBatch`."""

    def __init__(self, config: ModelConfig, top_k: int = DEFAULT_TOP_K) -> None:
        super().__init__()
        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
            raise SpecError(f"top_k: expected a positive int, got {top_k!r}")
        self.config = config
        self.top_k = top_k
        hidden = config.hidden
        self.encoder = ContextEncoder(config)
        self.head = DenseTNTHead(config)
        # first layer of the pair MLP, split per input so no (B, k, k, 4H) tensor is built
        self.pair_goal_a = nn.Linear(hidden, hidden)
        self.pair_context_a = nn.Linear(hidden, hidden, bias=False)
        self.pair_goal_b = nn.Linear(hidden, hidden, bias=False)
        self.pair_context_b = nn.Linear(hidden, hidden, bias=False)
        self.pair_geometry = nn.Linear(5, hidden, bias=False)  # d(x, y), |d|, log p_a, log p_b
        self.pair_scorer = nn.Sequential(nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                         nn.Linear(hidden, 1))

    # --- plumbing -------------------------------------------------------------------------------
    def _tensors(self, batch: PairBatch) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        if not isinstance(batch, PairBatch):
            raise SpecError(f"batch: expected a PairBatch, got {type(batch).__name__}")
        check_batch(batch.first, self.config)
        check_batch(batch.second, self.config)
        if batch.second_pose_in_first.shape != (batch.size, 3):
            raise SpecError(f"PairBatch.second_pose_in_first: expected shape ({batch.size}, 3), "
                            f"got {batch.second_pose_in_first.shape}")
        device = next(self.parameters()).device
        t = _cat(to_tensors(batch.first, device), to_tensors(batch.second, device))  # 2B rows: first, then second
        pose = torch.as_tensor(batch.second_pose_in_first, dtype=torch.float32, device=device)  # (B, 3)
        return t, pose

    def _encode(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> context (2B, H), goal log-probs (2B, G)."""
        context, polylines, mask = self.encoder(t)
        return context, self.head.goal_log_probs(context, polylines, mask, t["goals_m"], t["goal_mask"])

    def _top_k(self, log_probs: torch.Tensor, goal_mask: torch.Tensor,
               force: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(2B, G) -> candidate indices (2B, k) and their validity (2B, k); `force` (2B,) indices
        (-1: none) are put in the last slot when absent."""
        k = min(self.top_k, log_probs.shape[1])
        index = log_probs.detach().topk(k, dim=1).indices  # (2B, k)
        if force is not None:
            missing = (force >= 0) & ~(index == force[:, None]).any(dim=1)  # (2B,)
            index[:, -1] = torch.where(missing, force, index[:, -1])
        return index, goal_mask.gather(1, index)

    def _pair_log_probs(self, context: torch.Tensor, goals: torch.Tensor, goal_log_probs: torch.Tensor,
                        valid: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """context (2B, H), goals (2B, k, 2), their log-probs and validity (2B, k), pose (B, 3)
        -> (B, k, k) log-probs over goal pairs (a's candidate i, b's candidate j), -inf on invalid pairs."""
        B = pose.shape[0]
        scale = self.config.goal_scale_m
        embedded = self.head.embed_goals(goals)  # (2B, k, H)
        u_a = self.pair_goal_a(embedded[:B]) + self.pair_context_a(context[:B]).unsqueeze(1)  # (B, k, H)
        u_b = self.pair_goal_b(embedded[B:]) + self.pair_context_b(context[B:]).unsqueeze(1)  # (B, k, H)
        c, s = pose[:, 2].cos(), pose[:, 2].sin()  # (B,)
        rotation = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], 1)  # (B, 2, 2), row-vector form
        goals_b_in_a = goals[B:] @ rotation + pose[:, None, :2]  # (B, k, 2)
        delta = (goals_b_in_a.unsqueeze(1) - goals[:B].unsqueeze(2)) / scale  # (B, k, k, 2)
        lp = goal_log_probs.detach().clamp(min=_LOGPROB_FLOOR) / -_LOGPROB_FLOOR  # (2B, k), in [-1, 0]
        k = goals.shape[1]
        geometry = torch.cat([delta, delta.norm(dim=-1, keepdim=True),
                              lp[:B, :, None, None].expand(B, k, k, 1),
                              lp[B:, None, :, None].expand(B, k, k, 1)], dim=-1)  # (B, k, k, 5)
        hidden = u_a.unsqueeze(2) + u_b.unsqueeze(1) + self.pair_geometry(geometry)  # (B, k, k, H)
        prior = goal_log_probs.detach().clamp(min=_LOGPROB_FLOOR)  # (2B, k)
        # the MLP scores each pair on top of the factored prior log p(goal_a) + log p(goal_b)
        logits = self.pair_scorer(hidden).squeeze(-1) + prior[:B, :, None] + prior[B:, None, :]  # (B, k, k)
        pair_valid = valid[:B].unsqueeze(2) & valid[B:].unsqueeze(1)  # (B, k, k)
        keep = pair_valid | ~pair_valid.flatten(1).any(dim=1)[:, None, None]  # never an all -inf row
        log_probs = logits.masked_fill(~keep, float("-inf")).flatten(1).log_softmax(dim=1).view(B, k, k)
        return log_probs.masked_fill(~pair_valid, float("-inf"))

    # --- training -------------------------------------------------------------------------------
    def forward(self, batch: PairBatch) -> tuple[torch.Tensor, dict[str, float]]:
        return self.loss(batch)

    def loss(self, batch: PairBatch) -> tuple[torch.Tensor, dict[str, float]]:
        t, pose = self._tensors(batch)
        B = pose.shape[0]
        context, log_probs = self._encode(t)  # (2B, H), (2B, G)
        target = t["goal_target"]  # (2B,)
        has_goal = target >= 0
        index = target.clamp(min=0)
        rows = torch.arange(2 * B, device=target.device)
        nll = -log_probs[rows, index]  # (2B,)
        goal_nll = torch.where(has_goal, nll, torch.zeros_like(nll)).sum() / has_goal.sum().clamp(min=1)

        candidates, valid = self._top_k(log_probs, t["goal_mask"], target)  # (2B, k)
        goals = t["goals_m"].gather(1, candidates[..., None].expand(-1, -1, 2))  # (2B, k, 2)
        pair_lp = self._pair_log_probs(context, goals, log_probs.gather(1, candidates), valid, pose)  # (B, k, k)
        position = (candidates == target[:, None]).float().argmax(dim=1)  # (2B,) slot of the true goal
        both = has_goal[:B] & has_goal[B:]  # (B,)
        pair_rows = torch.arange(B, device=target.device)
        pair_nll_each = -pair_lp[pair_rows, position[:B], position[B:]]  # (B,)
        pair_nll = torch.where(both, pair_nll_each, torch.zeros_like(pair_nll_each)).sum() / both.sum().clamp(min=1)

        true_goal = t["goals_m"][rows, index]  # (2B, 2)
        trajectory = self.head.complete(context, true_goal.unsqueeze(1)).squeeze(1)  # (2B, T_f, 2)
        step_loss = F.smooth_l1_loss(trajectory, t["future_m"], reduction="none").sum(-1)  # (2B, T_f)
        step_valid = t["future_valid"] & has_goal[:, None]  # (2B, T_f)
        trajectory_loss = (step_loss * step_valid).sum() / step_valid.sum().clamp(min=1)
        loss = goal_nll + pair_nll + trajectory_loss
        with torch.no_grad():
            best = pair_lp.flatten(1).argmax(dim=1)  # (B,)
            k = pair_lp.shape[1]
            hit = (best == position[:B] * k + position[B:]) & both
            pair_top1 = hit.sum() / both.sum().clamp(min=1)
        metrics = {"loss": float(loss.detach()), "goal_nll": float(goal_nll.detach()),
                   "pair_nll": float(pair_nll.detach()), "trajectory_smooth_l1": float(trajectory_loss.detach()),
                   "pair_top1": float(pair_top1)}
        return loss, metrics

    # --- inference ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, batch: PairBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """-> trajectories (B, K, 2, T_f, 2), each agent in its own frame (metres), and log-probs (B, K)
        normalised over the K kept goal pairs (K = config.num_modes; -inf where fewer pairs exist)."""
        config = self.config
        t, pose = self._tensors(batch)
        B = pose.shape[0]
        context, log_probs = self._encode(t)  # (2B, H), (2B, G)
        candidates, valid = self._top_k(log_probs, t["goal_mask"], None)  # (2B, k)
        goals = t["goals_m"].gather(1, candidates[..., None].expand(-1, -1, 2))  # (2B, k, 2)
        candidate_lp = log_probs.gather(1, candidates)  # (2B, k)
        # an agent without any candidate (off the map) gets one constant-velocity goal straight ahead
        empty = ~t["goal_mask"].any(dim=1)  # (2B,)
        if bool(empty.any()):
            ahead = t["speed_mps"] * config.future_steps * config.dt_s  # (2B,)
            fallback = torch.stack([ahead, torch.zeros_like(ahead)], dim=-1)  # (2B, 2)
            goals[:, 0] = torch.where(empty[:, None], fallback, goals[:, 0])
            valid[:, 0] |= empty
            candidate_lp[:, 0] = torch.where(empty, torch.zeros_like(ahead), candidate_lp[:, 0])
        pair_lp = self._pair_log_probs(context, goals, candidate_lp, valid, pose).flatten(1)  # (B, k*k)
        k = goals.shape[1]
        K = min(config.num_modes, k * k)
        scores, flat = pair_lp.topk(K, dim=1)  # (B, K)
        rows = torch.arange(B, device=flat.device)[:, None]
        goal_a = goals[:B][rows, flat // k]  # (B, K, 2)
        goal_b = goals[B:][rows, flat % k]  # (B, K, 2)
        traj_a = self.head.complete(context[:B], goal_a)  # (B, K, T_f, 2)
        traj_b = self.head.complete(context[B:], goal_b)  # (B, K, T_f, 2)
        trajectories = torch.stack([traj_a, traj_b], dim=2)  # (B, K, 2, T_f, 2)
        if K < config.num_modes:  # fewer pairs than modes: repeat the last one with -inf
            pad = config.num_modes - K
            trajectories = torch.cat([trajectories, trajectories[:, -1:].expand(-1, pad, -1, -1, -1)], dim=1)
            scores = torch.cat([scores, torch.full((B, pad), float("-inf"), device=scores.device)], dim=1)
        return trajectories, scores.log_softmax(dim=1)
