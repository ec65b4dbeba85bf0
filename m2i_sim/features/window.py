"""The live entry point: recent simulator states -> the same 11-step Scenario window the dataset uses.

The closed loop keeps every agent's states in one `Tracks` and, at each replan step, calls
`window_from_states` on a view of it (`tracks.upto(step)`) and then `builder.build_sample` on the
result, so training and simulation share one feature implementation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from m2i_sim.errors import ScenarioError
from m2i_sim.features.config import NUM_HISTORY_STEPS
from m2i_sim.scenario.types import DT_S, MOTION_FIELDS, Relation, RoadMap, Scenario, Tracks, TrafficLights


def _pad_front(arr: np.ndarray, pad: int) -> np.ndarray:
    """(A, n) -> (A, pad + n) with `pad` zero (False) columns in front (np.pad's result, without its overhead)."""
    out = np.zeros((arr.shape[0], pad + arr.shape[1]), arr.dtype)
    out[:, pad:] = arr
    return out


def window_from_states(tracks: Tracks, road: RoadMap, *, interacting: Sequence[int] = (0, 1),
                       relation: Relation | None = None, dt_s: float = DT_S, scenario_id: str = "live",
                       source: str = "sim", traffic_lights: TrafficLights | None = None) -> Scenario:
    """Build a Scenario of exactly 11 steps (current_index 10) from the last simulator states.

    Args:
      tracks: (A, T_h) states, oldest first, the last step is "now" (a view such as the closed loop's
        `Tracks.upto(step)`); its sizes, agent types and ids go into the window. T_h > 11 keeps the
        last 11 (views, no copy of the rest); T_h < 11 is padded in front with invalid steps. Invalid
        entries are replaced by 0 and masked.
      road: the map (scene frame, same as the states).
      interacting: the pair (two distinct indices; A >= 2), relation: its label when known (usually None).
      traffic_lights: the signals with their states over the same steps as `tracks` (the last is now), or None;
        the window keeps the last 11 (padded in front with the oldest).
    """
    if not isinstance(tracks, Tracks):
        raise ScenarioError(f"tracks: expected Tracks, got {type(tracks).__name__}")
    if tracks.num_steps < 1:
        raise ScenarioError(f"tracks: expected at least one step, got {tracks.num_steps}")
    recent = tracks.window(NUM_HISTORY_STEPS)  # (A, <= 11) views of the last steps
    pad = NUM_HISTORY_STEPS - recent.num_steps
    valid = _pad_front(recent.valid, pad)  # (A, 11)
    states = {name: np.where(valid, _pad_front(getattr(recent, name).astype(np.float64), pad), 0.0).astype(np.float32)
              for name in MOTION_FIELDS}  # (A, 11) each
    window = Tracks(valid=valid, length_m=tracks.length_m.astype(np.float32), width_m=tracks.width_m.astype(np.float32),
                    agent_type=tracks.agent_type.astype(np.int8), track_id=tracks.track_id.astype(np.int64), **states)
    lights = None
    if traffic_lights is not None:
        if traffic_lights.state.shape[0] != tracks.num_steps:
            raise ScenarioError(f"traffic_lights: states for {traffic_lights.state.shape[0]} steps, the tracks have "
                                f"{tracks.num_steps}")
        recent_states = traffic_lights.state[-NUM_HISTORY_STEPS:]
        recent_states = np.concatenate([np.repeat(recent_states[:1], pad, axis=0), recent_states])  # (11, S)
        lights = TrafficLights(lane_id=traffic_lights.lane_id, state=recent_states,
                               stop_point_m=traffic_lights.stop_point_m)
    return Scenario(scenario_id=scenario_id, source=source, tracks=window, road=road,
                    interacting=np.asarray(interacting, np.int64), relation=relation, dt_s=float(dt_s),
                    current_index=NUM_HISTORY_STEPS - 1, traffic_lights=lights)


def window_from_scenario(scene: Scenario, step: int | None = None) -> Scenario:
    """The 11-step window ending at `step` (default: the scene's current step) of a recorded scene,
    built through `window_from_states` exactly as the closed loop builds it (no future)."""
    step = int(scene.current_index if step is None else step)
    if not 0 <= step < scene.tracks.num_steps:
        raise ScenarioError(f"step: {step} is outside the scene's {scene.tracks.num_steps} steps")
    lights = scene.traffic_lights
    if lights is not None:
        lights = TrafficLights(lane_id=lights.lane_id, state=lights.state[:step + 1], stop_point_m=lights.stop_point_m)
    return window_from_states(scene.tracks.upto(step), scene.road, interacting=scene.interacting,
                              relation=scene.relation, dt_s=scene.dt_s, scenario_id=scene.scenario_id,
                              source=scene.source, traffic_lights=lights)
