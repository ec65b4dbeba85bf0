"""DenseTNT-style head: score every dense goal candidate, pick N goals by NMS, complete a trajectory per goal.

1. Goal scoring: each candidate (B, G, 2) goes through an MLP, attends to the polyline embeddings,
   is fused with the scene context and scored; a masked log-softmax over the G candidates.
   At inference `predict` uses `goal_log_probs_inference`, the same function with the linear maps
   folded into per-sample matrices (less work per candidate; equal up to float rounding).
2. Goal selection (inference): greedy NMS over the candidates, best first, suppressing every
   candidate closer than `radius = nms_radius_m * clip(speed / nms_reference_speed_mps, min, max)`
   to a goal already taken, until `num_modes` goals are taken. (DenseTNT's optional local-grid
   refinement around each goal is not implemented.)
3. Trajectory completion: an MLP from (context, goal embedding) to a residual on the straight
   line from the origin to the goal, (T_f, 2); trained with the ground-truth goal (teacher forcing).
   The line's progress is uniform (constant speed from t = 0, DenseTNT's), or with
   `ModelConfig.speed_anchored_completion` constant acceleration from the agent's current speed
   (`speed_anchored_progress`), so the residual need not undo a jump in speed at the first step.
With `ModelConfig.goal_plan_features` (the plan-aware reactor) every goal candidate also reads where it
lies relative to the other agent's plan (`plan_goal_features`: its offset from the plan's last known
point, its distance to the plan's nearest point and that point's time), added to the goal encoder's first
layer through `plan_goal`, a linear map that starts at zero. A goal past where a braking lead will be in
8 s, or on the plan's path when the plan is there, is then one linear feature away from the scorer
instead of something to infer from a max-pooled polyline embedding.
Loss: NLL of `goal_target` (ignored where -1) + smooth-L1 of the completed trajectory, masked by
`future_valid`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from m2i_sim.errors import SpecError
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.vectornet import MaskedAttention

NUM_PLAN_GOAL_FEATURES = 5  # (dx, dy) to the plan's end, distance to its nearest point, that point's time, known
PLAN_SAMPLE_EVERY = 5  # the plan's steps each goal is compared with: every 5th (0.5 s at 10 Hz)


@dataclasses.dataclass(frozen=True)
class GoalPlan:
    """The other agent's plan in the target's frame, as the goal scorer reads it."""

    positions_m: torch.Tensor  # (B, T_f, 2), zeros where unknown
    known: torch.Tensor  # (B, T_f) bool

    @classmethod
    def of(cls, t: dict[str, torch.Tensor]) -> GoalPlan:
        """From a batch's `influencer_future_m` and `has_influencer` (a zero step is an unknown one, as the
        builder writes them)."""
        plan = t["influencer_future_m"]  # (B, T_f, 2)
        return cls(plan, t["has_influencer"][:, None] & (plan.abs().sum(-1) > 0))


def plan_goal_features(goals_m: torch.Tensor, plan: GoalPlan, scale_m: float) -> torch.Tensor:
    """goals (B, G, 2) and a plan -> (B, G, NUM_PLAN_GOAL_FEATURES), O(1) numbers:
    (goal - the plan's last known point) / scale (2), the distance to the plan's nearest point among every
    PLAN_SAMPLE_EVERY-th step / scale, that point's time as a share of the horizon, and 1 where the plan is
    known at all. All zero for a sample without a plan."""
    B, T, _ = plan.positions_m.shape
    known = plan.known  # (B, T)
    steps = torch.arange(1, T + 1, device=goals_m.device)  # (T,)
    last = (known * steps).argmax(dim=1)  # (B,): the last known step (0 when none is)
    rows = torch.arange(B, device=goals_m.device)
    end = plan.positions_m[rows, last]  # (B, 2)
    has_plan = known.any(dim=1)  # (B,)
    offset = (goals_m - end[:, None]) / scale_m  # (B, G, 2)
    sampled = slice(PLAN_SAMPLE_EVERY - 1, None, PLAN_SAMPLE_EVERY)
    points, sampled_known = plan.positions_m[:, sampled], known[:, sampled]  # (B, S, 2), (B, S)
    distance = torch.cdist(goals_m, points, compute_mode="donot_use_mm_for_euclid_dist")  # (B, G, S)
    distance = distance.masked_fill(~sampled_known[:, None, :], float("inf"))
    nearest, index = distance.min(dim=-1)  # (B, G) each
    any_sampled = sampled_known.any(dim=1)[:, None]  # (B, 1)
    nearest = torch.where(any_sampled, nearest / scale_m, torch.zeros_like(nearest))  # (B, G)
    time_share = torch.where(any_sampled, (index + 1).float() * PLAN_SAMPLE_EVERY / T,
                             torch.zeros_like(nearest))  # (B, G)
    features = torch.cat([offset, nearest[..., None], time_share[..., None],
                          torch.ones_like(nearest)[..., None]], dim=-1)  # (B, G, F)
    return features * has_plan[:, None, None]


def speed_anchored_progress(goals_m: torch.Tensor, speed_mps: torch.Tensor, steps: int, dt_s: float) -> torch.Tensor:
    """goals (B, K, 2), current speeds (B,) -> (B, K, T_f) share of the way to each goal at each future step.

    Constant acceleration from the current speed v0 that covers the straight-line distance L in the horizon
    T: s(t) = v0 t + a t^2 / 2 with a = 2 (L - v0 T) / T^2. Where that would stop and reverse before T
    (L < v0 T / 2), it brakes to a stop at L instead, at t_s = 2 L / v0, and stays there. A goal at the
    origin gets uniform shares (its line is zero anyway)."""
    length = torch.linalg.vector_norm(goals_m, dim=-1)  # (B, K)
    v0 = speed_mps.clamp(min=0.0)[:, None, None]  # (B, 1, 1)
    horizon = steps * dt_s
    t = torch.arange(1, steps + 1, device=goals_m.device, dtype=goals_m.dtype) * dt_s  # (T_f,)
    L = length[..., None]  # (B, K, 1)
    accel = 2.0 * (L - v0 * horizon) / horizon**2  # (B, K, 1)
    s = v0 * t + 0.5 * accel * t**2  # (B, K, T_f)
    stop_s = 2.0 * L / v0.clamp(min=1e-6)  # (B, K, 1): when the braking profile reaches L
    braking = torch.where(t < stop_s, v0 * t - 0.5 * (v0 / stop_s.clamp(min=1e-6)) * t**2, L)  # (B, K, T_f)
    s = torch.where(L < 0.5 * v0 * horizon, braking, s)
    uniform = (t / horizon).expand_as(s)
    return torch.where(L > 1e-6, s / L.clamp(min=1e-6), uniform)


def nms_radius_m(speed_mps: torch.Tensor, config: ModelConfig) -> torch.Tensor:
    """(B,) speed -> (B,) NMS radius in metres: faster agents get goals spread further apart."""
    scale = (speed_mps.abs() / config.nms_reference_speed_mps).clamp(config.nms_min_scale, config.nms_max_scale)
    return config.nms_radius_m * scale


def _vector_norm_f32(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """float32 sqrt(fma(dy, dy, dx * dx)): the float32 formula of torch's CPU `vector_norm` over a size-2
    dimension (the fused multiply-add is exact in float64, whose sum is then rounded to float32)."""
    square = (dx * dx).astype(np.float64)  # float32 product, as torch rounds it
    dy64 = dy.astype(np.float64)
    return np.sqrt((square + dy64 * dy64).astype(np.float32))


@torch.inference_mode()
def select_goals_nms(goals_m: torch.Tensor, log_probs: torch.Tensor, goal_mask: torch.Tensor,
                     radius_m: torch.Tensor, num_modes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy NMS: goals (B, G, 2), scores (B, G), mask (B, G), radius (B,) -> indices (B, N), scores (B, N).

    Each step takes the best candidate that no earlier pick suppressed. When NMS runs out of
    candidates, the best unpicked valid candidates fill the remaining slots (closer than the
    radius); when even those run out, the slot repeats a pick with score -inf. Rows with no valid
    candidate at all get index 0 and score -inf everywhere (the caller supplies a fallback).

    `select_goals_nms_reference` states the rule step by step in torch. On CPU, for the inputs the model
    gives (every radius > 0, a finite score on every valid candidate), this runs the same steps in numpy
    at a third of the cost (a dozen torch ops per step cost more than the arithmetic): the candidates are
    sorted once (best first, equal scores by index, as argmax breaks ties), so "the best candidate not yet
    suppressed" is the first one still available in that order, and since a pick suppresses itself
    (radius > 0) "not yet suppressed" also means "not yet taken". Distances use torch's float32 formula
    (`_vector_norm_f32`), so the picks and scores are those of the reference (tests compare them). A step
    that finds nothing left to pick in some row hands over to the reference loop from there.
    """
    on_cpu = all(t.device.type == "cpu" for t in (goals_m, log_probs, goal_mask, radius_m))
    if not on_cpu or any(t.dtype != torch.float32 for t in (goals_m, log_probs, radius_m)):
        return select_goals_nms_reference(goals_m, log_probs, goal_mask, radius_m, num_modes)
    mask = goal_mask.detach().numpy()  # (B, G) (CPU tensors: views, no copies)
    score = np.where(mask, log_probs.detach().numpy(), np.float32(-np.inf))  # (B, G) the reference's masked scores
    radius = radius_m.detach().numpy()[:, None]  # (B, 1)
    if not (radius > 0).all() or not np.array_equal(np.isfinite(score), mask):
        return select_goals_nms_reference(goals_m, log_probs, goal_mask, radius_m, num_modes)
    B = score.shape[0]
    rows, column = np.arange(B), np.arange(B)[:, None]
    order = np.argsort(-score, axis=1, kind="stable")  # (B, G) best first; equal scores by index
    goals = goals_m.detach().numpy()
    x, y = goals[..., 0][column, order], goals[..., 1][column, order]  # (B, G) each, in that order
    available = mask[column, order]  # (B, G) in that order: not yet suppressed (nor taken)
    picks: list[np.ndarray] = []  # (B,) candidate indices
    for _ in range(num_modes):
        first = available.argmax(axis=1)  # (B,) the first still available in score order
        if not available[rows, first].all():  # rare: a row has nothing left to pick; the general loop
            unsorted = np.zeros_like(available)
            unsorted[column, order] = available
            return _nms_steps(goals_m, torch.from_numpy(score), goal_mask, torch.from_numpy(unsorted),
                              [torch.from_numpy(i) for i in picks], radius_m, num_modes)
        picks.append(order[rows, first])
        distance = _vector_norm_f32(x - x[rows, first][:, None], y - y[rows, first][:, None])  # (B, G)
        available &= distance >= radius
    index = np.stack(picks, axis=1)  # (B, N)
    return torch.from_numpy(index), torch.from_numpy(score[column, index])  # (B, N), (B, N)


@torch.inference_mode()
def select_goals_nms_reference(goals_m: torch.Tensor, log_probs: torch.Tensor, goal_mask: torch.Tensor,
                               radius_m: torch.Tensor, num_modes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`select_goals_nms`, step by step as stated there (any radius)."""
    scores = log_probs.masked_fill(~goal_mask, float("-inf"))  # (B, G)
    return _nms_steps(goals_m, scores, goal_mask, goal_mask.clone(), [], radius_m, num_modes)


def _nms_steps(goals_m: torch.Tensor, scores: torch.Tensor, goal_mask: torch.Tensor, available: torch.Tensor,
               picks: list[torch.Tensor], radius_m: torch.Tensor, num_modes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The general NMS loop from the state after len(picks) picks: goals (B, G, 2), masked scores (B, G),
    mask (B, G), `available` (B, G) not yet suppressed (updated in place), picks: (B,) candidate indices, each
    a candidate still available when it was taken (its score is `scores` there), radius (B,)."""
    B = goals_m.shape[0]
    rows = torch.arange(B, device=goals_m.device)
    indices = list(picks)  # (B,) each
    picked_scores = [scores[rows, index] for index in indices]  # (B,) each
    unpicked = goal_mask.clone()  # not yet taken
    for index in indices:
        unpicked[rows, index] = False
    for _ in range(num_modes - len(indices)):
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


def _batched_mm(a: torch.Tensor, b: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """(B, n, k) @ (B, k, m) (+ add, (B, n, m) or (B, 1, m)); batch 1 goes through one mm / addmm (faster than bmm)."""
    if a.shape[0] == 1:
        out = torch.mm(a[0], b[0]) if add is None else torch.addmm(add[0], a[0], b[0])
        return out.unsqueeze(0)
    return torch.bmm(a, b) if add is None else torch.baddbmm(add, a, b)  # add broadcasts over n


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
        # the plan's features into the goal encoder's first layer; zero at the start, so a model initialised
        # from one without them starts as it (only built when configured: older checkpoints load unchanged)
        if config.goal_plan_features:
            self.plan_goal = nn.Linear(NUM_PLAN_GOAL_FEATURES, hidden, bias=False)
            nn.init.zeros_(self.plan_goal.weight)
        # fraction of the way to the goal at each future step: the straight-line prior
        self.register_buffer("progress", torch.arange(1, config.future_steps + 1) / config.future_steps,
                             persistent=False)

    def plan_input(self, t: dict[str, torch.Tensor]) -> GoalPlan | None:
        """The batch's plan when this head reads one (`ModelConfig.goal_plan_features`), else None."""
        return GoalPlan.of(t) if self.config.goal_plan_features else None

    def _goal_hidden(self, goals_m: torch.Tensor, plan: GoalPlan | None) -> torch.Tensor:
        """goals (B, G, 2) -> (B, G, H): the goal encoder's hidden layer, ReLU(W_1 goal + b_1 [+ W_p plan features])."""
        scale = self.config.goal_scale_m
        pre = self.goal_encoder[0](goals_m / scale)  # (B, G, H)
        if self.config.goal_plan_features:
            if plan is None:
                raise SpecError("plan: this head reads the other agent's plan (goal_plan_features), none given")
            pre = pre + self.plan_goal(plan_goal_features(goals_m, plan, scale))
        return torch.relu(pre)

    def embed_goals(self, goals_m: torch.Tensor, plan: GoalPlan | None = None) -> torch.Tensor:
        """goals (B, G, 2) -> goal embeddings (B, G, H)."""
        return self.goal_encoder[2](self._goal_hidden(goals_m, plan))

    def goal_log_probs(self, context: torch.Tensor, polylines: torch.Tensor, polyline_mask: torch.Tensor,
                       goals_m: torch.Tensor, goal_mask: torch.Tensor, plan: GoalPlan | None = None) -> torch.Tensor:
        """context (B, H), polylines (B, P, H), goals (B, G, 2) -> log-probs (B, G), -inf on invalid goals."""
        goals_m = torch.where(goal_mask.unsqueeze(-1), goals_m, 0.0)  # (B, G, 2), padded candidates are inert
        g = self.embed_goals(goals_m, plan)  # (B, G, H)
        attended = self.goal_attention(g, polylines, polyline_mask)  # (B, G, H)
        fused = self.score_goal(g) + self.score_map(attended) + self.score_context(context).unsqueeze(1)  # (B, G, H)
        logits = self.goal_scorer(fused).squeeze(-1)  # (B, G)
        # rows without any valid candidate keep finite logits so log-softmax never produces NaN
        keep = goal_mask | ~goal_mask.any(dim=1, keepdim=True)  # (B, G)
        log_probs = logits.masked_fill(~keep, float("-inf")).log_softmax(dim=1)  # (B, G)
        return log_probs.masked_fill(~goal_mask, float("-inf"))

    def goal_log_probs_inference(self, context: torch.Tensor, polylines: torch.Tensor,
                                 polyline_mask: torch.Tensor, goals_m: torch.Tensor,
                                 goal_mask: torch.Tensor, plan: GoalPlan | None = None) -> torch.Tensor:
        """`goal_log_probs` (same arguments, same function up to float rounding) with less work per candidate.

        Per candidate, `goal_log_probs` runs the goal encoder's second linear, the attention's query and
        output projections, score_goal and score_map: five (H x H) maps around a softmax over the P
        polylines. All of them are linear in the encoder's hidden layer r = ReLU(W_1 goal + b_1), so they
        fold into per-sample matrices (g = W_2 r + b_2, q = W_q g + b_q, d = H / heads):
          score_h,j = q_h . k_h,j / sqrt(d) = r . (W_2^T W_q,h^T k_h,j) / sqrt(d) + (bias, per j)
          score_goal(g) = (W_goal W_2) r + W_goal b_2 + b_goal
          score_map(out(attention)) = sum_h,j p_h,j (W_map W_out,h v_h,j) + W_map b_out
        so per candidate there are three products, (G, H) x (H, heads P) for every attention score,
        (G, H) x (H, H) for score_goal and (G, heads P) x (heads P, H) for the attended-map term, each with
        its bias added inside: ~40% fewer multiply-adds per candidate than the unfolded form, and far fewer
        ops. Used by `predict` (eval mode); training keeps `goal_log_probs`, the unfolded form, which is
        also what tests/test_inference_speed.py compares this with.
        """
        attention = self.goal_attention
        B, P, H = polylines.shape
        heads = attention.heads
        d = H // heads
        scale = d ** -0.5
        second = self.goal_encoder[2]  # Linear(H, H) after the hidden layer's ReLU
        all_goals = bool(goal_mask.all())  # (no padding: the usual batch-1 case after trimming)
        if not all_goals:
            goals_m = torch.where(goal_mask.unsqueeze(-1), goals_m, 0.0)  # (B, G, 2), padded candidates are inert
        r = self._goal_hidden(goals_m, plan)  # (B, G, H): the goal encoder's hidden layer
        # --- per-sample maps (cost independent of G)
        k, v = attention.key_value(polylines).split(H, dim=-1)  # (B, P, H) each
        k = k.view(B, P, heads, d).transpose(1, 2)  # (B, h, P, d)
        v = v.view(B, P, heads, d).transpose(1, 2)  # (B, h, P, d)
        key_maps = torch.matmul(k, attention.query.weight.view(heads, d, H)) * scale  # (B, h, P, H), g-space
        key_bias = torch.matmul(k, attention.query.bias.view(heads, d, 1)).squeeze(-1) * scale  # (B, h, P)
        g_maps = torch.cat([key_maps.reshape(B, heads * P, H),
                            self.score_goal.weight.expand(B, H, H)], dim=1)  # (B, h P + H, H), g-space
        r_maps = torch.matmul(g_maps, second.weight)  # (B, h P + H, H): through W_2, into r-space
        r_bias = torch.matmul(g_maps, second.bias)  # (B, h P + H): what b_2 adds
        key_bias = (key_bias.reshape(B, heads * P) + r_bias[:, :heads * P]).view(B, heads, P)
        if not bool(polyline_mask.all()):
            key_bias = key_bias.masked_fill(~polyline_mask[:, None, :], float("-inf"))  # (B, h, P)
        map_out = self.score_map.weight @ attention.out.weight  # (H, H): W_map W_out
        value_maps = torch.matmul(v, map_out.view(H, heads, d).permute(1, 2, 0))  # (B, h, P, H)
        constant = (self.score_goal.bias + self.score_map.weight @ attention.out.bias
                    + self.score_context(context) + r_bias[:, heads * P:])  # (B, H)
        # --- per candidate: three products, the biases added inside them
        scores = _batched_mm(r, r_maps[:, :heads * P].transpose(1, 2),
                             add=key_bias.reshape(B, 1, heads * P))  # (B, G, h P)
        G = scores.shape[1]
        weights = scores.view(B, G, heads, P).softmax(dim=-1).view(B, G, heads * P)  # (B, G, h P)
        goal_term = _batched_mm(r, r_maps[:, heads * P:].transpose(1, 2), add=constant.unsqueeze(1))  # (B, G, H)
        fused = _batched_mm(weights, value_maps.reshape(B, heads * P, H), add=goal_term)  # (B, G, H)
        logits = self.goal_scorer(fused).squeeze(-1)  # (B, G)
        if all_goals:
            return logits.log_softmax(dim=1)  # (B, G)
        keep = goal_mask | ~goal_mask.any(dim=1, keepdim=True)  # (B, G)
        log_probs = logits.masked_fill(~keep, float("-inf")).log_softmax(dim=1)  # (B, G)
        return log_probs.masked_fill(~goal_mask, float("-inf"))

    def complete(self, context: torch.Tensor, goals_m: torch.Tensor, plan: GoalPlan | None = None,
                 speed_mps: torch.Tensor | None = None) -> torch.Tensor:
        """context (B, H), goals (B, K, 2) [, speeds (B,)] -> trajectories (B, K, T_f, 2) ending near their goals."""
        config = self.config
        B, K, _ = goals_m.shape
        g = self.embed_goals(goals_m, plan)  # (B, K, H)
        x = torch.cat([context.unsqueeze(1).expand_as(g), g], dim=-1)  # (B, K, 2H)
        residual = self.completion(x).view(B, K, config.future_steps, 2)  # (B, K, T_f, 2)
        if config.speed_anchored_completion:
            if speed_mps is None:
                raise SpecError("speed_mps: this head's completion starts from the current speed "
                                "(speed_anchored_completion), none given")
            progress = speed_anchored_progress(goals_m, speed_mps, config.future_steps, config.dt_s)  # (B, K, T_f)
        else:
            progress = self.progress[None, None, :]  # (1, 1, T_f)
        line = progress.unsqueeze(-1) * goals_m.unsqueeze(2)  # (B, K, T_f, 2)
        return line + residual

    def loss(self, context: torch.Tensor, polylines: torch.Tensor, polyline_mask: torch.Tensor,
             t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        loss, metrics, _ = self.loss_and_goal_log_probs(context, polylines, polyline_mask, t)
        return loss, metrics

    def loss_and_goal_log_probs(self, context: torch.Tensor, polylines: torch.Tensor, polyline_mask: torch.Tensor,
                                t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
        """`loss`, and the goal log-probs (B, G) it scored (for a caller that adds terms on predicted goals)."""
        plan = self.plan_input(t)
        log_probs = self.goal_log_probs(context, polylines, polyline_mask, t["goals_m"], t["goal_mask"],
                                        plan)  # (B, G)
        target = t["goal_target"]  # (B,)
        has_goal = target >= 0  # (B,)
        index = target.clamp(min=0)  # (B,)
        nll = -log_probs.gather(1, index[:, None]).squeeze(1)  # (B,)
        nll = torch.where(has_goal, nll, torch.zeros_like(nll))
        goal_nll = nll.sum() / has_goal.sum().clamp(min=1)
        goal = t["goals_m"][torch.arange(index.shape[0], device=index.device), index]  # (B, 2)
        trajectory = self.complete(context, goal.unsqueeze(1), plan, t["speed_mps"]).squeeze(1)  # (B, T_f, 2)
        step_loss = F.smooth_l1_loss(trajectory, t["future_m"], reduction="none").sum(-1)  # (B, T_f)
        valid = t["future_valid"] & has_goal[:, None]  # (B, T_f)
        trajectory_loss = (step_loss * valid).sum() / valid.sum().clamp(min=1)
        with torch.no_grad():
            top1 = ((log_probs.argmax(dim=1) == target) & has_goal).sum() / has_goal.sum().clamp(min=1)
            final = (trajectory - t["future_m"]).norm(dim=-1)  # (B, T_f)
            ade = (final * valid).sum() / valid.sum().clamp(min=1)
        metrics = {"goal_nll": float(goal_nll.detach()), "trajectory_smooth_l1": float(trajectory_loss.detach()),
                   "goal_top1": float(top1), "teacher_forced_ade_m": float(ade)}
        return goal_nll + trajectory_loss, metrics, log_probs

    @torch.inference_mode()
    def predict(self, context: torch.Tensor, polylines: torch.Tensor, polyline_mask: torch.Tensor,
                t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> trajectories (B, N, T_f, 2), log-probs (B, N) normalised over the N selected goals."""
        config = self.config
        goal_mask = t["goal_mask"]
        # the folded scorer has no attention dropout: in train mode (dropout > 0) score the unfolded way
        score = self.goal_log_probs if self.training else self.goal_log_probs_inference
        plan = self.plan_input(t)
        log_probs = score(context, polylines, polyline_mask, t["goals_m"], goal_mask, plan)  # (B, G)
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
        trajectories = self.complete(context, goals, plan, t["speed_mps"])  # (B, N, T_f, 2)
        return trajectories, scores.log_softmax(dim=1)
