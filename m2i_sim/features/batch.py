"""The contract between feature building and the models: one padded batch of agent-centric samples.

Shapes: B samples, P polylines, V vectors per polyline, C vector channels, G goal candidates,
T_f future steps (80), R raster channels, H x W raster pixels. Every array is numpy; the models
layer converts to torch. All coordinates are metres in the target agent's frame at the current
step (origin at its centre, +x along its heading).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.features.pair_geometry import FEATURE_NAMES

NUM_PAIR_FEATURES = len(FEATURE_NAMES)  # F of `FeatureBatch.pair_features`


@dataclasses.dataclass(frozen=True, eq=False)
class FeatureBatch:
    """A padded batch.

    Attributes:
      vectors:        (B, P, V, C) float32, polyline vectors (see features.vectors for the channels).
      vector_mask:    (B, P, V) bool, True where a vector is real (invalid history steps are masked, not zero).
      polyline_mask:  (B, P) bool, True where a polyline has at least one real vector.
      raster:         (B, R, H, W) float32 raster channels (0..1).
      goals_m:        (B, G, 2) float32 dense goal candidates (lane points at most 1 m apart).
      goal_mask:      (B, G) bool.
      speed_mps:      (B,) float32, the target agent's speed now (for the NMS radius).
      future_m:       (B, T_f, 2) float32, ground-truth future of the target agent (zeros if unknown).
      future_valid:   (B, T_f) bool.
      goal_target:    (B,) int64, index of the candidate nearest to the ground-truth final position (-1 if unknown).
      relation_label: (B,) int64, `RelationLabel` of the sample's ordered pair (-1 if unknown).
      influencer_future_m: (B, T_f, 2) float32, the influencer's future in this agent's frame, for the
                      conditional model (zeros and `has_influencer` False otherwise).
      has_influencer: (B,) bool.
      pair_features:  (B, F) float32, `pair_geometry.pair_features` of the sample's ordered pair (agent, other)
                      when the feature config has `relation_pair_features` (zeros otherwise, and for a
                      sample without an other agent). Left out (None) it is filled with zeros.
      other_future_m: (B, T_f, 2) float32, the other agent's ground-truth future in this agent's frame when the
                      feature config has `relation_other_future` (a training target of the relation model's
                      auxiliary head, never an input); zeros otherwise. Left out (None): zeros.
      other_future_valid: (B, T_f) bool, with `other_future_m` (left out: all False).
    """

    vectors: np.ndarray
    vector_mask: np.ndarray
    polyline_mask: np.ndarray
    raster: np.ndarray
    goals_m: np.ndarray
    goal_mask: np.ndarray
    speed_mps: np.ndarray
    future_m: np.ndarray
    future_valid: np.ndarray
    goal_target: np.ndarray
    relation_label: np.ndarray
    influencer_future_m: np.ndarray
    has_influencer: np.ndarray
    pair_features: np.ndarray | None = None
    other_future_m: np.ndarray | None = None
    other_future_valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        # fields a batch may be built without: zeros (and False), so every batch has them
        if self.pair_features is None:
            object.__setattr__(self, "pair_features", np.zeros((self.size, NUM_PAIR_FEATURES), np.float32))
        steps = self.future_m.shape[1]
        if self.other_future_m is None:
            object.__setattr__(self, "other_future_m", np.zeros((self.size, steps, 2), np.float32))
        if self.other_future_valid is None:
            object.__setattr__(self, "other_future_valid", np.zeros((self.size, steps), bool))

    @property
    def size(self) -> int:
        return int(self.vectors.shape[0])
