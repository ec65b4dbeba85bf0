"""Pair samples for the Baseline Joint model: both interacting agents, each in its own frame.

A `PairSample` is the two marginal samples of a scene's interacting pair (in `interacting`
order); a `PairBatch` is their two `FeatureBatch`es plus the pose of the second agent's frame in
the first agent's frame, so a model can relate the two agents' goals. The ground-truth joint goal
is (first.goal_target, second.goal_target): each agent's candidate nearest its true final position.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.features.batch import FeatureBatch
from m2i_sim.features.builder import AgentSample, collate
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.frame import wrap_angle_rad
from m2i_sim.features.training import marginal_samples
from m2i_sim.scenario.types import Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class PairSample:
    """The interacting pair of one scene: `first` = interacting[0], `second` = interacting[1]."""

    first: AgentSample
    second: AgentSample


@dataclasses.dataclass(frozen=True, eq=False)
class PairBatch:
    """B pairs.

    Attributes:
      first, second: `FeatureBatch`es of the same B pairs, each agent in its own frame.
      second_pose_in_first: (B, 3) float32, (x_m, y_m, heading_rad) of the second agent's frame
        origin and heading expressed in the first agent's frame.
    """

    first: FeatureBatch
    second: FeatureBatch
    second_pose_in_first: np.ndarray

    @property
    def size(self) -> int:
        return self.first.size


def joint_samples(scene: Scenario, config: FeatureConfig) -> list[PairSample]:
    """One `PairSample` of the scene's interacting pair (marginal features, no conditioning)."""
    if config.conditional:
        raise SpecError("FeatureConfig.conditional: joint samples need a non-conditional config")
    first, second = marginal_samples(scene, config)
    return [PairSample(first, second)]


def relative_pose(first: AgentSample, second: AgentSample) -> np.ndarray:
    """(3,) pose of `second`'s frame in `first`'s frame: x_m, y_m, heading_rad."""
    origin = first.frame.points_to_local(np.asarray(second.frame.origin_xy_m, np.float64)[None])[0]
    heading = float(wrap_angle_rad(second.frame.heading_rad - first.frame.heading_rad))
    return np.array([origin[0], origin[1], heading], np.float32)


def collate_pairs(samples: Sequence[PairSample], config: FeatureConfig) -> PairBatch:
    """Pad and stack pair samples into a `PairBatch`."""
    if not samples:
        raise SpecError("samples: cannot collate an empty list")
    return PairBatch(first=collate([s.first for s in samples], config),
                     second=collate([s.second for s in samples], config),
                     second_pose_in_first=np.stack([relative_pose(s.first, s.second) for s in samples]))
