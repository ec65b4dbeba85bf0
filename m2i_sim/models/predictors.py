"""The three M2I predictors built from one encoder: relation, marginal and conditional trajectory.

`RelationPredictor`: context encoder + relation head (Linear(2 hidden, 128) -> LayerNorm -> ReLU ->
Linear(128, 3)) over the first agent's context and the second agent's polyline embedding,
cross-entropy over `relation_label` (`RelationLabel` values, -1 ignored). With the config's
`relation_pair_features` the head also reads an embedding of the pair's hand-made geometry
(`FeatureBatch.pair_features`; Linear(3 hidden, 128) then).
`TrajectoryPredictor`: context encoder + DenseTNT head. The marginal and the conditional predictor
are the same class; the conditional one's config has the influencer-future raster channels (and its
features carry the influencer's future as an extra polyline).

Both take either a `FeatureBatch` (numpy; checked against the config, then moved to the model's
device) or the dict that `to_tensors` returns. Polyline 0 of every sample is the target agent's
history (for the relation model: the first agent of the ordered pair).

`predict` is the inference path (the closed loop calls it at every replan, batch 1): it runs in
`torch.inference_mode`, drops the batch's shared trailing padding (`trim_padding`), encodes only the real
vectors (`Subgraph.forward_packed`), scores goals with the folded scorer
(`DenseTNTHead.goal_log_probs_inference`) and runs NMS in numpy on CPU: the outputs of `forward` / `loss` /
`goal_log_probs` (the training path, unchanged) up to float rounding (tests/test_inference_speed.py).
"""

from __future__ import annotations

from typing import Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from m2i_sim.errors import SpecError
from m2i_sim.features.batch import NUM_PAIR_FEATURES, FeatureBatch
from m2i_sim.models.config import ModelConfig
from m2i_sim.models.dense_tnt import DenseTNTHead
from m2i_sim.models.encoder import ContextEncoder

Batch = Union[FeatureBatch, dict[str, torch.Tensor]]

_FLOAT = ("vectors", "raster", "goals_m", "speed_mps", "future_m", "influencer_future_m", "pair_features",
          "other_future_m")
_BOOL = ("vector_mask", "polyline_mask", "goal_mask", "future_valid", "has_influencer", "other_future_valid")
_INT = ("goal_target", "relation_label")


def check_batch(batch: FeatureBatch, config: ModelConfig) -> None:
    """Raise `SpecError` naming the field when a batch does not fit the config or itself."""
    def fail(field: str, why: str) -> None:
        raise SpecError(f"FeatureBatch.{field}: {why}")

    if batch.vectors.ndim != 4:
        fail("vectors", f"expected (B, P, V, C), got shape {batch.vectors.shape}")
    B, P, V, C = batch.vectors.shape
    if C != config.vector_channels:
        fail("vectors", f"{C} channels but the model's config has vector_channels={config.vector_channels}")
    T = config.future_steps
    if batch.goals_m.ndim != 3 or batch.goals_m.shape[0] != B or batch.goals_m.shape[2] != 2:
        fail("goals_m", f"expected ({B}, G, 2), got {batch.goals_m.shape}")
    G = batch.goals_m.shape[1]
    R, S = config.raster_channels, config.raster_size_px
    expected = {"vector_mask": (B, P, V), "polyline_mask": (B, P), "raster": (B, R, S, S), "goal_mask": (B, G),
                "speed_mps": (B,), "future_m": (B, T, 2), "future_valid": (B, T), "goal_target": (B,),
                "relation_label": (B,), "influencer_future_m": (B, T, 2), "has_influencer": (B,),
                "pair_features": (B, NUM_PAIR_FEATURES), "other_future_m": (B, T, 2), "other_future_valid": (B, T)}
    for field, shape in expected.items():
        value = getattr(batch, field)
        if value.shape != shape:
            fail(field, f"expected shape {shape} for this model's config, got {value.shape}")
    kinds = {**{f: "f" for f in _FLOAT}, **{f: "b" for f in _BOOL}, **{f: "iu" for f in _INT}}
    for field, kind in kinds.items():
        if getattr(batch, field).dtype.kind not in kind:
            fail(field, f"unexpected dtype {getattr(batch, field).dtype}")
    target = batch.goal_target
    if ((target < -1) | (target >= G)).any():
        fail("goal_target", f"indices must lie in [-1, {G}), got {target.min()}..{target.max()}")
    has = target >= 0
    if has.any() and not batch.goal_mask[np.nonzero(has)[0], target[has]].all():
        fail("goal_target", "points at a padded (masked) goal candidate")
    if ((batch.relation_label < -1) | (batch.relation_label > 2)).any():
        fail("relation_label", "values must be -1 (unknown) or a RelationLabel (0, 1, 2)")


