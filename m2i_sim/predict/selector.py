"""The M2I sample selector: keep the K joint samples of highest joint likelihood out of N x M.

M2I factors P(Y_I, Y_R | X) = P(Y_I | X) P(Y_R | X, Y_I): for each of the N influencer samples the
conditional model gives M reactor samples, so there are N * M candidate joint samples with
log p = log p(I_i) + log p(R_j | I_i). The selector keeps the K best (paper: N = M = K = 6) and
renormalises their log-probabilities over the K kept. The product-of-marginals baseline is the same
selection with log p(R_j | I_i) = log p(R_j) for every i.

Ties are broken in row-major order (lower influencer index first, then lower reactor index), so the
selection is deterministic.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.arrays import check_array
from m2i_sim.errors import SpecError
from m2i_sim.predict.types import logsumexp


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
