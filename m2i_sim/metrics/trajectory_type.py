"""Trajectory-type classification of a ground-truth track, as the WOMD motion metrics bucket mAP.

A track is reduced to its first and last valid states; the displacement between them is rotated
into the first state's heading frame (x forward, y left), and the rule below picks one of eight
types. mAP then uses seven buckets: RIGHT_U_TURN is merged into RIGHT_TURN.

The thresholds are the published constants of the Waymo Open Dataset motion metrics
(`waymo_open_dataset/metrics/motion_metrics_utils.cc`: kMaxSpeedForStationary = 2.0 m/s,
kMaxDisplacementForStationary = 5.0 m, kMaxLateralDisplacementForStraight = 5.0 m,
kMinLongitudinalDisplacementForUTurn = -5.0 m, kMaxAbsHeadingDiffForStraight = pi / 6 rad),
checked against several independent public re-implementations that quote them. The decision rule
is restated here from its description, not copied.
"""

from __future__ import annotations

import enum

import numpy as np

from m2i_sim.errors import ScenarioError

# The published WOMD constants (see the module docstring).
MAX_SPEED_FOR_STATIONARY_MPS = 2.0
MAX_DISPLACEMENT_FOR_STATIONARY_M = 5.0
MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT_M = 5.0
MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN_M = -5.0
MAX_ABS_HEADING_DIFF_FOR_STRAIGHT_RAD = np.pi / 6.0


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


def map_bucket(trajectory_type: TrajectoryType) -> TrajectoryType:
    """The mAP bucket of a trajectory type (RIGHT_U_TURN counts as RIGHT_TURN, the rest as themselves)."""
    if trajectory_type is TrajectoryType.RIGHT_U_TURN:
        return TrajectoryType.RIGHT_TURN
    return TrajectoryType(trajectory_type)


def wrap_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray:
    """Wrap angles into [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def classify_trajectory(xy_m: np.ndarray, heading_rad: np.ndarray, speed_mps: np.ndarray,
                        valid: np.ndarray) -> TrajectoryType:
    """Classify one track by its first and last valid states.

    Args:
        xy_m: (T, 2) positions in metres.
        heading_rad: (T,) headings in radians.
        speed_mps: (T,) speeds in m/s (only the first and last valid ones are read).
        valid: (T,) bool; values at invalid steps are never read (they may be NaN).

    The motion metrics pass the track from the current step (first row) to the end of the future.
    Rule (dx, dy: last minus first position in the first state's frame; dh: wrapped heading change;
    v: the larger of the two speeds):
      stationary      if v < 2.0 m/s and |displacement| < 5.0 m;
      straight        if |dh| < pi/6 and |dy| < 5.0 m, else straight-left (dy > 0) / straight-right;
      right u-turn / right turn  if dh < -pi/6 and dy < 0 (u-turn when dx < -5.0 m);
      left u-turn / left turn    otherwise (u-turn when dx < -5.0 m).

    Raises:
        ScenarioError: on wrong shapes, no valid step, or non-finite values at the two valid steps read.
    """
    xy = np.asarray(xy_m, dtype=float)
    heading = np.asarray(heading_rad, dtype=float)
    speed = np.asarray(speed_mps, dtype=float)
    mask = np.asarray(valid)
    if mask.ndim != 1 or mask.dtype.kind != "b":
        raise ScenarioError(f"valid: expected a bool array of shape (T,), got {mask.dtype} {mask.shape}")
    num_steps = mask.shape[0]
    for name, arr, shape in (("xy_m", xy, (num_steps, 2)), ("heading_rad", heading, (num_steps,)),
                             ("speed_mps", speed, (num_steps,))):
        if arr.shape != shape:
            raise ScenarioError(f"{name}: expected shape {shape}, got {arr.shape}")
    valid_steps = np.flatnonzero(mask)
    if valid_steps.size == 0:
        raise ScenarioError("valid: a track with no valid step has no trajectory type")
    first, last = int(valid_steps[0]), int(valid_steps[-1])
    read = np.array([*xy[first], *xy[last], heading[first], heading[last], speed[first], speed[last]])
    if not np.isfinite(read).all():
        raise ScenarioError(f"xy_m/heading_rad/speed_mps: non-finite value at valid step {first} or {last}")

    delta_m = xy[last] - xy[first]  # (2,)
    cos_h, sin_h = np.cos(heading[first]), np.sin(heading[first])
    dx_m = cos_h * delta_m[0] + sin_h * delta_m[1]  # longitudinal, along the first heading
    dy_m = -sin_h * delta_m[0] + cos_h * delta_m[1]  # lateral, positive to the left
    heading_diff_rad = float(wrap_angle_rad(heading[last] - heading[first]))
    max_speed_mps = max(speed[first], speed[last])

    if max_speed_mps < MAX_SPEED_FOR_STATIONARY_MPS and np.hypot(*delta_m) < MAX_DISPLACEMENT_FOR_STATIONARY_M:
        return TrajectoryType.STATIONARY
    if abs(heading_diff_rad) < MAX_ABS_HEADING_DIFF_FOR_STRAIGHT_RAD:
        if abs(dy_m) < MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT_M:
            return TrajectoryType.STRAIGHT
        return TrajectoryType.STRAIGHT_LEFT if dy_m > 0 else TrajectoryType.STRAIGHT_RIGHT
    if heading_diff_rad < -MAX_ABS_HEADING_DIFF_FOR_STRAIGHT_RAD and dy_m < 0:
        if dx_m < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN_M:
            return TrajectoryType.RIGHT_U_TURN
        return TrajectoryType.RIGHT_TURN
    if dx_m < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN_M:
        return TrajectoryType.LEFT_U_TURN
    return TrajectoryType.LEFT_TURN
