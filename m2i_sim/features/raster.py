"""The OpenCV raster in the agent frame: map, agents' boxes over the history, influencer future.

Image axes: the target agent sits at the centre of the image, its heading (+x) points up (towards row 0) and
+y (its left) points left (towards column 0). Channels, in order (see `raster_channel_names`):

  road (5):    lane centres, road lines, road edges, areas (crosswalk / speed bump / driveway, filled),
               stop signs (discs)
  history (history_groups x 5 agent groups): for each group of consecutive history steps (oldest first),
               filled boxes of the target agent, the other interacting agent, other vehicles (and
               unset / other types), pedestrians, cyclists, in that order
  influencer (influencer_groups, only when conditional): discs of the influencer's width at its future
               positions, one channel per group of consecutive future steps

paper: 5 + 11 x 5 = 60 channels, +80 = 140 conditional. cpu: 5 + 2 x 5 = 15, +8 = 23 conditional.
Values are 0 or 1: uint8 in an `AgentSample`, float32 in a `FeatureBatch`.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from m2i_sim.features.config import NUM_HISTORY_STEPS, FeatureConfig
from m2i_sim.scenario.geometry import box_corners
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, AgentType, RoadType

ROAD_GROUPS: tuple[tuple[str, tuple[RoadType, ...]], ...] = (
    ("lane_center", (RoadType.LANE_CENTER,)),
    ("road_line", (RoadType.ROAD_LINE,)),
    ("road_edge", (RoadType.ROAD_EDGE,)),
    ("area", (RoadType.CROSSWALK, RoadType.SPEED_BUMP, RoadType.DRIVEWAY)),
    ("stop_sign", (RoadType.STOP_SIGN,)),
)
AGENT_GROUPS = ("target", "other", "vehicle", "pedestrian", "cyclist")
GROUP_TARGET, GROUP_OTHER, GROUP_VEHICLE, GROUP_PEDESTRIAN, GROUP_CYCLIST = range(5)
_AREA_TYPES = {int(t) for t in ROAD_GROUPS[3][1]}
_SHIFT = 3  # fixed-point bits for sub-pixel OpenCV drawing
_ONE = 1 << _SHIFT


@functools.lru_cache(maxsize=32)
def _step_groups(num_steps: int, num_groups: int) -> tuple[np.ndarray, ...]:
    """np.array_split(arange(num_steps), num_groups), computed once per size (read-only arrays)."""
    groups = tuple(np.array_split(np.arange(num_steps), num_groups))
    for group in groups:
        group.flags.writeable = False
    return groups


def history_step_groups(config: FeatureConfig) -> list[np.ndarray]:
    """The history slots (0..10) of each history channel group."""
    return list(_step_groups(NUM_HISTORY_STEPS, config.raster_history_groups))


def influencer_step_groups(config: FeatureConfig) -> list[np.ndarray]:
    """The future steps (0..79) of each influencer channel group."""
    return list(_step_groups(NUM_FUTURE_STEPS, config.raster_influencer_groups))


@functools.lru_cache(maxsize=32)
def _slot_groups(num_groups: int) -> np.ndarray:
    """(11,) the history channel group of each history slot (read-only)."""
    slot_group = np.zeros(NUM_HISTORY_STEPS, np.int64)
    for g, slots in enumerate(_step_groups(NUM_HISTORY_STEPS, num_groups)):
        slot_group[slots] = g
    slot_group.flags.writeable = False
    return slot_group


def raster_channel_names(config: FeatureConfig) -> list[str]:
    """Names of the R channels, in order."""
    names = [f"road/{name}" for name, _ in ROAD_GROUPS]
    for g, slots in enumerate(history_step_groups(config)):
        names += [f"history{g}[{slots[0]}..{slots[-1]}]/{who}" for who in AGENT_GROUPS]
    if config.conditional:
        names += [f"influencer[{s[0]}..{s[-1]}]" for s in influencer_step_groups(config)]
    if config.signal_raster:
        names.append("signals/stop")
    return names


def agent_group(agent_type: int, is_target: bool, is_other: bool) -> int:
    if is_target:
        return GROUP_TARGET
    if is_other:
        return GROUP_OTHER
    if agent_type == AgentType.PEDESTRIAN:
        return GROUP_PEDESTRIAN
    if agent_type == AgentType.CYCLIST:
        return GROUP_CYCLIST
    return GROUP_VEHICLE


def agent_group_indices(agent_type: np.ndarray, target: int, other: int | None) -> np.ndarray:
    """`agent_group` of every agent at once: (A,) `AgentType` codes -> (A,) AGENT_GROUPS indices."""
    agent_type = np.asarray(agent_type)
    groups = np.full(agent_type.shape, GROUP_VEHICLE, np.int64)
    groups[agent_type == AgentType.PEDESTRIAN] = GROUP_PEDESTRIAN
    groups[agent_type == AgentType.CYCLIST] = GROUP_CYCLIST
    if other is not None:
        groups[other] = GROUP_OTHER
    groups[target] = GROUP_TARGET
    return groups


def to_pixels(xy_local_m: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """(..., 2) agent-frame metres -> (..., 2) float (col, row) pixel coordinates.

    OpenCV puts pixel i's centre at coordinate i, so the image spans -0.5 .. size - 0.5 and its centre,
    where the agent sits, is (size - 1) / 2: the image covers +-size * resolution / 2 metres exactly.
    """
    half = (config.raster_size_px - 1) / 2.0
    col = half - xy_local_m[..., 1] / config.raster_resolution_m
    row = half - xy_local_m[..., 0] / config.raster_resolution_m
    return np.stack([col, row], -1)


def _fixed(pixels: np.ndarray) -> np.ndarray:
    """Float pixels -> int32 fixed-point coordinates for cv2 (clipped far outside to stay in int range)."""
    return np.round(np.clip(pixels, -1e4, 1e4) * _ONE).astype(np.int32)


def _road_group_of() -> dict[int, int]:
    return {int(t): g for g, (_, types) in enumerate(ROAD_GROUPS) for t in types}


_ROAD_GROUP_OF = _road_group_of()  # RoadType code -> road channel (a constant table)


def draw_road(planes: np.ndarray, road_points_local: list[np.ndarray], road_types: list[int],
              config: FeatureConfig) -> None:
    """Draw road polylines into planes[0:5] (uint8, in place)."""
    if not road_points_local:
        return
    # one pixel conversion for all points (elementwise, so the same as polyline by polyline)
    counts = [len(points) for points in road_points_local]
    ends = np.cumsum(counts).tolist()
    all_pixels = _fixed(to_pixels(np.concatenate(road_points_local), config))  # (sum n, 2) int32
    lines: dict[int, list[np.ndarray]] = {}
    for end, count, road_type in zip(ends, counts, road_types):
        pix = all_pixels[end - count:end]  # (n, 2) this polyline's pixels
        road_type = int(road_type)
        g = _ROAD_GROUP_OF[road_type]
        if count == 1 or road_type == RoadType.STOP_SIGN:
            for p in pix.tolist():
                cv2.circle(planes[g], (p[0], p[1]), 2 * _ONE, 1, -1, cv2.LINE_8, _SHIFT)
        elif road_type in _AREA_TYPES and count >= 3:
            cv2.fillPoly(planes[g], [pix], 1, cv2.LINE_8, _SHIFT)
        else:
            lines.setdefault(g, []).append(pix)
    for g, pts in lines.items():
        cv2.polylines(planes[g], pts, False, 1, 1, cv2.LINE_8, _SHIFT)


def _disc_radius(radius_m: float, config: FeatureConfig) -> int:
    """Fixed-point radius of `draw_discs` (at least half a pixel)."""
    return max(int(round(radius_m / config.raster_resolution_m * _ONE)), _ONE // 2)


def _disc_pixels(centres_m: np.ndarray, radius: int, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) agent-frame centres -> (n, 2) fixed-point pixels and (n,) bool: whether a disc can touch the image."""
    pixels = to_pixels(centres_m, config)  # (n, 2)
    margin = radius / _ONE + 1
    inside = ((pixels > -margin) & (pixels < config.raster_size_px + margin)).all(-1)
    return _fixed(pixels), inside


