"""Features: Scenario window -> agent-centric vector polylines, raster, goal candidates, batches."""

from m2i_sim.features.batch import FeatureBatch
from m2i_sim.features.builder import AgentSample, build_sample, collate
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.window import window_from_scenario, window_from_states

__all__ = ["AgentSample", "FeatureBatch", "FeatureConfig", "build_sample", "collate",
           "window_from_scenario", "window_from_states"]
