"""`Plan`: a timed trajectory for one agent that the simulator can follow exactly.

Plans are what policies return and what scripted influencers follow. They live in the scene frame
and on the scene clock (t = 0 is the scene's "now", history times are negative). Between samples a
plan is linearly interpolated; after its last sample it holds its last position (a plan that ends
is an agent that stops there), and `positions_at` reports which requested times it covered.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.arrays import check_array
from m2i_sim.errors import SpecError
from m2i_sim.scenario.geometry import Boxes, boxes_overlap

MIN_MOVING_SPEED_MPS = 0.3  # below this a plan's heading is held instead of derived from its positions


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """A timed trajectory, (T,) float64 arrays with T >= 2.

    Attributes:
      t_s:         strictly increasing scene times, seconds.
      x_m, y_m:    positions, metres, scene frame.
      heading_rad: headings.
      speed_mps:   speeds along the heading.
    """

    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray

    def __post_init__(self) -> None:
        # Every field becomes float64 as np.asarray converts it (a value it cannot convert raises numpy's
        # own error), then (T,) with the T of t_s, finite.
        t = check_array("Plan.t_s", np.asarray(self.t_s, np.float64), (None,), error=SpecError)
        if t.shape[0] < 2 or (np.diff(t) <= 0).any():
            raise SpecError(f"Plan.t_s: expected at least two strictly increasing times, got {t[:5].tolist()}...")
        object.__setattr__(self, "t_s", t)
        for name in ("x_m", "y_m", "heading_rad", "speed_mps"):
            values = np.asarray(getattr(self, name), np.float64)
            object.__setattr__(self, name, check_array(f"Plan.{name}", values, t.shape, error=SpecError))

    # ------------------------------------------------------------------ construction
    @staticmethod
    def from_positions(t_s: np.ndarray, xy_m: np.ndarray, heading0_rad: float | None = None) -> Plan:
        """A plan through timed positions (T, 2); speeds and headings from finite differences.

        While the positions barely move the heading is held (at `heading0_rad` at the start, if given).
        """
        t_s = np.asarray(t_s, np.float64)
        xy = np.asarray(xy_m, np.float64)
        if xy.ndim != 2 or xy.shape != (t_s.shape[0], 2):
            raise SpecError(f"Plan.from_positions: expected xy_m of shape ({t_s.shape[0]}, 2), got {xy.shape}")
        step = np.diff(xy, axis=0)  # (T-1, 2)
        seg_speed = np.linalg.norm(step, axis=1) / np.diff(t_s)
        speed = np.concatenate([seg_speed[:1], 0.5 * (seg_speed[1:] + seg_speed[:-1]), seg_speed[-1:]])
        seg_heading = np.arctan2(step[:, 1], step[:, 0])
        heading = np.empty(t_s.shape[0])
        current = heading0_rad if heading0_rad is not None else (
            seg_heading[int(np.argmax(seg_speed > MIN_MOVING_SPEED_MPS))] if (seg_speed > MIN_MOVING_SPEED_MPS).any()
            else 0.0)
        for k in range(t_s.shape[0]):
            if k < len(seg_speed) and seg_speed[k] > MIN_MOVING_SPEED_MPS:
                current = seg_heading[k]
            heading[k] = current
        return Plan(t_s, xy[:, 0], xy[:, 1], np.unwrap(heading), speed)

    @staticmethod
    def constant_velocity(t0_s: float, x_m: float, y_m: float, heading_rad: float, speed_mps: float,
                          horizon_s: float, dt_s: float) -> Plan:
        """Straight ahead at constant speed from a state, for `horizon_s`."""
        t = t0_s + np.arange(0.0, horizon_s + 0.5 * dt_s, dt_s)
        d = (t - t0_s) * speed_mps
        return Plan(t, x_m + d * np.cos(heading_rad), y_m + d * np.sin(heading_rad),
                    np.full(t.shape, heading_rad), np.full(t.shape, speed_mps))

    # ------------------------------------------------------------------ queries
    @property
    def start_s(self) -> float:
        return float(self.t_s[0])

    @property
    def end_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def xy_m(self) -> np.ndarray:
        """(T, 2) positions."""
        return np.stack([self.x_m, self.y_m], axis=-1)

    def positions_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) at times (N,), and (N,) bool: whether the plan covers each time.

        Before the plan's start it holds its first position, after its end its last one.
        """
        t = np.asarray(t_s, np.float64)
        xy = np.stack([np.interp(t, self.t_s, self.x_m), np.interp(t, self.t_s, self.y_m)], axis=-1)
        covered = (t >= self.t_s[0] - 1e-9) & (t <= self.t_s[-1] + 1e-9)
        return xy, covered

    def hits_box(self, t_s: np.ndarray, length_m: float, width_m: float, box_xy_m: np.ndarray,
                 box_heading_rad: np.ndarray, box_length_m: float, box_width_m: float) -> np.ndarray:
        """(N,) whether this plan's footprint (`length_m` x `width_m`, at its interpolated pose) overlaps
        another box (centres (N, 2), headings (N,)) at times `t_s` (N,); False where the plan does not
        cover the time."""
        xy, covered = self.positions_at(t_s)
        heading = np.interp(t_s, self.t_s, self.heading_rad)
        return boxes_overlap(Boxes(box_xy_m, box_heading_rad, box_length_m, box_width_m),
                             Boxes(xy, heading, length_m, width_m)) & covered

    def state_at(self, t_s: float) -> tuple[float, float, float, float]:
        """(x_m, y_m, heading_rad, speed_mps) at one time; speed 0 after the plan's end."""
        t = float(t_s)
        x, y = float(np.interp(t, self.t_s, self.x_m)), float(np.interp(t, self.t_s, self.y_m))
        heading = float(np.interp(t, self.t_s, self.heading_rad))
        speed = float(np.interp(t, self.t_s, self.speed_mps)) if t <= self.end_s + 1e-9 else 0.0
        return x, y, heading, speed

    def acceleration_at(self, t_s: float, window_s: float = 0.5) -> float:
        """Mean longitudinal acceleration (m/s^2) of the speed profile over [t, t + window_s]
        (0 outside the plan); the window keeps sample noise of learned plans out of it."""
        t = float(t_s)
        if t < self.t_s[0] or t >= self.t_s[-1]:
            return 0.0
        end = min(t + window_s, self.end_s)
        if end - t < 1e-6:
            return 0.0
        v0 = float(np.interp(t, self.t_s, self.speed_mps))
        v1 = float(np.interp(end, self.t_s, self.speed_mps))
        return (v1 - v0) / (end - t)

    def resampled(self, t_s: np.ndarray) -> Plan:
        """The plan at other times (positions, headings and speeds interpolated)."""
        t = np.asarray(t_s, np.float64)
        return Plan(t, np.interp(t, self.t_s, self.x_m), np.interp(t, self.t_s, self.y_m),
                    np.interp(t, self.t_s, self.heading_rad), np.interp(t, self.t_s, self.speed_mps))

    def as_dict(self) -> dict[str, list[float]]:
        return {name: getattr(self, name).round(4).tolist()
                for name in ("t_s", "x_m", "y_m", "heading_rad", "speed_mps")}
