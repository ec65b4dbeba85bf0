"""What the motion metrics measure: horizons, miss thresholds and their speed scale, the prediction
and track rates (`MotionMetricsConfig`, the WOMD challenge's by default)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

from m2i_sim.errors import SpecError

# The WOMD benchmark's miss thresholds (lateral, longitudinal) in metres before speed scaling.
WOMD_MISS_THRESHOLDS_M: Mapping[float, tuple[float, float]] = {3.0: (1.0, 2.0), 5.0: (1.8, 3.6), 8.0: (3.0, 6.0)}


@dataclasses.dataclass(frozen=True)
class MotionMetricsConfig:
    """What to measure; the defaults are the WOMD challenge's at 10 Hz predictions (`womd_10hz`).

    `lateral_miss_threshold_m[i]` and `longitudinal_miss_threshold_m[i]` belong to `horizons_s[i]`.
    """

    dt_s: float = 0.1  # time between predicted steps: 0.1 s (10 Hz) or the challenge's 0.5 s (2 Hz)
    track_dt_s: float = 0.1  # time between ground-truth steps (WOMD tracks: 10 Hz)
    horizons_s: tuple[float, ...] = (3.0, 5.0, 8.0)
    lateral_miss_threshold_m: tuple[float, ...] = (1.0, 1.8, 3.0)
    longitudinal_miss_threshold_m: tuple[float, ...] = (2.0, 3.6, 6.0)
    # Speed scale on the thresholds: `min_speed_scale` below the lower speed, 1 above the upper one.
    speed_scale_lower_mps: float = 1.4
    speed_scale_upper_mps: float = 11.0
    min_speed_scale: float = 0.5
    # The op reads the first `max_predictions` samples of a scene, in the order given.
    max_predictions: int = 6
    # The project's option (the op: False): test an agent's overlap box only where its ground truth is valid.
    overlap_valid_steps_only: bool = False

    def __post_init__(self) -> None:
        for name in ("dt_s", "track_dt_s"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise SpecError(f"{name}: expected a positive number of seconds, got {value}")
        _ = self.track_steps_per_prediction_step  # raises SpecError unless a whole number
        if not self.horizons_s:
            raise SpecError("horizons_s: expected at least one horizon")
        for name in ("lateral_miss_threshold_m", "longitudinal_miss_threshold_m"):
            values = getattr(self, name)
            if len(values) != len(self.horizons_s):
                raise SpecError(f"{name}: expected {len(self.horizons_s)} values (one per horizon), got {len(values)}")
            if any(not v > 0 for v in values):
                raise SpecError(f"{name}: thresholds must be positive, got {values}")
        if len(set(self.horizons_s)) != len(self.horizons_s):
            raise SpecError(f"horizons_s: horizons must be distinct, got {self.horizons_s}")
        for h in self.horizons_s:
            horizon_step_index(h, self.dt_s)  # raises SpecError if not a whole number of steps
        if not 0 <= self.speed_scale_lower_mps < self.speed_scale_upper_mps:
            raise SpecError("speed_scale_lower_mps/speed_scale_upper_mps: expected 0 <= lower < upper, got "
                            f"{self.speed_scale_lower_mps}, {self.speed_scale_upper_mps}")
        if not 0 < self.min_speed_scale <= 1:
            raise SpecError(f"min_speed_scale: expected a value in (0, 1], got {self.min_speed_scale}")
        if not (isinstance(self.max_predictions, int) and self.max_predictions >= 1):
            raise SpecError(f"max_predictions: expected a positive int, got {self.max_predictions!r}")

    @classmethod
    def womd_10hz(cls) -> MotionMetricsConfig:
        """The challenge's thresholds with 10 Hz predictions (80 steps; horizons at steps 29, 49, 79)."""
        return cls()

    @classmethod
    def womd_2hz(cls) -> MotionMetricsConfig:
        """The challenge configuration itself: 2 Hz predictions (16 steps; horizons at steps 5, 9, 15)."""
        return cls(dt_s=0.5)

    @property
    def horizon_steps(self) -> tuple[int, ...]:
        """The predicted-step index of each horizon (29, 49, 79 at 10 Hz; 5, 9, 15 at 2 Hz)."""
        return tuple(horizon_step_index(h, self.dt_s) for h in self.horizons_s)

    @property
    def track_steps_per_prediction_step(self) -> int:
        """dt_s / track_dt_s (1 at 10 Hz, 5 at 2 Hz)."""
        ratio = self.dt_s / self.track_dt_s
        whole = round(ratio)
        if whole < 1 or abs(ratio - whole) > 1e-6 * ratio:
            raise SpecError(f"dt_s: {self.dt_s} s is not a whole number of track_dt_s={self.track_dt_s} s steps")
        return int(whole)


def horizon_step_index(horizon_s: float, dt_s: float) -> int:
    """The predicted-step index evaluated for a horizon: round(horizon_s / dt_s) - 1 (step 0 is at dt_s).

    Raises:
        SpecError: if the horizon is not a positive whole number of steps.
    """
    steps = horizon_s / dt_s
    whole = round(steps)
    if whole < 1 or abs(steps - whole) > 1e-6 * max(1.0, abs(steps)):
        raise SpecError(f"horizons_s: {horizon_s} s is not a positive whole number of {dt_s} s steps")
    return int(whole) - 1
