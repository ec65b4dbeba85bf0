"""`MotionMetricsAccumulator`: scenes fed one at a time, summarised over the whole set (mAP needs it)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.metrics.motion.config import MotionMetricsConfig
from m2i_sim.metrics.motion.evaluate import SceneResult, evaluate_scene
from m2i_sim.metrics.motion.mean_ap import mean_average_precision
from m2i_sim.metrics.motion.scene import MotionScene
from m2i_sim.metrics.trajectory_type import TrajectoryType


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


class MotionMetricsAccumulator:
    """Feeds scenes one at a time and summarises them; the config is frozen, the state is the result list.

    >>> acc = MotionMetricsAccumulator(MotionMetricsConfig.womd_10hz())
    >>> acc.add(scene)                       # doctest: +SKIP
    >>> acc.summary()[8.0]["mAP"]            # doctest: +SKIP

    `summary()` maps each horizon (seconds) to a dict with keys
        "minADE" (m), "minFDE" (m): means over scenes where defined;
        "MR": fraction of scenes (with valid ground truth at the horizon step) where no sample hits;
        "OR": fraction of all scenes whose tested sample overlaps something;
        "mAP": mean over non-empty trajectory-type buckets of the VOC-interpolated AP;
        "num_scenes": scenes with valid ground truth at the horizon step (those behind minFDE, MR, mAP).
    Undefined values (no scene) are NaN. `flat_summary()` gives the same as "minADE@3s"-style keys.
    """

    def __init__(self, config: MotionMetricsConfig | None = None) -> None:
        self._config = config if config is not None else MotionMetricsConfig()
        self._results: list[SceneResult] = []

    @property
    def config(self) -> MotionMetricsConfig:
        return self._config

    @property
    def results(self) -> tuple[SceneResult, ...]:
        """Every scene's result so far, in the order added."""
        return tuple(self._results)

    def __len__(self) -> int:
        return len(self._results)

    def add(self, scene: MotionScene) -> SceneResult:
        """Evaluate one scene, keep its result and return it."""
        result = evaluate_scene(scene, self._config)
        self._results.append(result)
        return result

    def add_result(self, result: SceneResult) -> None:
        """Keep a result computed elsewhere (for example in a worker process)."""
        if tuple(h.horizon_s for h in result.horizons) != self._config.horizons_s:
            raise SpecError(f"result.horizons: expected horizons {self._config.horizons_s}, got "
                            f"{tuple(h.horizon_s for h in result.horizons)}")
        self._results.append(result)

    def reset(self) -> None:
        """Forget every scene."""
        self._results.clear()

    def average_precision_by_bucket(self, horizon_s: float) -> dict[TrajectoryType, float]:
        """The AP of each non-empty bucket at one horizon."""
        return self._map(self._horizon_index(horizon_s))[1]

    def summary(self) -> dict[float, dict[str, float]]:
        """{horizon_s: {"minADE", "minFDE", "MR", "OR", "mAP", "num_scenes"}}: see the class docstring."""
        out: dict[float, dict[str, float]] = {}
        for index, horizon_s in enumerate(self._config.horizons_s):
            rows = [r.horizons[index] for r in self._results]
            evaluable = [h for h in rows if h.hits is not None]
            out[horizon_s] = {
                "minADE": _mean([h.min_ade_m for h in rows if math.isfinite(h.min_ade_m)]),
                "minFDE": _mean([h.min_fde_m for h in evaluable]),
                "MR": _mean([float(bool(h.miss)) for h in evaluable]),
                "OR": _mean([float(h.overlap) for h in rows]),
                "mAP": self._map(index)[0],
                "num_scenes": float(len(evaluable)),
            }
        return out

    def flat_summary(self) -> dict[str, float]:
        """`summary()` with keys like "minADE@3s", "mAP@8s", "num_scenes@5s" (for loggers)."""
        return {f"{name}@{horizon_s:g}s": value for horizon_s, metrics in self.summary().items()
                for name, value in metrics.items()}

    def _horizon_index(self, horizon_s: float) -> int:
        if horizon_s not in self._config.horizons_s:
            raise SpecError(f"horizon_s: {horizon_s} is not one of {self._config.horizons_s}")
        return self._config.horizons_s.index(horizon_s)

    def _map(self, index: int) -> tuple[float, dict[TrajectoryType, float]]:
        kept = [r for r in self._results if r.horizons[index].hits is not None and r.bucket is not None]
        return mean_average_precision([r.bucket for r in kept], [r.scores for r in kept],
                                      [r.horizons[index].hits for r in kept])
