"""One scene's predictions and ground truth as the metrics read them (`MotionScene`), validated on
construction: shapes whose named sizes agree across fields, dtypes, finite values where valid,
positive box sizes; `marginal_scene` builds the single-agent case."""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.arrays import check_array, check_finite
from m2i_sim.errors import ScenarioError


def _sizes(name: str, value: object, rows: str, dims: dict[str, int], valid: np.ndarray) -> np.ndarray:
    """A box size per object (rows,) or per object and step (rows, T): finite, positive where valid."""
    ndim = np.ndim(value)
    arr = check_array(name, value, (rows,) if ndim == 1 else (rows, "T"), kinds="fiu", dtype=float, dims=dims,
                      error=ScenarioError)
    bad = arr <= 0 if arr.ndim == 1 else (arr <= 0) & valid
    if bad.any():
        raise ScenarioError(f"{name}: box sizes must be positive (at valid steps, if given per step), got "
                            f"{arr[tuple(np.argwhere(bad)[0])]} at index {tuple(np.argwhere(bad)[0].tolist())}")
    return arr


_OTHERS = ("others_xy_m", "others_heading_rad", "others_length_m", "others_width_m", "others_valid",
           "others_current_valid")


@dataclasses.dataclass(frozen=True, eq=False)
class MotionScene:
    """One scene's predictions and ground truth, validated on construction.

    Fields (K samples, M agents, TP predicted steps, T ground-truth steps, O other objects;
    array-likes are converted):
        pred_xy_m (K, M, TP, 2): predicted positions; joint sample k is pred_xy_m[k].
        scores (K,): sample confidences, higher is more likely. Feed probabilities (or any positive
            score): the overlap rate normalises them by their sum (see the module docstring).
        gt_xy_m (M, T, 2), gt_heading_rad (M, T), gt_speed_mps (M, T): ground-truth future, at the
            track rate (T = TP * dt_s / track_dt_s) or at the prediction rate (T = TP); any value
            (NaN included) is allowed where gt_valid is False.
        gt_valid (M, T) bool.
        current_xy_m (M, 2), current_heading_rad (M,), current_speed_mps (M,): the state at the
            current step (the speed scales the miss thresholds; the state starts the trajectory type).
        length_m, width_m: (M,) the agents' box sizes, or (M, T) per ground-truth step (any finite
            value at invalid steps: padding there is read as the op reads it, see the module docstring).
        current_valid (M,) bool, optional (default all True): an agent invalid at the current step
            has no trajectory type and is no overlap target.
        others_*: the ground-truth boxes of every other object: others_xy_m (O, T, 2),
            others_heading_rad (O, T), others_length_m and others_width_m (O,) or (O, T),
            others_valid (O, T), and others_current_valid (O,) bool: only objects valid at the
            current step are overlap targets. Give all six or none.
    """

    pred_xy_m: np.ndarray
    scores: np.ndarray
    gt_xy_m: np.ndarray
    gt_heading_rad: np.ndarray
    gt_speed_mps: np.ndarray
    gt_valid: np.ndarray
    current_xy_m: np.ndarray
    current_heading_rad: np.ndarray
    current_speed_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    others_xy_m: np.ndarray | None = None
    others_heading_rad: np.ndarray | None = None
    others_length_m: np.ndarray | None = None
    others_width_m: np.ndarray | None = None
    others_valid: np.ndarray | None = None
    others_current_valid: np.ndarray | None = None
    current_valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        given = [getattr(self, name) is not None for name in _OTHERS]
        if any(given) and not all(given):
            missing = [name for name, g in zip(_OTHERS, given) if not g]
            raise ScenarioError(f"{', '.join(missing)}: give all others_* arrays or none")
        dims: dict[str, int] = {}
        # (name, shape, dtype kinds): numbers are converted to float, masks must be bool; finiteness below
        spec: tuple[tuple[str, tuple[int | str, ...], str], ...] = (
            ("pred_xy_m", ("K", "M", "TP", 2), "fiu"), ("scores", ("K",), "fiu"), ("gt_xy_m", ("M", "T", 2), "fiu"),
            ("gt_heading_rad", ("M", "T"), "fiu"), ("gt_speed_mps", ("M", "T"), "fiu"),
            ("gt_valid", ("M", "T"), "b"), ("current_xy_m", ("M", 2), "fiu"), ("current_heading_rad", ("M",), "fiu"),
            ("current_speed_mps", ("M",), "fiu"))
        for name, shape, kinds in spec:
            object.__setattr__(self, name, check_array(name, getattr(self, name), shape, kinds=kinds, dims=dims,
                                                       dtype=None if kinds == "b" else float, finite=False,
                                                       error=ScenarioError))
        for name in ("K", "M", "TP", "T"):
            if dims[name] < 1:
                raise ScenarioError(f"pred_xy_m/gt_xy_m: expected at least one entry on axis {name}, "
                                    f"got shapes {self.pred_xy_m.shape}, {self.gt_xy_m.shape}")
        current_valid = np.ones(dims["M"], bool) if self.current_valid is None else self.current_valid
        object.__setattr__(self, "current_valid", check_array("current_valid", current_valid, ("M",), kinds="b",
                                                              dims=dims, error=ScenarioError))
        for name in ("length_m", "width_m"):
            object.__setattr__(self, name, _sizes(name, getattr(self, name), "M", dims, self.gt_valid))
        if not all(given):
            t = dims["T"]
            for name, empty in (("others_xy_m", np.zeros((0, t, 2))), ("others_heading_rad", np.zeros((0, t))),
                                ("others_length_m", np.zeros(0)), ("others_width_m", np.zeros(0)),
                                ("others_valid", np.zeros((0, t), bool)), ("others_current_valid", np.zeros(0, bool))):
                object.__setattr__(self, name, empty)
        else:
            for name, shape, kinds in (("others_xy_m", ("O", "T", 2), "fiu"), ("others_heading_rad", ("O", "T"), "fiu"),
                                       ("others_valid", ("O", "T"), "b"), ("others_current_valid", ("O",), "b")):
                object.__setattr__(self, name, check_array(name, getattr(self, name), shape, kinds=kinds, dims=dims,
                                                           dtype=None if kinds == "b" else float, finite=False,
                                                           error=ScenarioError))
            for name in ("others_length_m", "others_width_m"):
                object.__setattr__(self, name, _sizes(name, getattr(self, name), "O", dims, self.others_valid))
        for name in ("pred_xy_m", "scores", "current_xy_m", "current_heading_rad", "current_speed_mps"):
            check_finite(name, getattr(self, name), error=ScenarioError)
        for name in ("gt_xy_m", "gt_heading_rad", "gt_speed_mps"):
            check_finite(name, getattr(self, name), error=ScenarioError, where=self.gt_valid)
        for name in ("others_xy_m", "others_heading_rad"):
            check_finite(name, getattr(self, name), error=ScenarioError, where=self.others_valid)

    @property
    def num_samples(self) -> int:
        return self.pred_xy_m.shape[0]

    @property
    def num_agents(self) -> int:
        return self.pred_xy_m.shape[1]

    @property
    def num_steps(self) -> int:
        """Predicted steps (TP)."""
        return self.pred_xy_m.shape[2]

    @property
    def num_gt_steps(self) -> int:
        """Ground-truth future steps (T)."""
        return self.gt_xy_m.shape[1]


