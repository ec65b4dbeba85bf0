"""Trajectory-type classification of a ground-truth track, as the WOMD motion metrics bucket mAP.

A track is reduced to its state at the current step and its last valid future state; the
displacement between them is rotated into the current heading frame (x forward, y left), and the
rule in `classify_trajectory` picks one of eight types. mAP then uses seven buckets: RIGHT_U_TURN
is merged into RIGHT_TURN. A joint prediction is bucketed by the highest-priority type among its
agents (`joint_trajectory_type`).

The constants and the rule are those of the official op (waymo-open-dataset 1.6.7,
`metrics/motion_metrics_utils.cc`, `ClassifyTrack`; the classifier as changed in March 2024):
stationary below 2.0 m/s and 3.0 m, straight within pi/6 rad and 2.5 m lateral, U-turn when the
end lies behind the start (dx < 0 m), and a right turn is any non-straight track ending to the
right (dy < 0). Restated here from the definitions, not copied.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence

import numpy as np

from m2i_sim.arrays import check_array, check_finite
from m2i_sim.errors import ScenarioError

MAX_SPEED_FOR_STATIONARY_MPS = 2.0
MAX_DISPLACEMENT_FOR_STATIONARY_M = 3.0
MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT_M = 2.5
MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN_M = 0.0
# The op holds this one as a C++ float and compares the float heading change against it.
MAX_ABS_HEADING_DIFF_FOR_STRAIGHT_RAD = float(np.float32(np.pi / 6.0))


class TrajectoryType(enum.IntEnum):
    """The eight trajectory types, numbered as WOMD's `TrajectoryType` enum."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7


# The mAP buckets: every type except RIGHT_U_TURN, which `map_bucket` merges into RIGHT_TURN.
MAP_BUCKETS: tuple[TrajectoryType, ...] = tuple(t for t in TrajectoryType if t is not TrajectoryType.RIGHT_U_TURN)

# The op's priorities for bucketing a joint prediction (higher wins): rarer, harder motion first.
JOINT_PRIORITY: Mapping[TrajectoryType, int] = {
    TrajectoryType.STATIONARY: 0, TrajectoryType.STRAIGHT: 1, TrajectoryType.STRAIGHT_RIGHT: 2,
    TrajectoryType.STRAIGHT_LEFT: 3, TrajectoryType.RIGHT_TURN: 4, TrajectoryType.LEFT_TURN: 5,
    TrajectoryType.LEFT_U_TURN: 6, TrajectoryType.RIGHT_U_TURN: 7}


def map_bucket(trajectory_type: TrajectoryType) -> TrajectoryType:
    """The mAP bucket of a trajectory type (RIGHT_U_TURN counts as RIGHT_TURN, the rest as themselves)."""
    if trajectory_type is TrajectoryType.RIGHT_U_TURN:
        return TrajectoryType.RIGHT_TURN
    return TrajectoryType(trajectory_type)


def joint_trajectory_type(types: Sequence[TrajectoryType | None]) -> TrajectoryType | None:
    """The type of a joint prediction: its agents' type of highest `JOINT_PRIORITY` (None if none has one).

    The mAP bucket is `map_bucket` of this (the op merges RIGHT_U_TURN after choosing).
    """
    known = [t for t in types if t is not None]
    return max(known, key=JOINT_PRIORITY.__getitem__) if known else None


def wrap_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray:
    """Wrap angles into [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def classify_trajectory(xy_m: np.ndarray, heading_rad: np.ndarray, speed_mps: np.ndarray,
                        valid: np.ndarray) -> TrajectoryType | None:
    """Classify one track from its start (row 0, the current step) to its last valid later row.

    Args:
        xy_m: (T, 2) positions in metres; row 0 is the current state, rows 1.. the future.
        heading_rad: (T,) headings in radians.
        speed_mps: (T,) speeds in m/s (only the start and the end are read).
        valid: (T,) bool; values at invalid rows are never read (they may be NaN).
    Returns:
        None when row 0 is invalid or no later row is valid (the op then gives the track no type).
        Otherwise, with dx, dy the displacement in the start frame, dh the wrapped heading change
        and v the larger of the two speeds:
          stationary      if v < 2.0 m/s and |displacement| < 3.0 m;
          straight        if |dh| < pi/6 and |dy| < 2.5 m, else straight-left (dy >= 0) / straight-right;
          right u-turn / right turn  if dy < 0 (u-turn when dx < 0);
          left u-turn / left turn    otherwise (u-turn when dx < 0).
    Raises:
        ScenarioError: on wrong shapes or non-finite values at the two rows read.
    """
    dims: dict[str, int] = {}
    mask = check_array("valid", valid, ("T",), kinds="b", dims=dims, error=ScenarioError)  # (T,)
    xy = check_array("xy_m", xy_m, ("T", 2), dtype=float, dims=dims, finite=False, error=ScenarioError)  # (T, 2)
    heading = check_array("heading_rad", heading_rad, ("T",), dtype=float, dims=dims, finite=False,
                          error=ScenarioError)  # (T,)
    speed = check_array("speed_mps", speed_mps, ("T",), dtype=float, dims=dims, finite=False,
                        error=ScenarioError)  # (T,)
    num_steps = mask.shape[0]
    later = np.flatnonzero(mask[1:])
    if num_steps == 0 or not mask[0] or later.size == 0:
        return None
    last = int(later[-1]) + 1
    read = np.zeros(num_steps, bool)  # (T,) the two rows the rule reads
    read[[0, last]] = True
    for name, arr in (("xy_m", xy), ("heading_rad", heading), ("speed_mps", speed)):
        check_finite(name, arr, where=read, error=ScenarioError)

    delta_m = xy[last] - xy[0]  # (2,)
    cos_h, sin_h = np.cos(heading[0]), np.sin(heading[0])
    dx_m = cos_h * delta_m[0] + sin_h * delta_m[1]  # longitudinal, along the start heading
    dy_m = -sin_h * delta_m[0] + cos_h * delta_m[1]  # lateral, positive to the left
    # the op subtracts the headings as floats, wraps, and keeps the change as a float
    change = np.float32(heading[last]) - np.float32(heading[0])
    heading_diff_rad = float(np.float32(wrap_angle_rad(float(change))))
    max_speed_mps = max(speed[0], speed[last])

    if max_speed_mps < MAX_SPEED_FOR_STATIONARY_MPS and np.hypot(*delta_m) < MAX_DISPLACEMENT_FOR_STATIONARY_M:
        return TrajectoryType.STATIONARY
    if abs(heading_diff_rad) < MAX_ABS_HEADING_DIFF_FOR_STRAIGHT_RAD:
        if abs(dy_m) < MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT_M:
            return TrajectoryType.STRAIGHT
        return TrajectoryType.STRAIGHT_RIGHT if dy_m < 0 else TrajectoryType.STRAIGHT_LEFT
    if dy_m < 0:
        if dx_m < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN_M:
            return TrajectoryType.RIGHT_U_TURN
        return TrajectoryType.RIGHT_TURN
    if dx_m < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN_M:
        return TrajectoryType.LEFT_U_TURN
    return TrajectoryType.LEFT_TURN
