"""The M2I sample selector: keep the K joint samples of highest joint likelihood out of N x M.

M2I factors P(Y_I, Y_R | X) = P(Y_I | X) P(Y_R | X, Y_I): for each of the N influencer samples the
conditional model gives M reactor samples, so there are N * M candidate joint samples with
log p = log p(I_i) + log p(R_j | I_i). The selector keeps the K best (paper: N = M = K = 6) and
renormalises their log-probabilities over the K kept. The product-of-marginals baseline is the same
selection with log p(R_j | I_i) = log p(R_j) for every i.

Ties are broken in row-major order (lower influencer index first, then lower reactor index), so the
selection is deterministic.

`JointSelector` names the product's two additions to the paper's selector (README, Measured): the relation
MIXTURE (the K best joint samples under all three relations, each weighted by its predicted probability,
instead of the argmax relation's alone) and dropping joint samples whose two boxes overlap (`colliding`:
a joint future in which the pair collides is one the data almost never holds); they go after every clear
sample, so K samples are always returned.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from m2i_sim.arrays import check_array
from m2i_sim.errors import SpecError
from m2i_sim.predict.types import logsumexp
from m2i_sim.scenario.geometry import Boxes, boxes_overlap

MOVING_STEP_M = 0.05
"""A predicted step shorter than this, metres, keeps the box's previous heading (a standing car's
direction of motion is noise)."""


class RelationUse(enum.Enum):
    """Which relations' joint samples the selector ranks."""

    ARGMAX = enum.auto()  # the paper: the most likely relation's samples only
    MIXTURE = enum.auto()  # all three relations' samples, each scored with log P(relation) added


@dataclasses.dataclass(frozen=True)
class JointSelector:
    """How M2I turns relation, marginal and conditional samples into K joint samples.

    relation_use: `RelationUse.MIXTURE` (default) or the paper's `ARGMAX`.
    drop_colliding: joint samples whose two boxes overlap at some step go after every clear one.
    """

    relation_use: RelationUse = RelationUse.MIXTURE
    drop_colliding: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.relation_use, RelationUse):
            raise SpecError(f"JointSelector.relation_use: expected a RelationUse, got {self.relation_use!r}")
        if not isinstance(self.drop_colliding, bool):
            raise SpecError(f"JointSelector.drop_colliding: expected a bool, got {self.drop_colliding!r}")


PAPER_SELECTOR = JointSelector(RelationUse.ARGMAX, drop_colliding=False)


@dataclasses.dataclass(frozen=True, eq=False)
class PairFootprint:
    """The two agents' boxes for the collision test: length_m (2,), width_m (2,) and heading_rad (2,) now
    (the heading a box keeps until its predicted track moves)."""

    length_m: np.ndarray
    width_m: np.ndarray
    heading_rad: np.ndarray

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "heading_rad"):
            object.__setattr__(self, name, check_array(f"PairFootprint.{name}", getattr(self, name), (2,),
                                                       dtype=np.float64, error=SpecError))


def track_headings_rad(xy_m: np.ndarray, heading_now_rad: float) -> np.ndarray:
    """Box headings along predicted tracks: (C, T, 2) -> (C, T).

    Each step's heading is its direction of motion from the point before (the first step's from the
    second point), held over steps shorter than `MOVING_STEP_M`; before the first moving step, the
    heading now."""
    xy = np.asarray(xy_m, np.float64)
    step = np.diff(xy, axis=1)  # (C, T - 1, 2): from point t to t + 1
    step = np.concatenate([step[:, :1], step], axis=1)  # (C, T, 2): point t's motion (step 0 takes step 1's)
    moving = np.hypot(step[..., 0], step[..., 1]) >= MOVING_STEP_M  # (C, T)
    direction = np.arctan2(step[..., 1], step[..., 0])  # (C, T)
    last = np.maximum.accumulate(np.where(moving, np.arange(xy.shape[1]), -1), axis=1)  # (C, T) last moving step
    held = np.take_along_axis(direction, np.maximum(last, 0), axis=1)
    return np.where(last >= 0, held, float(heading_now_rad))


def colliding(first_xy_m: np.ndarray, second_xy_m: np.ndarray, footprint: PairFootprint) -> np.ndarray:
    """Whether the two agents' boxes overlap at some common step of each joint sample: (C, T, 2) x 2 -> (C,) bool."""
    first = Boxes(np.asarray(first_xy_m, np.float64), track_headings_rad(first_xy_m, footprint.heading_rad[0]),
                  footprint.length_m[0], footprint.width_m[0])
    second = Boxes(np.asarray(second_xy_m, np.float64), track_headings_rad(second_xy_m, footprint.heading_rad[1]),
                   footprint.length_m[1], footprint.width_m[1])
    return boxes_overlap(first, second).any(axis=1)