def to_tensors(batch: FeatureBatch, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """numpy `FeatureBatch` -> dict of tensors on `device` (float32, bool, int64), same field names."""
    out: dict[str, torch.Tensor] = {}
    for field in _FLOAT:
        out[field] = torch.from_numpy(np.ascontiguousarray(getattr(batch, field), dtype=np.float32)).to(device)
    for field in _BOOL:
        out[field] = torch.from_numpy(np.ascontiguousarray(getattr(batch, field), dtype=bool)).to(device)
    for field in _INT:
        out[field] = torch.from_numpy(np.ascontiguousarray(getattr(batch, field), dtype=np.int64)).to(device)
    return out


def _used_length(used: np.ndarray) -> int:
    """(N,) bool -> 1 + the index of the last True (at least 1, so no dimension becomes empty)."""
    index = np.flatnonzero(used)
    return int(index[-1]) + 1 if len(index) else 1


def trim_padding(t: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Inference only: drop the trailing polylines, vectors and goal candidates that are padding in EVERY
    sample of the batch (a batch-1 closed-loop call pads ~40 real polylines to P = 64 and ~1200 real
    goal candidates to G = 1600).

    Padding never changes an output (test_padding_never_changes_the_output), so the outputs are the same
    up to float rounding: padded polylines are never attended to and come out as zeros, padded vectors
    never win a max-pool, padded goals are never picked. Only trailing entries go, so goal indices are
    unchanged and a trimmed batch selects the same candidates. Fields the trimmed dimensions do not
    touch are passed through.
    """
    vector_mask = t["vector_mask"].cpu().numpy()  # (B, P, V); the masks are small, numpy is cheapest
    real_polyline = t["polyline_mask"].cpu().numpy() & vector_mask.any(axis=-1)  # (B, P)
    real_polyline[:, 0] = True  # polyline 0 (the target) is always attendable (vectornet.attendable)
    P = _used_length(real_polyline.any(axis=0))
    V = _used_length(vector_mask[:, :P].any(axis=(0, 1)))
    G = _used_length(t["goal_mask"].cpu().numpy().any(axis=0))
    out = dict(t)
    out["vectors"] = t["vectors"][:, :P, :V]  # (B, P', V', C)
    out["vector_mask"] = t["vector_mask"][:, :P, :V]  # (B, P', V')
    out["polyline_mask"] = t["polyline_mask"][:, :P]  # (B, P')
    out["goals_m"] = t["goals_m"][:, :G]  # (B, G', 2)
    out["goal_mask"] = t["goal_mask"][:, :G]  # (B, G')
    return out


class _Predictor(nn.Module):
    config: ModelConfig

    def _tensors(self, batch: Batch) -> dict[str, torch.Tensor]:
        if isinstance(batch, FeatureBatch):
            check_batch(batch, self.config)
            return to_tensors(batch, next(self.parameters()).device)
        return batch


def standardise_pair_features(features: torch.Tensor) -> torch.Tensor:
    """(..., F) pair features in metres, seconds, m/s, ... -> O(1) inputs: sign(x) log(1 + |x|).

    A fixed map, no statistics to fit or store: the features span 0..1 (cosines, shares), a few m/s and
    seconds, and distances up to `pair_geometry.FAR_M` = 200 m (-> 5.3); the log keeps the small values
    that decide a relation (who is 1 s from the conflict point) apart and squashes the far ones."""
    return torch.sign(features) * torch.log1p(features.abs())


# the relation model's auxiliary target (`ModelConfig.relation_future_weight`): both agents' positions every second
FUTURE_TARGET_STEPS = tuple(range(9, 80, 10))  # K = 8 future steps: 1 s .. 8 s at 10 Hz
FUTURE_TARGET_SCALE_M = 10.0  # positions are regressed in units of this
FUTURE_TARGET_BETA = 0.1  # smooth-L1 turns from quadratic to linear at 0.1 units = 1 m


class RelationPredictor(_Predictor):
    """Relation of the sample's ordered pair: logits over `RelationLabel` (FIRST, SECOND influences, NONE).

    With `config.relation_future_weight` > 0 the head's hidden layer also regresses where both agents are at
    1, 2, ..., 8 s (the ingredients of the label: who gets where, when), an auxiliary training loss only;
    `forward` and `predict` return the relation logits either way."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ContextEncoder(config)
        # The head sees the first agent's fused context and the second agent's polyline embedding
        # (polyline 1 by the feature builder's convention), so it can compare the two directly; with
        # `relation_pair_features` also the embedded pair geometry (only then does the module exist, so
        # older checkpoints load unchanged).
        inputs = 2
        if config.relation_pair_features:
            self.pair_embedding = nn.Sequential(nn.Linear(NUM_PAIR_FEATURES, config.hidden), nn.ReLU(),
                                                nn.Linear(config.hidden, config.hidden))
            inputs = 3
        self.head = nn.Sequential(nn.Linear(inputs * config.hidden, config.relation_hidden),
                                  nn.LayerNorm(config.relation_hidden), nn.ReLU(),
                                  nn.Linear(config.relation_hidden, 3))
        if config.relation_future_weight > 0:  # only then does the module exist, so older checkpoints load
            self.future_head = nn.Linear(config.relation_hidden, 2 * len(FUTURE_TARGET_STEPS) * 2)

    def _hidden(self, t: dict[str, torch.Tensor]) -> torch.Tensor:
        context, polylines, _ = self.encoder(t)  # (B, H), (B, P, H)
        other = polylines[:, 1] if polylines.shape[1] > 1 else torch.zeros_like(context)  # (B, H)
        parts = [context, other]
        if self.config.relation_pair_features:
            parts.append(self.pair_embedding(standardise_pair_features(t["pair_features"])))  # (B, H)
        return self.head[:-1](torch.cat(parts, dim=-1))  # (B, relation_hidden)

    def forward(self, batch: Batch) -> torch.Tensor:
        return self.head[-1](self._hidden(self._tensors(batch)))  # (B, 3)

    def loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        t = self._tensors(batch)
        hidden = self._hidden(t)  # (B, relation_hidden)
        logits = self.head[-1](hidden)  # (B, 3)
        label = t["relation_label"]
        known = label >= 0
        loss = F.cross_entropy(logits, label, ignore_index=-1) if bool(known.any()) else logits.sum() * 0.0
        accuracy = ((logits.argmax(dim=1) == label) & known).sum() / known.sum().clamp(min=1)
        stats = {"relation_accuracy": float(accuracy)}
        if self.config.relation_future_weight > 0:
            future = self._future_loss(hidden, t)
            stats["future_loss"] = float(future.detach())
            loss = loss + self.config.relation_future_weight * future
        stats["loss"] = float(loss.detach())
        return loss, stats

    def _future_loss(self, hidden: torch.Tensor, t: dict[str, torch.Tensor]) -> torch.Tensor:
        """Masked smooth-L1 of both agents' positions at `FUTURE_TARGET_STEPS`, in `FUTURE_TARGET_SCALE_M` units."""
        steps = list(FUTURE_TARGET_STEPS)
        K = len(steps)
        predicted = self.future_head(hidden).view(-1, 2, K, 2)  # (B, 2, K, 2): agent, other
        target = torch.stack([t["future_m"][:, steps], t["other_future_m"][:, steps]], 1)  # (B, 2, K, 2)
        valid = torch.stack([t["future_valid"][:, steps], t["other_future_valid"][:, steps]], 1)  # (B, 2, K)
        error = F.smooth_l1_loss(predicted, target / FUTURE_TARGET_SCALE_M, beta=FUTURE_TARGET_BETA,
                                 reduction="none").sum(-1)  # (B, 2, K)
        return (error * valid).sum() / valid.sum().clamp(min=1)

    @torch.inference_mode()
    def predict(self, batch: Batch) -> torch.Tensor:
        """-> log-probs (B, 3) over `RelationLabel`."""
        return self(trim_padding(self._tensors(batch))).log_softmax(dim=1)


class TrajectoryPredictor(_Predictor):
    """N goal-conditioned trajectories with scores for the target agent (marginal or conditional)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ContextEncoder(config)
        self.head = DenseTNTHead(config)

    def goal_log_probs(self, batch: Batch) -> torch.Tensor:
        """-> (B, G) log-probs over the goal candidates, -inf on padded ones."""
        t = self._tensors(batch)
        context, polylines, mask = self.encoder(t)
        return self.head.goal_log_probs(context, polylines, mask, t["goals_m"], t["goal_mask"])

    def loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        t = self._tensors(batch)
        context, polylines, mask = self.encoder(t)
        loss, metrics = self.head.loss(context, polylines, mask, t)
        return loss, {"loss": float(loss.detach()), **metrics}

    @torch.inference_mode()
    def predict(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """-> trajectories (B, N, T_f, 2) in the target's frame (metres), log-probs (B, N) over the N samples."""
        t = trim_padding(self._tensors(batch))
        context, polylines, mask = self.encoder(t)
        return self.head.predict(context, polylines, mask, t)