def draw_discs(plane: np.ndarray, centres_m: np.ndarray, radius_m: float, config: FeatureConfig) -> None:
    """Filled discs at (n, 2) agent-frame points (at least one pixel across); off-image ones are skipped."""
    radius = _disc_radius(radius_m, config)
    pixels, inside = _disc_pixels(centres_m, radius, config)
    for p in pixels[inside].tolist():
        cv2.circle(plane, (p[0], p[1]), radius, 1, -1, cv2.LINE_8, _SHIFT)


def empty_planes(config: FeatureConfig) -> np.ndarray:
    """(R, H, W) uint8 zeros."""
    size = config.raster_size_px
    return np.zeros((config.raster_channels, size, size), np.uint8)


def history_channel(group: int, agent_group_index: int) -> int:
    """Index of the (history group, agent group) channel."""
    return len(ROAD_GROUPS) + group * len(AGENT_GROUPS) + agent_group_index


def influencer_channel(config: FeatureConfig, group: int) -> int:
    return len(ROAD_GROUPS) + config.raster_history_groups * len(AGENT_GROUPS) + group


@dataclasses.dataclass(frozen=True, eq=False)
class RasterAgents:
    """The boxes the history channels draw: every agent over the 11 history slots, in the target agent's frame.

    Attributes (N agents):
      xy_m:        (N, 11, 2) float, box centres, metres.
      heading_rad: (N, 11) float, box headings, radians, counter-clockwise from the agent frame's +x.
      valid:       (N, 11) bool, the boxes to draw (the other entries may hold anything finite).
      size_m:      (N, 2) float, box length and width, metres.
      groups:      (N,) int, each agent's AGENT_GROUPS index (`agent_group_indices`).
    Not validated: the feature builder fills it from a validated scene, once per target agent.
    """

    xy_m: np.ndarray
    heading_rad: np.ndarray
    valid: np.ndarray
    size_m: np.ndarray
    groups: np.ndarray