def marginal_scene(pred_xy_m: np.ndarray, scores: np.ndarray, gt_xy_m: np.ndarray, gt_heading_rad: np.ndarray,
                   gt_speed_mps: np.ndarray, gt_valid: np.ndarray, current_xy_m: np.ndarray,
                   current_heading_rad: float, current_speed_mps: float, length_m: float | np.ndarray,
                   width_m: float | np.ndarray, others_xy_m: np.ndarray | None = None,
                   others_heading_rad: np.ndarray | None = None, others_length_m: np.ndarray | None = None,
                   others_width_m: np.ndarray | None = None, others_valid: np.ndarray | None = None,
                   others_current_valid: np.ndarray | None = None, current_valid: bool = True) -> MotionScene:
    """A single-agent scene as a joint scene with M = 1.

    Shapes: pred_xy_m (K, TP, 2); scores (K,); gt_xy_m (T, 2); gt_heading_rad, gt_speed_mps,
    gt_valid (T,); current_xy_m (2,); scalars for the current heading and speed; length_m and
    width_m scalars or (T,) per step; others_* as in `MotionScene`; current_valid a bool.
    """
    pred = np.asarray(pred_xy_m)
    if pred.ndim != 3:
        raise ScenarioError(f"pred_xy_m: expected shape (K, TP, 2) for a marginal scene, got {pred.shape}")
    return MotionScene(
        pred_xy_m=pred[:, None], scores=scores, gt_xy_m=np.asarray(gt_xy_m)[None],
        gt_heading_rad=np.asarray(gt_heading_rad)[None], gt_speed_mps=np.asarray(gt_speed_mps)[None],
        gt_valid=np.asarray(gt_valid)[None], current_xy_m=np.asarray(current_xy_m)[None],
        current_heading_rad=np.atleast_1d(current_heading_rad), current_speed_mps=np.atleast_1d(current_speed_mps),
        length_m=np.asarray(length_m)[None], width_m=np.asarray(width_m)[None], others_xy_m=others_xy_m,
        others_heading_rad=others_heading_rad, others_length_m=others_length_m, others_width_m=others_width_m,
        others_valid=others_valid, others_current_valid=others_current_valid,
        current_valid=np.atleast_1d(np.asarray(current_valid, bool)))
