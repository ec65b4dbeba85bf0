"""The feature builder: one Scenario window + a target agent -> one agent-centric `AgentSample`.

Two entry points share it: dataset scenes (`training.py` makes the relation / marginal / conditional
samples) and the live simulator (`window.py` turns recent simulator states into the same Scenario window).
`collate` pads samples into the `FeatureBatch` the models read. `prepare_sample` builds everything but the
influencer-future conditioning once (`SampleBase`), so that one target agent's relation sample and its
conditional sample, which share it, cost one build of the geometry (`build_sample` is the two in a row).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from m2i_sim.arrays import check_array, check_finite
from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.features import raster as raster_lib
from m2i_sim.features.batch import NUM_PAIR_FEATURES, FeatureBatch
from m2i_sim.features.config import NUM_HISTORY_STEPS, FeatureConfig
from m2i_sim.features.frame import AgentFrame
from m2i_sim.features.goals import goal_candidates, nearest_goal
from m2i_sim.features.pair_geometry import pair_features
from m2i_sim.features.vectors import (NUM_CHANNELS, ROLE_CONTEXT, ROLE_OTHER, ROLE_TARGET, agent_polylines,
                                      influencer_future_polyline, road_pieces, road_polylines)
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, RED_SIGNAL_STATES, Scenario

POLYLINE_ROAD = -1  # `AgentSample.polyline_agent` of a road polyline
POLYLINE_INFLUENCER_FUTURE = -2  # ... of the influencer-future polyline


@dataclasses.dataclass(frozen=True, eq=False)
class AgentSample:
    """One unpadded agent-centric sample (P_s <= P polylines, G_s <= G goals), in the agent's frame.

    Attributes:
      vectors:        (P_s, V, C) float32; polyline 0 is the target agent's history.
      vector_mask:    (P_s, V) bool.
      polyline_agent: (P_s,) int, the agent index of each agent polyline, POLYLINE_ROAD or POLYLINE_INFLUENCER_FUTURE.
      raster:         (R, H, W) uint8 in {0, 1} (collate makes it float32).
      goals_m:        (G_s, 2) float32, nearest first.
      speed_mps:      target agent's speed now.
      future_m:       (T_f, 2) float32 ground-truth future of the target (zeros where not valid / unknown).
      future_valid:   (T_f,) bool.
      goal_target:    index into goals_m of the candidate nearest the last valid future position, or -1.
      relation_label: `RelationLabel` of (agent, other) when known, else -1.
      influencer_future_m: (T_f, 2) float32, the conditioning future in this frame (zeros if none / invalid).
      has_influencer: whether the sample is conditioned.
      frame:          the `AgentFrame` (to map predictions back into the scene).
      scenario_id, agent, other: where the sample came from.
      pair_features:  (F,) float32 `pair_geometry.pair_features(scene, agent, other)` when the config has
                      `relation_pair_features` and the sample an `other`, else None (collate: zeros).
      other_future_m: (T_f, 2) float32 ground-truth future of `other` in this frame (zeros where not valid) when
                      the config has `relation_other_future` and the sample an `other`, else None: a target of
                      the relation model's auxiliary head, never an input.
      other_future_valid: (T_f,) bool, with `other_future_m`.
    """

    vectors: np.ndarray
    vector_mask: np.ndarray
    polyline_agent: np.ndarray
    raster: np.ndarray
    goals_m: np.ndarray
    speed_mps: float
    future_m: np.ndarray
    future_valid: np.ndarray
    goal_target: int
    relation_label: int
    influencer_future_m: np.ndarray
    has_influencer: bool
    frame: AgentFrame
    scenario_id: str
    agent: int
    other: int | None
    pair_features: np.ndarray | None = None
    other_future_m: np.ndarray | None = None
    other_future_valid: np.ndarray | None = None


def _check_index(name: str, value: object, num_agents: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ScenarioError(f"{name}: expected an agent index (int), got {type(value).__name__}")
    if not 0 <= int(value) < num_agents:
        raise ScenarioError(f"{name}: agent index {int(value)} out of range for {num_agents} agents")
    return int(value)


def _check_influencer(future: object, valid: object) -> tuple[np.ndarray, np.ndarray]:
    """The influencer's future: (T_f, 2) numeric numpy positions, finite where `valid` ((T_f,) bool numpy,
    None: every step) holds -> float64 positions with 0 at invalid steps, and the mask."""
    future = check_array("influencer_future_xy_m", future, (NUM_FUTURE_STEPS, 2), kinds="fiu",
                         require_ndarray=True, finite=False, error=ScenarioError)  # (T_f, 2)
    if valid is None:
        valid = np.ones(NUM_FUTURE_STEPS, bool)
    valid = check_array("influencer_future_valid", valid, (NUM_FUTURE_STEPS,), kinds="b", require_ndarray=True,
                        error=ScenarioError)  # (T_f,)
    check_finite("influencer_future_xy_m", future, where=valid, error=ScenarioError)
    return np.where(valid[:, None], future, 0.0).astype(np.float64), valid


def _road_in_reach(scene: Scenario, frame: AgentFrame, reach_m: float) -> tuple[list[np.ndarray], list[int]]:
    """Road polylines (agent frame) that may come within reach_m: a cheap conservative filter.

    A segment's closest point to the origin is within half its length of one of its ends, so a polyline
    whose nearest vertex is farther than reach_m + (longest segment) / 2 cannot reach.
    """
    road = scene.road
    if road.num_polylines == 0:
        return [], []
    points = frame.points_to_local(road.points_m)  # (N, 2)
    starts = road.polyline_start
    dist = np.hypot(points[:, 0], points[:, 1])  # (N,)
    seg = np.concatenate([np.hypot(*np.diff(points, axis=0).T), [0.0]])  # (N,): segment from point i to i+1
    seg[starts[1:] - 1] = 0.0  # no segment across polyline boundaries
    min_dist = np.minimum.reduceat(dist, starts[:-1])  # (L,)
    max_seg = np.maximum.reduceat(seg, starts[:-1])  # (L,)
    near = np.flatnonzero(min_dist - max_seg / 2.0 <= reach_m)
    return ([points[starts[i]:starts[i + 1]] for i in near], [int(road.polyline_type[i]) for i in near])


def build_sample(scene: Scenario, agent: int, config: FeatureConfig, *,
                 influencer_future_xy_m: np.ndarray | None = None,
                 influencer_future_valid: np.ndarray | None = None,
                 other: int | None = None) -> AgentSample:
    """Features of `agent` at the scene's current step.

    Args:
      scene: a dataset scene or a live window (`window.window_from_states`); only steps up to
        current_index are read for inputs, later steps (when present) become the ground truth.
      agent: the target agent's index; it must be valid now.
      config: sizes; `config.conditional` must be True to pass an influencer future.
      influencer_future_xy_m: (80, 2) the influencer's future positions in the SCENE frame (teacher forcing
        or a marginal prediction), steps current+1 .. current+80.
      influencer_future_valid: (80,) bool, default all True; invalid steps are ignored (may hold NaN).
      other: the other interacting agent (its role in vectors and raster, and the pair for relation_label);
        with an influencer future, it is taken to be the influencer (its size and type label the future).
    """
    return prepare_sample(scene, agent, config, other=other).sample(
        config, influencer_future_xy_m=influencer_future_xy_m, influencer_future_valid=influencer_future_valid)


def _base_config(config: FeatureConfig) -> FeatureConfig:
    """`config` without what `SampleBase.sample` adds (conditioning, pair features, the other's future)."""
    if not config.conditional and not config.relation_pair_features and not config.relation_other_future:
        return config
    return dataclasses.replace(config, conditional=False, relation_pair_features=False, relation_other_future=False)


@dataclasses.dataclass(frozen=True, eq=False)
class SampleBase:
    """Everything of an `AgentSample` of (scene, agent, other) but the influencer-future conditioning.

    `prepare_sample` makes it; `sample` finishes it, for its own config or for the same config with
    `conditional`, `relation_pair_features` or `relation_other_future` set (the relation and the conditional
    model of M2I read the same target agent of the same window, so a closed-loop replan builds the geometry
    once for both).
    Arrays are read, never written, by `sample`.
    """

    config: FeatureConfig  # none of what `sample` adds: `sample` accepts it or it with those set
    scene: Scenario
    agent: int
    other: int | None
    frame: AgentFrame
    pair_vectors: np.ndarray  # (P_0, V, C): the target's history polyline, then the other agent's (if kept)
    pair_mask: np.ndarray  # (P_0, V)
    pair_owners: tuple[int, ...]  # (P_0,) agent indices
    context_vectors: np.ndarray  # (A_c, V, C) context agents within the radius, nearest first (all of them)
    context_mask: np.ndarray  # (A_c, V)
    context_owners: np.ndarray  # (A_c,) agent indices
    road_vectors: np.ndarray  # (L_r, V, C) road pieces, nearest first (all of them)
    road_mask: np.ndarray  # (L_r, V)
    scene_raster: np.ndarray  # (R_scene, H, W) uint8: road and history channels
    red_signals_m: np.ndarray  # (K, 2) agent-frame stop points of the signals red or amber now (signal_raster)
    goals_m: np.ndarray  # (G_s, 2)
    future_m: np.ndarray  # (T_f, 2) float32
    future_valid: np.ndarray  # (T_f,)
    goal_target: int

    def fits(self, config: FeatureConfig) -> bool:
        """Whether `sample` can finish this base for `config` (the same sizes, conditional or not, with
        pair features or the other's future or not)."""
        return _base_config(config) == self.config

    def sample(self, config: FeatureConfig, *, influencer_future_xy_m: np.ndarray | None = None,
               influencer_future_valid: np.ndarray | None = None) -> AgentSample:
        """The `AgentSample` for `config` (arguments as `build_sample`)."""
        if not self.fits(config):
            raise SpecError(f"config: this sample base was prepared for {self.config}, which differs from "
                            f"{config} in more than `conditional`, `relation_pair_features` and "
                            f"`relation_other_future`")
        has_influencer = influencer_future_xy_m is not None
        if has_influencer and not config.conditional:
            raise ScenarioError("influencer_future_xy_m: given, but FeatureConfig.conditional is False")
        if influencer_future_valid is not None and not has_influencer:
            raise ScenarioError("influencer_future_valid: given without influencer_future_xy_m")
        tracks, other = self.scene.tracks, self.other
        # polylines in this order: target, other, influencer future, context agents (nearest first, at most
        # half of what is left of P, so a crowded scene still leaves room for the road), road (nearest first)
        vector_blocks, mask_blocks = [self.pair_vectors], [self.pair_mask]
        owners = list(self.pair_owners)
        influencer_local = np.zeros((NUM_FUTURE_STEPS, 2))
        influencer_valid = None
        if has_influencer:
            future, influencer_valid = _check_influencer(influencer_future_xy_m, influencer_future_valid)
            influencer_local = np.where(influencer_valid[:, None], self.frame.points_to_local(future), 0.0)  # (80, 2)
            size = (float(tracks.length_m[other]), float(tracks.width_m[other])) if other is not None else (0.0, 0.0)
            line = influencer_future_polyline(influencer_local, influencer_valid, config, float(self.scene.dt_s),
                                              *size, agent_type=None if other is None else int(tracks.agent_type[other]))
            if line is not None:
                vector_blocks.append(line.vectors[None])
                mask_blocks.append(line.mask[None])
                owners.append(POLYLINE_INFLUENCER_FUTURE)
        num_context = max((config.max_polylines - len(owners)) // 2, 0)
        vector_blocks.append(self.context_vectors[:num_context])
        mask_blocks.append(self.context_mask[:num_context])
        owners += self.context_owners[:num_context].tolist()
        num_road = max(config.max_polylines - len(owners), 0)
        vectors = np.concatenate(vector_blocks + [self.road_vectors[:num_road]])[: config.max_polylines]  # (P_s, V, C)
        vector_mask = np.concatenate(mask_blocks + [self.road_mask[:num_road]])[: config.max_polylines]  # (P_s, V)
        owners = (owners + [POLYLINE_ROAD] * min(num_road, len(self.road_vectors)))[: config.max_polylines]
        raster = raster_lib.with_influencer(
            self.scene_raster, config, influencer_local if has_influencer else None, influencer_valid,
            float(tracks.width_m[other]) if other is not None else 2.0)  # (R, H, W)
        if config.signal_raster:
            raster_lib.draw_signals(raster, self.red_signals_m, config)
        now = int(self.scene.current_index)
        pair = None
        if config.relation_pair_features and other is not None:  # the same call for dataset and live windows
            pair = pair_features(self.scene, self.agent, other).astype(np.float32)  # (F,)
        other_future = other_valid = None
        if config.relation_other_future and other is not None:
            other_future, other_valid = _future_in_frame(self.scene, other, self.frame)  # (80, 2), (80,)
        return AgentSample(
            vectors=vectors, vector_mask=vector_mask, polyline_agent=np.asarray(owners, np.int64), raster=raster,
            goals_m=self.goals_m, speed_mps=float(tracks.speed_mps[self.agent, now]), future_m=self.future_m,
            future_valid=self.future_valid, goal_target=self.goal_target,
            relation_label=_relation_label(self.scene, self.agent, other),
            influencer_future_m=influencer_local.astype(np.float32), has_influencer=has_influencer, frame=self.frame,
            scenario_id=self.scene.scenario_id, agent=self.agent, other=other, pair_features=pair,
            other_future_m=other_future, other_future_valid=other_valid)


def prepare_sample(scene: Scenario, agent: int, config: FeatureConfig, *, other: int | None = None) -> SampleBase:
    """The conditioning-free part of `build_sample(scene, agent, config, other=other)` (arguments as there)."""
    tracks = scene.tracks
    num_agents = tracks.num_agents
    agent = _check_index("agent", agent, num_agents)
    if other is not None:
        other = _check_index("other", other, num_agents)
        if other == agent:
            raise ScenarioError(f"other: must differ from agent, both are {agent}")
    config = _base_config(config)
    now = int(scene.current_index)
    if not tracks.valid[agent, now]:
        raise ScenarioError(f"agent: agent {agent} is not valid at the current step {now}")
    frame = AgentFrame.of(tracks.x_m[agent, now], tracks.y_m[agent, now], tracks.heading_rad[agent, now])
    history = np.arange(now - NUM_HISTORY_STEPS + 1, now + 1)  # (11,) scene steps
    history = np.where(history >= 0, history, -1)
    dt_s = float(scene.dt_s)

    # --- agent polylines: the pair first, then context agents within the radius, nearest first
    first = [agent] + ([other] if other is not None else [])
    candidates = np.array(first + [a for a in range(num_agents) if a not in first], np.int64)  # (A,)
    roles = np.full(num_agents, ROLE_CONTEXT, np.int64)
    roles[: len(first)] = [ROLE_TARGET, ROLE_OTHER][: len(first)]
    agent_vectors, agent_mask, agent_dist, has_line = agent_polylines(
        tracks, candidates, history, frame, roles, config, dt_s)  # (A, V, C), (A, V), (A,), (A,); target has one
    keep = has_line & ((roles != ROLE_CONTEXT) | (agent_dist <= config.radius_m))  # (A,)
    # the pair keeps its slots (polyline 0 the target, 1 the other agent, then the other's plan), which the
    # relation heads read by position: an other agent without a history line (a WOMD agent that has only just
    # appeared) gets a fully masked polyline there, which the encoder embeds as zeros
    rows = list(range(len(first)))
    context = np.flatnonzero(keep & (roles == ROLE_CONTEXT))
    context = context[np.lexsort((candidates[context], agent_dist[context]))]  # nearest first, then by index

    # --- road
    raster_reach_m = config.raster_size_px * config.raster_resolution_m / np.sqrt(2.0)  # half diagonal
    road_points, road_types = _road_in_reach(scene, frame, raster_reach_m)  # for the raster only
    road_vectors, road_mask, road_dist = road_polylines(road_pieces(scene.road, config.road_vector_length_m),
                                                        frame, config)  # (L_r, V, C), (L_r, V), (L_r,)
    order = np.argsort(road_dist, kind="stable")  # nearest first

    # --- raster (road and history; the influencer channels are the sample's)
    steps = np.where(history >= 0, history, 0)
    exists = history >= 0
    xy_hist = frame.points_to_local(np.stack([tracks.x_m[:, steps], tracks.y_m[:, steps]], -1))  # (A, 11, 2)
    heading_hist = frame.headings_to_local(tracks.heading_rad[:, steps])  # (A, 11)
    valid_hist = tracks.valid[:, steps] & exists[None]  # (A, 11)
    groups = raster_lib.agent_group_indices(tracks.agent_type, agent, other)  # (A,)
    sizes = np.stack([tracks.length_m, tracks.width_m], -1)  # (A, 2)
    raster_agents = raster_lib.RasterAgents(xy_m=xy_hist, heading_rad=heading_hist, valid=valid_hist, size_m=sizes,
                                            groups=groups)
    scene_raster = raster_lib.scene_planes(config, road_points, road_types, raster_agents)  # (R_scene, H, W)

    # --- goals and ground truth
    goals = goal_candidates(scene.road, frame, config)  # (G_s, 2)
    future, future_valid = _future_in_frame(scene, agent, frame)  # (80, 2), (80,)
    goal_target = nearest_goal(goals, future[np.flatnonzero(future_valid)[-1]]) if future_valid.any() else -1

    return SampleBase(
        config=config, scene=scene, agent=agent, other=other, frame=frame,
        pair_vectors=agent_vectors[rows], pair_mask=agent_mask[rows], pair_owners=tuple(candidates[rows].tolist()),
        context_vectors=agent_vectors[context], context_mask=agent_mask[context], context_owners=candidates[context],
        road_vectors=road_vectors[order], road_mask=road_mask[order], scene_raster=scene_raster,
        red_signals_m=_red_signals(scene, frame) if config.signal_raster else np.zeros((0, 2)),
        goals_m=goals, future_m=future, future_valid=future_valid, goal_target=goal_target)


def _red_signals(scene: Scenario, frame: AgentFrame) -> np.ndarray:
    """(K, 2) the stop points, in `frame`, of the scene's signals that are red or amber at its current step."""
    lights = scene.traffic_lights
    if lights is None:
        return np.zeros((0, 2))
    red = np.isin(lights.state[int(scene.current_index)], RED_SIGNAL_STATES)  # (S,)
    return frame.points_to_local(lights.stop_point_m[red].astype(np.float64))


def _future_in_frame(scene: Scenario, agent: int, frame: AgentFrame) -> tuple[np.ndarray, np.ndarray]:
    """The agent's ground-truth future (steps current+1 .. current+80) in `frame` -> ((80, 2) float32, zeros
    where not valid; (80,) bool valid)."""
    tracks, now = scene.tracks, int(scene.current_index)
    future_steps = np.arange(now + 1, now + 1 + NUM_FUTURE_STEPS)  # (80,)
    in_scene = future_steps < tracks.num_steps
    fs = np.where(in_scene, future_steps, 0)
    valid = in_scene & tracks.valid[agent, fs]  # (80,)
    future = frame.points_to_local(np.stack([tracks.x_m[agent, fs], tracks.y_m[agent, fs]], -1))  # (80, 2)
    return np.where(valid[:, None], future, 0.0).astype(np.float32), valid


def _relation_label(scene: Scenario, agent: int, other: int | None) -> int:
    if other is None or scene.relation is None or {agent, other} != set(scene.interacting.tolist()):
        return -1
    return int(scene.relation.label_for(agent, other))


def collate(samples: Sequence[AgentSample], config: FeatureConfig) -> FeatureBatch:
    """Pad samples to (P, V, G) of `config` and stack them into a `FeatureBatch`."""
    if not samples:
        raise SpecError("samples: cannot collate an empty list")
    B, P, V, G = len(samples), config.max_polylines, config.max_vectors, config.max_goals
    size = config.raster_size_px
    raster_shape = (config.raster_channels, size, size)
    vectors = np.zeros((B, P, V, NUM_CHANNELS), np.float32)
    vector_mask = np.zeros((B, P, V), bool)
    goals = np.zeros((B, G, 2), np.float32)
    goal_mask = np.zeros((B, G), bool)
    raster = np.zeros((B, *raster_shape), np.float32)
    pair = np.zeros((B, NUM_PAIR_FEATURES), np.float32)
    other_future = np.zeros((B, NUM_FUTURE_STEPS, 2), np.float32)
    other_valid = np.zeros((B, NUM_FUTURE_STEPS), bool)
    for b, s in enumerate(samples):
        p, v = s.vectors.shape[:2]
        if p > P or v != V or s.raster.shape != raster_shape or len(s.goals_m) > G:
            raise SpecError(f"samples[{b}]: built with another FeatureConfig (vectors {s.vectors.shape}, "
                            f"raster {s.raster.shape}, goals {s.goals_m.shape}) than "
                            f"(P={P}, V={V}, R,H,W={raster_shape}, G={G})")
        vectors[b, :p] = s.vectors
        vector_mask[b, :p] = s.vector_mask
        raster[b] = s.raster
        goals[b, : len(s.goals_m)] = s.goals_m
        goal_mask[b, : len(s.goals_m)] = True
        if config.relation_pair_features and s.pair_features is not None:
            if s.pair_features.shape != (NUM_PAIR_FEATURES,):
                raise SpecError(f"samples[{b}].pair_features: expected shape ({NUM_PAIR_FEATURES},), "
                                f"got {s.pair_features.shape}")
            pair[b] = s.pair_features
        if config.relation_other_future and s.other_future_m is not None:
            other_future[b] = s.other_future_m
            other_valid[b] = s.other_future_valid
    return FeatureBatch(
        vectors=vectors,  # (B, P, V, C)
        vector_mask=vector_mask,  # (B, P, V)
        polyline_mask=vector_mask.any(-1),  # (B, P)
        raster=raster,  # (B, R, H, W)
        goals_m=goals,  # (B, G, 2)
        goal_mask=goal_mask,  # (B, G)
        speed_mps=np.array([s.speed_mps for s in samples], np.float32),  # (B,)
        future_m=np.stack([s.future_m for s in samples]),  # (B, T_f, 2)
        future_valid=np.stack([s.future_valid for s in samples]),  # (B, T_f)
        goal_target=np.array([s.goal_target for s in samples], np.int64),  # (B,)
        relation_label=np.array([s.relation_label for s in samples], np.int64),  # (B,)
        influencer_future_m=np.stack([s.influencer_future_m for s in samples]),  # (B, T_f, 2)
        has_influencer=np.array([s.has_influencer for s in samples], bool),  # (B,)
        pair_features=pair,  # (B, F)
        other_future_m=other_future,  # (B, T_f, 2)
        other_future_valid=other_valid,  # (B, T_f)
    )
