"""Overlap rate: the sample the op tests, its boxes' headings along the predicted track, and the
steps at which some agent's box overlaps a ground-truth box."""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.scenario.geometry import Boxes, boxes_overlap


def best_sample_index(scores: np.ndarray, max_predictions: int) -> int:
    """The sample the overlap rate tests: the first maximum of the normalised confidences.

    The op divides each (float32) score by their float32 sum over all samples (all equal when the
    sum is 0) and takes the first maximum among the first `max_predictions`. With positive scores
    that is the most likely sample; with a negative sum (log-probabilities) it is the least likely.
    """
    confidences = np.asarray(scores, np.float32)  # (K,)
    total = np.float32(0.0)
    for value in confidences:  # a sequential float32 sum, as the op adds them
        total = np.float32(total + value)
    if total == 0:
        return 0
    return int(np.argmax((confidences / total)[:max_predictions]))


def overlap_headings_rad(xy_m: np.ndarray) -> np.ndarray:
    """The op's box headings along a predicted track: (M, T, 2) -> (M, T).

    Step 0: the direction to step 1; the last step: the direction from the one before; between:
    the circular mean of the directions into and out of the point, atan2(sin a + sin b, cos a + cos b).
    A zero-length step points along +x. A track of one step has heading 0.
    """
    xy = np.asarray(xy_m, float)
    num_agents, num_steps = xy.shape[:2]
    if num_steps < 2:
        return np.zeros((num_agents, num_steps))
    step = np.diff(xy, axis=1)  # (M, T - 1, 2): step t goes from point t to point t + 1
    direction = np.arctan2(step[..., 1], step[..., 0])  # (M, T - 1)
    into, out = direction[:, :-1], direction[:, 1:]  # (M, T - 2) each, for the points 1..T-2
    middle = np.arctan2(np.sin(out) + np.sin(into), np.cos(out) + np.cos(into))
    return np.concatenate([direction[:, :1], middle, direction[:, -1:]], axis=1)  # (M, T)


def signed_boxes_overlap(a: Boxes, b: Boxes) -> np.ndarray:
    """`boxes_overlap` reading sizes as the op's box polygons do (boxes broadcasting as `boxes_overlap`'s).

    A box whose length * width is not positive (one side negative, or zero) has no area and never
    overlaps; one with both sides negative is the |length| x |width| box (tf.Example pads sizes with -1).
    """
    length_a, width_a = np.asarray(a.length_m, float), np.asarray(a.width_m, float)
    length_b, width_b = np.asarray(b.length_m, float), np.asarray(b.width_m, float)
    has_area = (length_a * width_a > 0) & (length_b * width_b > 0)
    return boxes_overlap(Boxes(a.center_m, a.heading_rad, np.abs(length_a), np.abs(width_a)),
                         Boxes(b.center_m, b.heading_rad, np.abs(length_b), np.abs(width_b))) & has_area


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruthBoxes:
    """Boxes an overlap is tested against, at the predicted steps: Q objects, TP steps.

    xy_m (Q, TP, 2), heading_rad (Q, TP), length_m (Q, TP), width_m (Q, TP); present (Q, TP) bool:
    valid at the current step and at that step; agent_row (Q,) int: the scene agent a box belongs
    to (-1 for other objects), so an agent is never tested against itself.
    """

    xy_m: np.ndarray
    heading_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    present: np.ndarray
    agent_row: np.ndarray


def overlap_steps(pred_xy_m: np.ndarray, length_m: np.ndarray, width_m: np.ndarray, tested: np.ndarray,
                  targets: GroundTruthBoxes) -> np.ndarray:
    """At which predicted steps some agent's box of one sample overlaps a target box: (TP,) bool.

    Args: pred_xy_m (M, TP, 2): the sample; length_m, width_m (M, TP): the agents' sizes at each
    step; tested (M, TP) bool: the steps at which each agent's box is tested; targets: see
    `GroundTruthBoxes`. Headings come from `overlap_headings_rad`.
    """
    xy = np.asarray(pred_xy_m, float)  # (M, TP, 2)
    heading = overlap_headings_rad(xy)  # (M, TP)
    present = np.where(targets.present[..., None], targets.xy_m, 0.0)  # (Q, TP, 2), no NaN padding
    hit = signed_boxes_overlap(
        Boxes(xy[:, None], heading[:, None], length_m[:, None], width_m[:, None]),
        Boxes(present[None], np.where(targets.present, targets.heading_rad, 0.0)[None],
              targets.length_m[None], targets.width_m[None]))  # (M, Q, TP)
    not_self = targets.agent_row[None, :] != np.arange(xy.shape[0])[:, None]  # (M, Q)
    hit &= targets.present[None] & not_self[..., None] & np.asarray(tested, bool)[:, None]
    return hit.any(axis=(0, 1))  # (TP,)