def rasterize(config: FeatureConfig, road_points_local: list[np.ndarray], road_types: list[int],
              agents: RasterAgents, influencer_future_m: np.ndarray | None = None,
              influencer_valid: np.ndarray | None = None, influencer_width_m: float = 2.0) -> np.ndarray:
    """Draw one sample's raster: `scene_planes`, then (conditional) `with_influencer`.

    Args (agent frame):
      road_points_local: one (n, 2) array per road polyline, metres; road_types: their `RoadType` codes.
      agents: the agents' history boxes.
      influencer_future_m: (T_f, 2) and influencer_valid (T_f,), only with a conditional config.
    Returns (R, H, W) uint8 in {0, 1} (4x smaller to keep; `collate` turns it into float32).
    """
    scene = scene_planes(config, road_points_local, road_types, agents)  # (R_scene, H, W)
    return with_influencer(scene, config, influencer_future_m, influencer_valid, influencer_width_m)


def scene_channels(config: FeatureConfig) -> int:
    """R_scene: the road and history channels (every channel but the influencer's)."""
    return len(ROAD_GROUPS) + config.raster_history_groups * len(AGENT_GROUPS)


def scene_planes(config: FeatureConfig, road_points_local: list[np.ndarray], road_types: list[int],
                 agents: RasterAgents) -> np.ndarray:
    """The road and history channels, (R_scene, H, W) uint8 (arguments as `rasterize`): what the
    conditional and the unconditional raster of one target agent share."""
    size = config.raster_size_px
    planes = np.zeros((scene_channels(config), size, size), np.uint8)  # (R_scene, H, W)
    draw_road(planes, road_points_local, road_types, config)
    draw_history(planes, agents, config)
    return planes  # (R_scene, H, W) uint8


