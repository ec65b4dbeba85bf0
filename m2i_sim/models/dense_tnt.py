"""DenseTNT-style head: score every dense goal candidate, pick N goals by NMS, complete a trajectory per goal.

1. Goal scoring: each candidate (B, G, 2) goes through an MLP, attends to the polyline embeddings,
   is fused with the scene context and scored; a masked log-softmax over the G candidates.
2. Goal selection (inference): greedy NMS over the candidates, best first, suppressing every
   candidate closer than `radius = nms_radius_m * clip(speed / nms_reference_speed_mps, min, max)`
   to a goal already taken, until `num_modes` goals are taken. (DenseTNT's optional local-grid
   refinement around each goal is not implemented.)
3. Trajectory completion: an MLP from (context, goal embedding) to a residual on the straight
   line from the origin to the goal, (T_f, 2); trained with the ground-truth goal (teacher forcing).
Loss: NLL of `goal_target` (ignored where -1) + smooth-L1 of the completed trajectory, masked by
`future_valid`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from m2i_sim.models.config import ModelConfig
from m2i_sim.models.vectornet import MaskedAttention


def nms_radius_m(speed_mps: torch.Tensor, config: ModelConfig) -> torch.Tensor:
    """(B,) speed -> (B,) NMS radius in metres: faster agents get goals spread further apart."""
    scale = (speed_mps.abs() / config.nms_reference_speed_mps).clamp(config.nms_min_scale, config.nms_max_scale)
    return config.nms_radius_m * scale


@torch.no_grad()
def select_goals_nms(goals_m: torch.Tensor, log_probs: torch.Tensor, goal_mask: torch.Tensor,
                     radius_m: torch.Tensor, num_modes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy NMS: goals (B, G, 2), scores (B, G), mask (B, G), radius (B,) -> indices (B, N), scores (B, N).

    Each step takes the best candidate that no earlier pick suppressed. When NMS runs out of
    candidates, the best unpicked valid candidates fill the remaining slots (closer than the
    radius); when even those run out, the slot repeats a pick with score -inf. Rows with no valid
    candidate at all get index 0 and score -inf everywhere (the caller supplies a fallback).
    """
    B = goals_m.shape[0]
    rows = torch.arange(B, device=goals_m.device)
    scores = log_probs.masked_fill(~goal_mask, float("-inf"))  # (B, G)
    available = goal_mask.clone()  # not yet suppressed by NMS
    unpicked = goal_mask.clone()  # not yet taken
    indices, picked_scores = [], []
    for _ in range(num_modes):
        index = scores.masked_fill(~available, float("-inf")).argmax(dim=1)  # (B,)
        has_available = available[rows, index]  # (B,) False when NMS has nothing left in that row
        if not bool(has_available.all()):  # rare: few candidates; fill from the unpicked ones
            has_unpicked = unpicked.any(dim=1)  # (B,)
            best_unpicked = scores.masked_fill(~unpicked, float("-inf")).argmax(dim=1)  # (B,)
            fallback = torch.where(has_unpicked, best_unpicked, scores.argmax(dim=1))  # (B,)
            index = torch.where(has_available, index, fallback)
        score = scores[rows, index].masked_fill(~unpicked[rows, index], float("-inf"))  # (B,)
        chosen = goals_m[rows, index]  # (B, 2)
        distance = torch.linalg.vector_norm(goals_m - chosen[:, None, :], dim=-1)  # (B, G)
        available &= distance >= radius_m[:, None]
        unpicked[rows, index] = False
        indices.append(index)
        picked_scores.append(score)
    return torch.stack(indices, dim=1), torch.stack(picked_scores, dim=1)  # (B, N), (B, N)


def mlp(in_features: int, hidden: int, out_features: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                         nn.Linear(hidden, out_features))