def keep_best(scores: np.ndarray, k: int, demoted: np.ndarray | None = None) -> np.ndarray:
    """Indices of the K best candidates by score (descending, ties by index), every `demoted` one after
    every other of nonzero probability (those of probability 0 come last): (C,) float, (C,) bool ->
    (min(k, C),) int."""
    score = np.asarray(scores, np.float64)
    order = np.argsort(-score, kind="stable")
    if demoted is not None:
        rank = np.where(np.isneginf(score), 2, np.asarray(demoted, bool).astype(np.int64))  # (C,)
        order = order[np.argsort(rank[order], kind="stable")]
    return order[:k]


@dataclasses.dataclass(frozen=True, eq=False)
class JointSelection:
    """The kept joint samples, most likely first.

    Attributes:
      first:     (K,) int, index of the influencer (first agent) sample of each joint sample.
      second:    (K,) int, index of the reactor (second agent) sample, within the row of `first`.
      log_probs: (K,) float64, joint log-probabilities renormalised over the K kept (descending).
      joint_log_probs: (K,) float64, the unnormalised log p(I) + log p(R | I) of the kept samples.
    """

    first: np.ndarray
    second: np.ndarray
    log_probs: np.ndarray
    joint_log_probs: np.ndarray

    @property
    def num_samples(self) -> int:
        return int(self.first.shape[0])


def _vector(name: str, value: object) -> np.ndarray:
    """(n,) numeric log-probabilities, n >= 1, as float64 (not checked for finiteness: -inf is a value)."""
    arr = check_array(name, value, (None,), kinds="fiu", dtype=np.float64, finite=False, error=SpecError)  # (n,)
    if arr.shape[0] < 1:
        raise SpecError(f"{name}: expected at least one sample, got shape {arr.shape}")
    return arr


def select_joint(influencer_log_probs: np.ndarray, reactor_log_probs: np.ndarray, k: int = 6) -> JointSelection:
    """Top-K joint samples by log p(I_i) + log p(R_j | I_i).

    Args:
      influencer_log_probs: (N,) log p(I_i).
      reactor_log_probs: (N, M) log p(R_j | I_i): row i holds the reactor samples given influencer sample i.
      k: joint samples to keep; min(k, N * M) are returned.
    Raises:
      SpecError: on bad shapes, NaN or +inf, k < 1, or when every candidate has probability 0.
    """
    first = _vector("influencer_log_probs", influencer_log_probs)  # (N,)
    second = check_array("reactor_log_probs", reactor_log_probs, (first.shape[0], "M"), dtype=np.float64,
                         finite=False, error=SpecError)  # (N, M)
    if second.shape[1] < 1:
        raise SpecError(f"reactor_log_probs: expected at least one reactor sample, got shape {second.shape}")
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise SpecError(f"k: expected a positive int, got {k!r}")
    joint = first[:, None] + second  # (N, M)
    if np.isnan(joint).any() or (joint == np.inf).any():
        raise SpecError("influencer_log_probs/reactor_log_probs: log-probabilities must be finite or -inf")
    flat = joint.ravel()  # (N * M,) row-major: influencer sample i, reactor sample j -> i * M + j
    order = np.argsort(-flat, kind="stable")[: min(int(k), flat.size)]  # (K,)
    kept = flat[order]  # (K,)
    total = float(logsumexp(kept))
    if not np.isfinite(total):
        raise SpecError("influencer_log_probs/reactor_log_probs: every joint sample has probability 0")
    rows, cols = np.divmod(order, second.shape[1])
    return JointSelection(first=rows.astype(np.int64), second=cols.astype(np.int64), log_probs=kept - total,
                          joint_log_probs=kept)


def select_product(first_log_probs: np.ndarray, second_log_probs: np.ndarray, k: int = 6) -> JointSelection:
    """Top-K joint samples of two independent marginals, by log p(a_i) + log p(b_j): (N,), (M,) -> K."""
    a = _vector("first_log_probs", first_log_probs)
    b = _vector("second_log_probs", second_log_probs)
    return select_joint(a, np.broadcast_to(b, (a.shape[0], b.shape[0])), k)