def draw_history(planes: np.ndarray, agents: RasterAgents, config: FeatureConfig) -> None:
    """Draw the agents' valid boxes into their history channels of planes (uint8, in place)."""
    N = len(agents.groups)
    if N and agents.valid.any():
        xy, size = agents.xy_m, agents.size_m
        corners = box_corners(xy[..., 0], xy[..., 1], agents.heading_rad,
                              size[:, None, 0], size[:, None, 1])  # (N, 11, 4, 2)
        pixels = _fixed(to_pixels(corners, config))  # (N, 11, 4, 2) fixed-point (col, row)
        slot_group = _slot_groups(config.raster_history_groups)  # (11,) history slot -> channel group
        agent_index, slot = np.nonzero(agents.valid)  # (k,) each: every valid box
        channels = (len(ROAD_GROUPS) + slot_group[slot] * len(AGENT_GROUPS)
                    + np.asarray(agents.groups)[agent_index])  # (k,) = history_channel(group, agent group)
        # one call per box: fillPoly on a list would XOR overlapping boxes (filling is idempotent, so
        # the drawing order does not matter)
        for box, channel in zip(pixels[agent_index, slot], channels.tolist()):
            cv2.fillConvexPoly(planes[channel], box, 1, cv2.LINE_8, _SHIFT)


SIGNAL_DISC_RADIUS_M = 2.0  # a red or amber signal's stop point is drawn as a disc of this radius


def signal_channel(config: FeatureConfig) -> int:
    """Index of the signal channel (the last; only with `signal_raster`)."""
    return config.raster_channels - 1


def draw_signals(planes: np.ndarray, stop_points_m: np.ndarray, config: FeatureConfig) -> None:
    """Discs at the (K, 2) agent-frame stop points of the signals that are red or amber now, into the signal
    channel of planes ((R, H, W) uint8, in place)."""
    if not len(stop_points_m):
        return
    radius = _disc_radius(SIGNAL_DISC_RADIUS_M, config)
    pixels, inside = _disc_pixels(stop_points_m, radius, config)  # (K, 2), (K,)
    plane = planes[signal_channel(config)]
    for p in pixels[inside].tolist():
        cv2.circle(plane, (p[0], p[1]), radius, 1, -1, cv2.LINE_8, _SHIFT)


def with_influencer(scene: np.ndarray, config: FeatureConfig, influencer_future_m: np.ndarray | None = None,
                    influencer_valid: np.ndarray | None = None, influencer_width_m: float = 2.0) -> np.ndarray:
    """The full (R, H, W) raster: a copy of `scene` ((R_scene, H, W), left as it is) with, when the config
    is conditional, the influencer channels after it (discs at the future positions, if given), and, with
    `signal_raster`, an empty signal channel last (`draw_signals` fills it)."""
    if not config.conditional and not config.signal_raster:
        return scene.copy()
    planes = empty_planes(config)  # (R, H, W) uint8
    planes[:len(scene)] = scene
    if not config.conditional:
        return planes
    if influencer_future_m is not None:
        radius = _disc_radius(influencer_width_m / 2.0, config)
        pixels, inside = _disc_pixels(influencer_future_m, radius, config)  # (T_f, 2), (T_f,)
        if influencer_valid is not None:
            inside &= influencer_valid
        for g, steps in enumerate(influencer_step_groups(config)):
            plane = planes[influencer_channel(config, g)]
            for p in pixels[steps[inside[steps]]].tolist():
                cv2.circle(plane, (p[0], p[1]), radius, 1, -1, cv2.LINE_8, _SHIFT)
    return planes  # (R, H, W) uint8
