"""The live entry point: recent simulator states -> the same 11-step Scenario window the dataset uses.

The closed loop keeps a short buffer of every agent's states and, at each replan step, calls
`window_from_states` and then `builder.build_sample` on the result, so training and simulation share
one feature implementation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from m2i_sim.arrays import check_array
from m2i_sim.errors import ScenarioError
from m2i_sim.features.config import NUM_HISTORY_STEPS
from m2i_sim.scenario.types import DT_S, AgentType, Relation, RoadMap, Scenario, Tracks


def _pad_front(arr: np.ndarray, pad: int) -> np.ndarray:
    """(A, n) -> (A, pad + n) with `pad` zero (False) columns in front (np.pad's result, without its overhead)."""
    out = np.zeros((arr.shape[0], pad + arr.shape[1]), arr.dtype)
    out[:, pad:] = arr
    return out


def window_from_states(x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray, vx_mps: np.ndarray,
                       vy_mps: np.ndarray, valid: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                       road: RoadMap, *, agent_type: np.ndarray | None = None, track_id: np.ndarray | None = None,
                       interacting: Sequence[int] = (0, 1), relation: Relation | None = None,
                       dt_s: float = DT_S, scenario_id: str = "live", source: str = "sim") -> Scenario:
    """Build a Scenario of exactly 11 steps (current_index 10) from the last T_h simulator states.

    Args:
      x_m, y_m, heading_rad, vx_mps, vy_mps, valid: (A, T_h) states, oldest first, the last column is "now".
        T_h > 11 keeps the last 11; T_h < 11 is padded in front with invalid steps. Invalid entries may
        hold anything (NaN included): they are replaced by 0 and masked; valid ones must be finite.
      length_m, width_m: (A,) box sizes; agent_type: (A,) `AgentType` codes (default: all vehicles);
      track_id: (A,) ids (default 0..A-1); road: the map (scene frame, same as the states).
      interacting: the pair (two distinct indices; A >= 2), relation: its label when known (usually None).
    """
    valid = np.asarray(valid)
    if valid.ndim != 2 or valid.shape[1] < 1:
        raise ScenarioError(f"valid: expected an (A, T_h) bool array with T_h >= 1, got shape {valid.shape}")
    valid = check_array("valid", valid, valid.shape, kinds="b", error=ScenarioError)
    num_agents, num_steps = valid.shape
    keep = slice(max(num_steps - NUM_HISTORY_STEPS, 0), num_steps)
    pad = NUM_HISTORY_STEPS - min(num_steps, NUM_HISTORY_STEPS)
    valid_w = _pad_front(valid[:, keep], pad)  # (A, 11)
    kept_valid = np.zeros_like(valid)  # (A, T_h): the valid steps the window keeps, which must be finite
    kept_valid[:, keep] = valid[:, keep]
    states = {}
    named = (("x_m", x_m), ("y_m", y_m), ("heading_rad", heading_rad), ("vx_mps", vx_mps), ("vy_mps", vy_mps))
    for name, value in named:
        arr = check_array(name, value, valid.shape, kinds="fiu", finite=kept_valid, error=ScenarioError)
        arr = _pad_front(arr[:, keep].astype(np.float64), pad)  # (A, 11)
        states[name] = np.where(valid_w, arr, 0.0).astype(np.float32)
    # The sizes' values (finite, positive) are checked by `Tracks`.
    sizes = {name: check_array(name, v, (num_agents,), kinds="fiu", finite=False,
                               error=ScenarioError).astype(np.float32)
             for name, v in (("length_m", length_m), ("width_m", width_m))}
    agent_type = (np.full(num_agents, int(AgentType.VEHICLE), np.int8) if agent_type is None
                  else check_array("agent_type", agent_type, (num_agents,), kinds="fiu", finite=False,
                                   error=ScenarioError).astype(np.int8))
    track_id = (np.arange(num_agents, dtype=np.int64) if track_id is None
                else check_array("track_id", track_id, (num_agents,), kinds="fiu", finite=False,
                                 error=ScenarioError).astype(np.int64))
    tracks = Tracks(valid=valid_w, length_m=sizes["length_m"], width_m=sizes["width_m"], agent_type=agent_type,
                    track_id=track_id, **states)
    return Scenario(scenario_id=scenario_id, source=source, tracks=tracks, road=road,
                    interacting=np.asarray(interacting, np.int64), relation=relation, dt_s=float(dt_s),
                    current_index=NUM_HISTORY_STEPS - 1)


def window_from_scenario(scene: Scenario, step: int | None = None) -> Scenario:
    """The 11-step window ending at `step` (default: the scene's current step) of a recorded scene,
    built through `window_from_states` exactly as the closed loop builds it (no future)."""
    step = int(scene.current_index if step is None else step)
    if not 0 <= step < scene.tracks.num_steps:
        raise ScenarioError(f"step: {step} is outside the scene's {scene.tracks.num_steps} steps")
    t = scene.tracks
    cut = slice(max(step - NUM_HISTORY_STEPS + 1, 0), step + 1)
    return window_from_states(
        t.x_m[:, cut], t.y_m[:, cut], t.heading_rad[:, cut], t.vx_mps[:, cut], t.vy_mps[:, cut], t.valid[:, cut],
        t.length_m, t.width_m, scene.road, agent_type=t.agent_type, track_id=t.track_id,
        interacting=scene.interacting, relation=scene.relation, dt_s=scene.dt_s,
        scenario_id=scene.scenario_id, source=scene.source)
