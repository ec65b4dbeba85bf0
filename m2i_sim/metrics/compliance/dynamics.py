"""Kinematics from positions only (central finite differences) and their feasibility.

Quantities are defined at steps whose neighbours are valid; undefined entries are NaN and False in
the matching mask. `feasibility` compares the extremes with Waymax's kinematic-infeasibility limits.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance.checks import check_dt, check_valid, masked_floats
from m2i_sim.scenario.types import ACCEL_LIMIT_MPS2

# Waymax's kinematic-infeasibility limits (waymax.metrics.comfort.KinematicsInfeasibilityMetric).
WAYMAX_ACCEL_LIMIT_MPS2 = ACCEL_LIMIT_MPS2
WAYMAX_CURVATURE_LIMIT_1PM = 0.3


@dataclasses.dataclass(frozen=True)
class Kinematics:
    """Kinematic quantities from positions by central differences, each (A, T); NaN where undefined.

    With d(t) = p(t + 1) - p(t) (the displacement over the step after t):
    speed_mps: |d(t - 1) + d(t)| / (2 dt); accel_mps2: |d(t) - d(t - 1)| / dt^2, the magnitude of
    the acceleration vector (longitudinal and lateral); lon_accel_mps2: (|d(t)| - |d(t - 1)|) / dt^2,
    the rate of change of speed (signed, negative when braking); all three need steps t - 1, t, t + 1
    valid (`speed_valid`, `accel_valid`). jerk_mps3: the magnitude of (a(t + 1) - a(t - 1)) / (2 dt),
    the acceleration vector's rate of change (so steady circling has jerk v^3 / r^2), needs t - 2 ..
    t + 2 valid. curvature_1pm: the signed curvature (left positive) of the circle through p(t - 1),
    p(t), p(t + 1), 2 (d(t - 1) x d(t)) / (|d(t - 1)| |d(t)| |d(t - 1) + d(t)|), exact for points on a
    circle; undefined where either step's speed is below `min_speed_mps` (no meaningful heading).
    """

    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    lon_accel_mps2: np.ndarray
    jerk_mps3: np.ndarray
    curvature_1pm: np.ndarray
    speed_valid: np.ndarray  # (A, T) bool, also the mask of accel_mps2 and lon_accel_mps2
    jerk_valid: np.ndarray
    curvature_valid: np.ndarray

    @property
    def accel_valid(self) -> np.ndarray:
        """Where accel_mps2 and lon_accel_mps2 are defined (the same steps as the speed)."""
        return self.speed_valid


def kinematics(xy_m: np.ndarray, valid: np.ndarray, dt_s: float, min_speed_mps: float = 1.0) -> Kinematics:
    """Speed, acceleration, jerk and curvature of each agent: xy_m (A, T, 2), valid (A, T) -> Kinematics."""
    dims: dict[str, int] = {}
    valid = check_valid("valid", valid, ("A", "T"), dims)
    n_agents, n_steps = valid.shape
    xy = masked_floats("xy_m", xy_m, ("A", "T", 2), dims, valid)
    dt_s = check_dt("dt_s", dt_s)
    if not (math.isfinite(min_speed_mps) and min_speed_mps >= 0):
        raise ScenarioError(f"min_speed_mps: expected >= 0, got {min_speed_mps}")
    nan = np.full((n_agents, n_steps), np.nan)
    speed, accel, lon, jerk, curvature = nan.copy(), nan.copy(), nan.copy(), nan.copy(), nan.copy()
    mask3 = np.zeros((n_agents, n_steps), bool)
    jerk_valid = np.zeros_like(mask3)
    curvature_valid = np.zeros_like(mask3)
    if n_steps >= 3:
        mask3[:, 1:-1] = valid[:, :-2] & valid[:, 1:-1] & valid[:, 2:]
        d_before, d_after = np.diff(xy, axis=1)[:, :-1], np.diff(xy, axis=1)[:, 1:]  # (A, T - 2, 2) at t = 1..T-2
        len_before, len_after = np.linalg.norm(d_before, axis=-1), np.linalg.norm(d_after, axis=-1)
        chord = np.linalg.norm(d_before + d_after, axis=-1)  # (A, T - 2)
        acc_vec = (d_after - d_before) / dt_s**2  # (A, T - 2, 2)
        inner = mask3[:, 1:-1]
        speed[:, 1:-1] = np.where(inner, chord / (2 * dt_s), np.nan)
        accel[:, 1:-1] = np.where(inner, np.linalg.norm(acc_vec, axis=-1), np.nan)
        lon[:, 1:-1] = np.where(inner, (len_after - len_before) / dt_s**2, np.nan)
        moving = inner & (np.minimum(len_before, len_after) >= max(min_speed_mps * dt_s, 1e-9))
        cross = d_before[..., 0] * d_after[..., 1] - d_before[..., 1] * d_after[..., 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = 2 * cross / (len_before * len_after * chord)
        curvature_valid[:, 1:-1] = moving & np.isfinite(kappa)
        curvature[:, 1:-1] = np.where(curvature_valid[:, 1:-1], kappa, np.nan)
        if n_steps >= 5:  # jerk at t = 2..T-3 from accelerations at t - 1 and t + 1
            jerk_valid[:, 2:-2] = mask3[:, 1:-3] & mask3[:, 3:-1]
            dj = np.linalg.norm(acc_vec[:, 2:] - acc_vec[:, :-2], axis=-1) / (2 * dt_s)  # (A, T - 4)
            jerk[:, 2:-2] = np.where(jerk_valid[:, 2:-2], dj, np.nan)
    return Kinematics(speed, accel, lon, jerk, curvature, mask3, jerk_valid, curvature_valid)


@dataclasses.dataclass(frozen=True)
class Feasibility:
    """Per-agent extremes of `Kinematics` and whether they stay within limits, each (A,).

    Maxima over the defined steps; NaN for an agent with none, whose flags are then True (nothing
    infeasible was seen). The flags compare the acceleration magnitude and |curvature| with the
    limits (<= passes). Waymax applies the same numbers (10.4 m/s^2, 0.3 1/m) to its inverse bicycle
    model's longitudinal acceleration and steering curvature, so `accel_ok` here is stricter in turns.
    """

    max_accel_mps2: np.ndarray
    max_abs_lon_accel_mps2: np.ndarray
    max_abs_curvature_1pm: np.ndarray
    max_jerk_mps3: np.ndarray
    accel_ok: np.ndarray  # bool
    curvature_ok: np.ndarray  # bool


def _masked_max(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Max over axis 1 where mask, NaN for rows without any: (A, T) -> (A,)."""
    out = np.where(mask, values, -np.inf).max(axis=1, initial=-np.inf)
    return np.where(mask.any(axis=1), out, np.nan)


def feasibility(kin: Kinematics, accel_limit_mps2: float = WAYMAX_ACCEL_LIMIT_MPS2,
                curvature_limit_1pm: float = WAYMAX_CURVATURE_LIMIT_1PM) -> Feasibility:
    """Per-agent kinematic extremes and feasibility flags (see `Feasibility`)."""
    max_accel = _masked_max(kin.accel_mps2, kin.accel_valid)
    max_curvature = _masked_max(np.abs(kin.curvature_1pm), kin.curvature_valid)
    return Feasibility(max_accel_mps2=max_accel,
                       max_abs_lon_accel_mps2=_masked_max(np.abs(kin.lon_accel_mps2), kin.accel_valid),
                       max_abs_curvature_1pm=max_curvature,
                       max_jerk_mps3=_masked_max(kin.jerk_mps3, kin.jerk_valid),
                       accel_ok=~(max_accel > accel_limit_mps2),
                       curvature_ok=~(max_curvature > curvature_limit_1pm))
