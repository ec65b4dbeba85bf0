"""From decoded WOMD arrays to the project's types: the rules both WOMD layouts share.

The Scenario-proto and tf.Example decoders differ in where values sit, not in what a scene needs,
so the choices below (box sizes, filler values, step length, the interacting pair) live here once.
Shapes: A = agents, T = steps.
"""

from __future__ import annotations

import numpy as np

from m2i_sim.scenario.types import DT_S, AgentType
from m2i_sim.scenario.womd.wire import DecodeError

# Box sizes (length, width) in metres for agents that never report a positive size.
DEFAULT_BOX_M: dict[int, tuple[float, float]] = {
    AgentType.UNSET: (1.0, 1.0),
    AgentType.VEHICLE: (4.5, 2.0),
    AgentType.PEDESTRIAN: (0.6, 0.6),
    AgentType.CYCLIST: (1.8, 0.7),
    AgentType.OTHER: (1.0, 1.0),
}
_DT_SNAP_TOLERANCE = 0.01  # a measured step within 1% of DT_S is taken to be DT_S exactly


def agent_types(codes: np.ndarray) -> np.ndarray:
    """(A,) int8 `AgentType` values from WOMD codes; codes outside 0..4 become OTHER."""
    codes = np.asarray(codes)
    known = (codes >= AgentType.UNSET) & (codes <= AgentType.OTHER)
    return np.where(known, codes, AgentType.OTHER).astype(np.int8)


def as_float32(values: np.ndarray) -> np.ndarray:
    """`values` as float32; values beyond float32 range become inf (callers reject non-finite)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.asarray(values, np.float32)


def finite_states(name: str, values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(A, T) float32 `values` with non-finite filler at invalid states replaced by 0.

    A value at a valid state that is not finite (or beyond float32 range) is damage, not filler:
    `DecodeError`.
    """
    values = as_float32(values)
    bad = ~np.isfinite(values)
    if bad.any():
        if (bad & valid).any():
            agent, step = np.argwhere(bad & valid)[0].tolist()
            raise DecodeError(f"{name}: non-finite value at valid state (agent {agent}, step {step})")
        values = np.where(bad, np.float32(0), values)
    return values


def box_sizes(length_m: np.ndarray, width_m: np.ndarray, valid: np.ndarray, types: np.ndarray,
              current_index: int) -> tuple[np.ndarray, np.ndarray]:
    """(A,) float32 length and width per agent from per-state sizes (A, T).

    Rule: the size at `current_index` when that state is valid and positive, else the median of
    the agent's valid positive sizes, else `DEFAULT_BOX_M` for its type.
    """
    out = []
    for column, sizes in enumerate((length_m, width_m)):
        sizes = np.asarray(sizes, np.float64)
        usable = valid & np.isfinite(sizes) & (sizes > 0)
        masked = np.where(usable, sizes, np.nan)
        with np.errstate(all="ignore"):
            median = np.nanmedian(np.where(usable.any(axis=1, keepdims=True), masked, 0.0), axis=1)
        fallback = np.asarray([DEFAULT_BOX_M[int(t)][column] for t in types], np.float64)
        chosen = np.where(usable.any(axis=1), median, fallback)
        if sizes.shape[1] > current_index:
            chosen = np.where(usable[:, current_index], sizes[:, current_index], chosen)
        out.append(chosen.astype(np.float32))
    return out[0], out[1]


def step_seconds(timestamps_s: np.ndarray) -> float:
    """Step length from (T,) timestamps: the median step, snapped to DT_S when within 1%.

    Fewer than two timestamps give DT_S. A non-positive or non-finite step is `DecodeError`.
    """
    stamps = np.asarray(timestamps_s, np.float64)
    if stamps.size < 2:
        return DT_S
    return snap_step(float(np.median(np.diff(stamps))))


def snap_step(dt_s: float) -> float:
    """A measured step length: DT_S when within 1% of it, else as measured; `DecodeError` if it
    is not a positive finite number of seconds."""
    if not np.isfinite(dt_s) or dt_s <= 0:
        raise DecodeError(f"timestamps: step {dt_s!r} s is not a positive time")
    return DT_S if abs(dt_s - DT_S) <= _DT_SNAP_TOLERANCE * DT_S else dt_s


def _unique_in_order(indices: np.ndarray) -> list[int]:
    seen: list[int] = []
    for i in np.asarray(indices).tolist():
        if i not in seen:
            seen.append(int(i))
    return seen


def interacting_pair(objects_of_interest: np.ndarray, tracks_to_predict: np.ndarray, sdc: int | None,
                     x_m: np.ndarray, y_m: np.ndarray, valid: np.ndarray, current_index: int) -> np.ndarray:
    """(2,) int64 agent indices of the designated interacting pair.

    Rule, first that applies:
      1. `objects_of_interest` (agent indices) holds exactly two distinct agents: those, in order;
      2. `tracks_to_predict` holds two or more distinct agents: its first two;
      3. an anchor (the sdc, else the first track to predict, else agent 0) and the agent nearest
         to it at `current_index` among those valid there (when the anchor is too), else the first
         other agent valid at any step, else the first other agent.
    Fewer than two agents: `DecodeError`.
    """
    num_agents = x_m.shape[0]
    if num_agents < 2:
        raise DecodeError(f"a scene needs at least two tracks, this one has {num_agents}")
    interest = _unique_in_order(objects_of_interest)
    if len(interest) == 2:
        return np.asarray(interest, np.int64)
    predict = _unique_in_order(tracks_to_predict)
    if len(predict) >= 2:
        return np.asarray(predict[:2], np.int64)
    if sdc is not None and 0 <= sdc < num_agents:
        anchor = sdc
    else:
        anchor = predict[0] if predict else 0
    others = np.arange(num_agents) != anchor
    now = valid[:, current_index] & others
    if valid[anchor, current_index] and now.any():
        dist = np.hypot(x_m[:, current_index] - x_m[anchor, current_index],
                        y_m[:, current_index] - y_m[anchor, current_index])
        partner = int(np.argmin(np.where(now, dist, np.inf)))
    else:
        ever = valid.any(axis=1) & others
        partner = int(np.argmax(ever)) if ever.any() else int(np.argmax(others))
    return np.asarray([anchor, partner], np.int64)