class DenseTNTHead(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        hidden = config.hidden
        self.goal_encoder = nn.Sequential(nn.Linear(2, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.goal_attention = MaskedAttention(hidden, config.attention_heads)
        # the scorer's first layer on [goal, attended map, context], as three linears (no (B, G, 3H) concat)
        self.score_goal = nn.Linear(hidden, hidden)
        self.score_map = nn.Linear(hidden, hidden, bias=False)
        self.score_context = nn.Linear(hidden, hidden, bias=False)
        self.goal_scorer = nn.Sequential(nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.completion = nn.Sequential(mlp(2 * hidden, hidden, hidden), nn.ReLU(),
                                        nn.Linear(hidden, config.future_steps * 2))
        # fraction of the way to the goal at each future step: the straight-line prior
        self.register_buffer("progress", torch.arange(1, config.future_steps + 1) / config.future_steps,
                             persistent=False)

    def goal_log_probs(self, context: torch.Tensor, polylines: torch.Tensor, polyline_mask: torch.Tensor,
                       goals_m: torch.Tensor, goal_mask: torch.Tensor) -> torch.Tensor:
        """context (B, H), polylines (B, P, H), goals (B, G, 2) -> log-probs (B, G), -inf on invalid goals."""
        goals_m = torch.where(goal_mask.unsqueeze(-1), goals_m, 0.0)  # (B, G, 2), padded candidates are inert
        g = self.goal_encoder(goals_m / self.config.goal_scale_m)  # (B, G, H)
        attended = self.goal_attention(g, polylines, polyline_mask)  # (B, G, H)
        fused = self.score_goal(g) + self.score_map(attended) + self.score_context(context).unsqueeze(1)  # (B, G, H)
        logits = self.goal_scorer(fused).squeeze(-1)  # (B, G)
        # rows without any valid candidate keep finite logits so log-softmax never produces NaN
        keep = goal_mask | ~goal_mask.any(dim=1, keepdim=True)  # (B, G)
        log_probs = logits.masked_fill(~keep, float("-inf")).log_softmax(dim=1)  # (B, G)
        return log_probs.masked_fill(~goal_mask, float("-inf"))

    def complete(self, context: torch.Tensor, goals_m: torch.Tensor) -> torch.Tensor:
        """context (B, H), goals (B, K, 2) -> trajectories (B, K, T_f, 2) ending near their goals."""
        B, K, _ = goals_m.shape
        g = self.goal_encoder(goals_m / self.config.goal_scale_m)  # (B, K, H)
        x = torch.cat([context.unsqueeze(1).expand_as(g), g], dim=-1)  # (B, K, 2H)
        residual = self.completion(x).view(B, K, self.config.future_steps, 2)  # (B, K, T_f, 2)
        line = self.progress[None, None, :, None] * goals_m.unsqueeze(2)  # (B, K, T_f, 2)
        return line + residual

    def loss(self, context: torch.Tensor, polylines: torch.Tensor, polyline_mask: torch.Tensor,
             t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        log_probs = self.goal_log_probs(context, polylines, polyline_mask, t["goals_m"], t["goal_mask"])  # (B, G)
        target = t["goal_target"]  # (B,)
        has_goal = target >= 0  # (B,)
        index = target.clamp(min=0)  # (B,)
        nll = -log_probs.gather(1, index[:, None]).squeeze(1)  # (B,)
        nll = torch.where(has_goal, nll, torch.zeros_like(nll))
        goal_nll = nll.sum() / has_goal.sum().clamp(min=1)
        goal = t["goals_m"][torch.arange(index.shape[0], device=index.device), index]  # (B, 2)
        trajectory = self.complete(context, goal.unsqueeze(1)).squeeze(1)  # (B, T_f, 2)
        step_loss = F.smooth_l1_loss(trajectory, t["future_m"], reduction="none").sum(-1)  # (B, T_f)
        valid = t["future_valid"] & has_goal[:, None]  # (B, T_f)
        trajectory_loss = (step_loss * valid).sum() / valid.sum().clamp(min=1)
        with torch.no_grad():
            top1 = ((log_probs.argmax(dim=1) == target) & has_goal).sum() / has_goal.sum().clamp(min=1)
            final = (trajectory - t["future_m"]).norm(dim=-1)  # (B, T_f)
            ade = (final * valid).sum() / valid.sum().clamp(min=1)
        metrics = {"goal_nll": float(goal_nll.detach()), "trajectory_smooth_l1": float(trajectory_loss.detach()),
                   "goal_top1": float(top1), "teacher_forced_ade_m": float(ade)}
        return goal_nll + trajectory_loss, metrics

    @torch.no_grad()
    def predict(self, context: torch.Tensor, polylines: torch.Tensor, polyline_mask: torch.Tensor,
                t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> trajectories (B, N, T_f, 2), log-probs (B, N) normalised over the N selected goals."""
        config = self.config
        goal_mask = t["goal_mask"]
        log_probs = self.goal_log_probs(context, polylines, polyline_mask, t["goals_m"], goal_mask)  # (B, G)
        radius = nms_radius_m(t["speed_mps"], config)  # (B,)
        index, scores = select_goals_nms(t["goals_m"], log_probs, goal_mask, radius, config.num_modes)  # (B, N)
        rows = torch.arange(index.shape[0], device=index.device)[:, None]
        goals = t["goals_m"][rows, index]  # (B, N, 2)
        # No candidate at all (e.g. off the map): one constant-velocity goal straight ahead.
        empty = ~goal_mask.any(dim=1)  # (B,)
        if bool(empty.any()):
            ahead = t["speed_mps"] * config.future_steps * config.dt_s  # (B,)
            fallback = torch.stack([ahead, torch.zeros_like(ahead)], dim=-1)  # (B, 2)
            goals = torch.where(empty[:, None, None], fallback[:, None, :], goals)
            first = torch.full_like(scores, float("-inf"))
            first[:, 0] = 0.0
            scores = torch.where(empty[:, None], first, scores)
        trajectories = self.complete(context, goals)  # (B, N, T_f, 2)
        return trajectories, scores.log_softmax(dim=1)
