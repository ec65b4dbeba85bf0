"""Average precision and mAP over scenes: one true positive per scene (its highest-scored hit),
samples pooled per trajectory-type bucket and ranked by score, false positives first on ties."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.trajectory_type import MAP_BUCKETS, TrajectoryType, map_bucket


def greedy_true_positives(scores: np.ndarray, hits: np.ndarray) -> np.ndarray:
    """One scene's true positives: only its highest-scored hit (stable on ties). (K,), (K,) -> (K,) bool.

    Scores are compared as float32. (Which of two tied hits is the true positive does not change
    AP: the pooled ranking puts false positives first on equal scores.)
    """
    scores, hits = np.asarray(scores, np.float32), np.asarray(hits, bool)
    true_positive = np.zeros(hits.shape, bool)
    order = np.argsort(-scores, kind="stable")
    first = np.flatnonzero(hits[order])
    if first.size:
        true_positive[order[first[0]]] = True
    return true_positive


def average_precision(scores: np.ndarray, true_positive: np.ndarray, num_positives: int) -> float:
    """VOC-interpolated AP: the area under the precision envelope of the score-ranked list.

    Args: scores (N,), true_positive (N,) bool (at most `num_positives` True), num_positives: the
    number of ground-truth positives (scenes). Ranked by float32 score, false positives first on
    equal scores. Returns NaN when `num_positives` is 0.
    """
    if num_positives <= 0:
        return float("nan")
    scores, true_positive = np.asarray(scores, np.float32), np.asarray(true_positive, bool)
    if true_positive.sum() > num_positives:
        raise ScenarioError(f"true_positive: {int(true_positive.sum())} true positives for {num_positives} positives")
    ranked = true_positive[np.lexsort((true_positive, -scores))]  # (N,): by score, then False before True
    cum_tp = np.cumsum(ranked)
    precision = cum_tp / np.arange(1, ranked.size + 1)
    recall = cum_tp / num_positives
    envelope = np.maximum.accumulate(precision[::-1])[::-1]  # best precision at this recall or beyond
    recall_gain = np.diff(recall, prepend=0.0)
    return float(np.sum(recall_gain * envelope))


def mean_average_precision(buckets: Sequence[TrajectoryType], scores: Sequence[np.ndarray],
                           hits: Sequence[np.ndarray]) -> tuple[float, dict[TrajectoryType, float]]:
    """mAP over scenes: per-bucket AP with greedy first-true-positive per scene, mean over non-empty buckets.

    Args: one entry per scene: its mAP bucket, scores (K,) and hits (K,) (K may differ per scene).
    Returns (mAP, {bucket: AP} for the non-empty buckets); mAP is NaN when there is no scene.
    """
    if not len(buckets) == len(scores) == len(hits):
        raise ScenarioError(f"buckets/scores/hits: expected one entry per scene, got {len(buckets)}, "
                            f"{len(scores)}, {len(hits)}")
    per_bucket: dict[TrajectoryType, float] = {}
    for bucket in MAP_BUCKETS:
        members = [i for i, b in enumerate(buckets) if map_bucket(b) is bucket]
        if not members:
            continue
        pooled_scores = np.concatenate([np.asarray(scores[i], float) for i in members])
        pooled_tp = np.concatenate([greedy_true_positives(scores[i], hits[i]) for i in members])
        per_bucket[bucket] = average_precision(pooled_scores, pooled_tp, len(members))
    mean = float(np.mean(list(per_bucket.values()))) if per_bucket else float("nan")
    return mean, per_bucket
