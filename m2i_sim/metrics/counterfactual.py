"""Counterfactual fidelity as pure numpy: a learned reactor against the oracle reactor.

Both rollouts run the same influencer plan; the oracle driver's reactor response is the true
counterfactual (see DESIGN.md, "The oracle driver"). Here the learned rollout is compared with that
reference: how far the reactor's path is from the oracle's (ADE / FDE over the steps valid in
both), whether the same agent passes the conflict area first, and how much the post-encroachment
time differs. The PETs come from `compliance.post_encroachment` with the same agent order in both
rollouts (a = influencer, b = reactor), so `first` means the same thing in both.

Conventions: nan means "not defined" (no common valid step, a PET that is not a finite number);
`as_dict()` writes nan / inf as None.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from m2i_sim.arrays import check_array, check_finite
from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance import PetResult, dataclass_json

_FIRST_VALUES = (-1, 0, 1)


@dataclasses.dataclass(frozen=True)
class TrajectoryDistance:
    """Displacement between a trajectory and its reference over their common valid steps.

    ade_m: mean distance; fde_m: distance at the last common valid step; num_steps: how many steps
    were compared (0: both distances nan).
    """

    ade_m: float
    fde_m: float
    num_steps: int

    def as_dict(self) -> dict[str, object]:
        """JSON-ready fields (nan -> None)."""
        return dataclass_json(self)


def _check_mask(name: str, value: np.ndarray | None, dims: dict[str, int]) -> np.ndarray:
    """(T,) bool `value` (T bound in `dims`), or every step valid when None."""
    if value is None:
        return np.ones(dims["T"], bool)
    return check_array(name, value, ("T",), kinds="b", dims=dims, error=ScenarioError)


def trajectory_distance(xy_m: np.ndarray, reference_xy_m: np.ndarray, valid: np.ndarray | None = None,
                        reference_valid: np.ndarray | None = None) -> TrajectoryDistance:
    """ADE and FDE of xy_m (T, 2) against reference_xy_m (T, 2) over the steps valid in both.

    `valid`, `reference_valid`: (T,) bool each, None = every step valid. Entries at steps not
    compared may hold anything; compared entries must be finite.
    """
    dims: dict[str, int] = {}
    xy = check_array("xy_m", xy_m, ("T", 2), dtype=float, dims=dims, finite=False, error=ScenarioError)  # (T, 2)
    ref = check_array("reference_xy_m", reference_xy_m, ("T", 2), dtype=float, dims=dims, finite=False,
                      error=ScenarioError)  # (T, 2)
    common = _check_mask("valid", valid, dims) & _check_mask("reference_valid", reference_valid, dims)  # (T,)
    for name, arr in (("xy_m", xy), ("reference_xy_m", ref)):
        check_finite(name, arr, where=common, error=ScenarioError)
    steps = np.flatnonzero(common)
    if len(steps) == 0:
        return TrajectoryDistance(float("nan"), float("nan"), 0)
    error = np.linalg.norm(xy[steps] - ref[steps], axis=1)  # (S,)
    return TrajectoryDistance(float(error.mean()), float(error[-1]), len(steps))


def _check_first(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) not in _FIRST_VALUES:
        raise ScenarioError(f"{name}: expected -1 (no conflict), 0 or 1, got {value!r}")
    return int(value)


def order_agreement(first: int, reference_first: int) -> bool:
    """Whether the same agent passed first (0 / 1) in both rollouts, or neither had a conflict (-1)."""
    return _check_first("first", first) == _check_first("reference_first", reference_first)


def pet_difference_s(pet_s: float, reference_pet_s: float) -> float:
    """pet_s - reference_pet_s, or nan when either is not finite.

    nan covers "no conflict" (nan) and "the second agent never arrived" (inf): those are differences
    of kind, not of amount, and `order_agreement` and the PETs themselves report them.
    """
    if math.isfinite(pet_s) and math.isfinite(reference_pet_s):
        return float(pet_s - reference_pet_s)
    return float("nan")


@dataclasses.dataclass(frozen=True)
class CounterfactualComparison:
    """A learned reactor's rollout against the oracle reactor's under the same influencer plan.

    ade_m, fde_m, num_common_steps: `trajectory_distance` of the reactor tracks. first /
    reference_first: who passed the conflict area first (0 = influencer, 1 = reactor, -1 = no
    conflict) in the learned / oracle rollout; order_agrees: they are equal. pet_s / reference_pet_s
    and pet_difference_s = pet_s - reference_pet_s (nan unless both are finite).
    """

    ade_m: float
    fde_m: float
    num_common_steps: int
    first: int
    reference_first: int
    order_agrees: bool
    pet_s: float
    reference_pet_s: float
    pet_difference_s: float

    def as_dict(self) -> dict[str, object]:
        """JSON-ready fields (inf / nan -> None)."""
        return dataclass_json(self)


def counterfactual_comparison(reactor_xy_m: np.ndarray, reactor_valid: np.ndarray,
                              reference_reactor_xy_m: np.ndarray, reference_reactor_valid: np.ndarray,
                              pet: PetResult, reference_pet: PetResult) -> CounterfactualComparison:
    """Compare the learned rollout (reactor track (T, 2), valid (T,), PET) with the oracle's (same shapes).

    Both PETs must use a = influencer, b = reactor.
    """
    for name, value in (("pet", pet), ("reference_pet", reference_pet)):
        if not isinstance(value, PetResult):
            raise ScenarioError(f"{name}: expected a PetResult, got {type(value).__name__}")
    distance = trajectory_distance(reactor_xy_m, reference_reactor_xy_m, reactor_valid, reference_reactor_valid)
    return CounterfactualComparison(
        ade_m=distance.ade_m, fde_m=distance.fde_m, num_common_steps=distance.num_steps,
        first=pet.first, reference_first=reference_pet.first,
        order_agrees=order_agreement(pet.first, reference_pet.first),
        pet_s=pet.pet_s, reference_pet_s=reference_pet.pet_s,
        pet_difference_s=pet_difference_s(pet.pet_s, reference_pet.pet_s))
