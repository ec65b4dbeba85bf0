"""Feature configuration: how much context, how it is cut, and how big the raster is.

Two presets, as everywhere in the project (their table: `features.presets`): `paper` follows M2I /
DenseTNT sizes (224x224 raster at 1 m/px with 60 channels, +80 influencer-future channels for the
conditional model); `cpu` is the default, small enough that building a batch and training on it is
cheap on two cores.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from m2i_sim.errors import SpecError
from m2i_sim.features.presets import NamedPresets, Preset
from m2i_sim.scenario.types import CURRENT_INDEX, NUM_FUTURE_STEPS

NUM_HISTORY_STEPS = CURRENT_INDEX + 1  # 11: steps current-10 .. current; "now" is the last
NUM_HISTORY_VECTORS = NUM_HISTORY_STEPS - 1  # 10: one vector per step after the first


@dataclasses.dataclass(frozen=True)
class FeatureConfig(NamedPresets):
    """Sizes of one agent-centric sample; every array of a `FeatureBatch` is padded to these.

    Presets: `FeatureConfig.cpu(conditional=...)` (these defaults: a 64x64 raster @ 2 m/px, 15 channels,
    +8 when conditional, P=64, V=16), `FeatureConfig.paper(...)` (224x224 @ 1 m/px, 60 raster channels,
    +80 when conditional), `FeatureConfig.preset(name, ...)`.

    Fields:
      radius_m: polylines (agents, road) are kept when they come within this distance of the target
        agent now. 8 s at highway speed is ~200 m, but the encoder mostly needs the nearby context.
      max_polylines: P, polylines per sample after padding; nearest ones win when there are more.
        Order: target agent (always polyline 0), other interacting agent, influencer future, other agents
        within radius (nearest first, at most half of the remaining slots), road pieces (nearest first).
      max_vectors: V, vectors per polyline. At least 10 so that an agent's 11-step history (10 vectors)
        fits in one polyline; road polylines longer than V vectors are cut into several polylines.
      road_vector_length_m: road polylines are resampled into vectors of at most this length
        (VectorNet cuts lanes into short pieces; ~5 m keeps curvature and bounds the vector count).
      raster_size_px: H = W of the raster. The target agent sits at the centre, heading up.
      raster_resolution_m: metres per pixel.
      raster_history_groups: the 11 history steps are split into this many consecutive groups, one
        channel per group and per agent group (paper: 11 = one channel per step).
      raster_influencer_groups: the 80 influencer future steps are split into this many groups, one
        channel each, when `conditional` (paper: 80 = one channel per step).
      goal_spacing_m: dense goal candidates are lane-centre points at most this far apart (DenseTNT: 1 m).
      goal_radius_m: candidates are kept within this distance of the target agent; 8 s at 25 m/s is 200 m.
      goal_behind_m: candidates more than this far behind the agent (x < -goal_behind_m) are dropped:
        vehicles do not reverse 10 m in 8 s, and the points are better spent ahead.
      max_goals: G, candidates after padding; the nearest ones are kept (deterministic).
      goal_min_reach_m: when the nearest G candidates all lie within this distance of the agent (a dense
        real map: many overlapping lanes), the ones beyond `goals.DENSE_GOAL_RADIUS_M` are thinned on a
        coarser grid instead, so that the candidates still reach where a car can be in 8 s (0: off, the
        nearest G, as checkpoints saved before this field read).
      conditional: whether samples carry the influencer-future conditioning (the raster then has the
        extra influencer channels, and a sample may carry an influencer-future polyline).
      signal_raster: whether the raster has one more channel, after all the others: a disc at the stop point
        of every traffic signal that is red or amber now (WOMD's STOP and CAUTION states, arrows included),
        from the scene's `traffic_lights`; all zero in a scene without signals. Off by default (and in
        checkpoints saved before it).
      relation_pair_features: whether a sample with an `other` agent carries the hand-made geometry of its
        ordered pair, `pair_geometry.pair_features(scene, agent, other)` (lane paths and where they meet,
        arc length and time to it, constant-velocity closest approach, kinematics; from the history and
        the map only), for the relation model (issue 14). Off by default: the shipped models read none.
      relation_other_future: whether a sample with an `other` agent also carries that agent's ground-truth
        future in this sample's frame (`AgentSample.other_future_m`): a training TARGET of the relation
        model's auxiliary head (`ModelConfig.relation_future_weight`), never an input. Off by default.
    """

    radius_m: float = 60.0
    max_polylines: int = 64
    max_vectors: int = 16
    road_vector_length_m: float = 5.0
    raster_size_px: int = 64
    raster_resolution_m: float = 2.0  # 64 px * 2 m = +-64 m around the agent, cheap but still covers the radius
    raster_history_groups: int = 2  # "older half" and "recent half" of the history
    raster_influencer_groups: int = 8  # one channel per second of influencer future
    goal_spacing_m: float = 1.0
    goal_radius_m: float = 200.0
    goal_behind_m: float = 10.0
    max_goals: int = 1600  # 1 m lane points reach ~190 m ahead: the end of a fast 8 s cut-in
    goal_min_reach_m: float = 150.0  # never reached on the synthetic layouts (their nearest 1600 reach >= 163 m)
    conditional: bool = False
    signal_raster: bool = False
    relation_pair_features: bool = False
    relation_other_future: bool = False

    def __post_init__(self) -> None:
        def check(ok: bool, field: str, why: str) -> None:
            if not ok:
                raise SpecError(f"FeatureConfig.{field}: {why}, got {getattr(self, field)!r}")

        check(self.radius_m > 0, "radius_m", "must be positive")
        check(self.max_polylines >= 1, "max_polylines", "must be at least 1")
        check(self.max_vectors >= NUM_HISTORY_VECTORS, "max_vectors",
              f"must be at least {NUM_HISTORY_VECTORS} so an agent history fits in one polyline")
        check(self.road_vector_length_m > 0, "road_vector_length_m", "must be positive")
        check(self.raster_size_px >= 8, "raster_size_px", "must be at least 8")
        check(self.raster_resolution_m > 0, "raster_resolution_m", "must be positive")
        check(1 <= self.raster_history_groups <= NUM_HISTORY_STEPS, "raster_history_groups",
              f"must be in 1..{NUM_HISTORY_STEPS}")
        check(1 <= self.raster_influencer_groups <= NUM_FUTURE_STEPS, "raster_influencer_groups",
              f"must be in 1..{NUM_FUTURE_STEPS}")
        check(0 < self.goal_spacing_m <= 1.0, "goal_spacing_m", "must be in (0, 1] m (candidates at most 1 m apart)")
        check(self.goal_radius_m > 0, "goal_radius_m", "must be positive")
        check(self.goal_behind_m >= 0, "goal_behind_m", "must be non-negative")
        check(self.max_goals >= 1, "max_goals", "must be at least 1")
        check(self.goal_min_reach_m >= 0, "goal_min_reach_m", "must be non-negative (0: off)")
        check(isinstance(self.signal_raster, bool), "signal_raster", "must be a bool")
        check(isinstance(self.relation_pair_features, bool), "relation_pair_features", "must be a bool")
        check(isinstance(self.relation_other_future, bool), "relation_other_future", "must be a bool")

    @classmethod
    def preset_fields(cls, preset: Preset) -> Mapping[str, Any]:
        return preset.features

    def with_conditioning(self, conditional: bool = True) -> FeatureConfig:
        """The same sizes for the conditional (or marginal) model."""
        return dataclasses.replace(self, conditional=conditional)

    @property
    def raster_channels(self) -> int:
        """R: road channels + history groups x agent groups (+ influencer groups when conditional) (+ the signal
        channel)."""
        road, agent_groups = 5, 5  # raster.ROAD_GROUPS, raster.AGENT_GROUPS (a test checks they agree)
        extra = self.raster_influencer_groups if self.conditional else 0
        return road + self.raster_history_groups * agent_groups + extra + int(self.signal_raster)
