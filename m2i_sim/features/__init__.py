"""Features: Scenario window -> agent-centric vector polylines, raster, goal candidates, batches."""

from m2i_sim.features.batch import FeatureBatch
from m2i_sim.features.builder import AgentSample, SampleBase, build_sample, collate, prepare_sample
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.window import window_from_scenario, window_from_states

__all__ = ["AgentSample", "FeatureBatch", "FeatureConfig", "SampleBase", "build_sample", "collate",
           "prepare_sample", "window_from_scenario", "window_from_states"]
