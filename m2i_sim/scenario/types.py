"""The scene data model: frozen dataclasses of numpy arrays, validated on construction.

Every layer above reads scenes through these types. Shapes use A = agents, T = time steps,
P = map points, L = map polylines, S = traffic-signal lanes.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np

from m2i_sim.arrays import check_array
from m2i_sim.errors import ScenarioError, fail

DT_S = 0.1  # WOMD and our synthetic scenes: 10 Hz
CURRENT_INDEX = 10  # 11 history steps (0..10), the last one is "now"
NUM_FUTURE_STEPS = 80  # 8 s of future
NUM_STEPS = CURRENT_INDEX + 1 + NUM_FUTURE_STEPS  # 91
# The kinematic limit on |acceleration| (Waymax's KinematicsInfeasibilityMetric): the synthetic
# generator rejects scenes beyond it, perturbations refuse plans beyond it, compliance flags rollouts.
ACCEL_LIMIT_MPS2 = 10.4


class AgentType(enum.IntEnum):
    """Object types, numbered as in WOMD's `Track.object_type`."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class RoadType(enum.IntEnum):
    """Kinds of map polyline."""

    LANE_CENTER = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    STOP_SIGN = 4
    CROSSWALK = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7


class RelationLabel(enum.IntEnum):
    """The relation of an ordered interacting pair (first, second), as the relation head predicts it.

    The paper's PASS / YIELD / NONE seen from the first agent: PASS means the first agent
    influences, YIELD means the second does.
    """

    FIRST_INFLUENCES = 0
    SECOND_INFLUENCES = 1
    NONE = 2


def _check_array(field: str, value: Any, shape: tuple[int | None, ...], kinds: str) -> np.ndarray:
    """`check_array` as the scene types use it: a numpy array (never converted or copied) of `shape`
    (`None` matches any length) with dtype kind in `kinds` ('f' float, 'i' int, 'u' unsigned, 'b'
    bool); float arrays finite everywhere."""
    return check_array(field, value, shape, kinds=kinds, require_ndarray=True,
                       expected_dtype=f"dtype kind in {kinds!r}", error=ScenarioError)


# The agent state, named once: `Tracks` holds these fields, the dataset shards and the rollout files
# store them under these names. (A, T) float per step, the (A, T) validity mask, then (A,) per agent.
MOTION_FIELDS = ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps")
STATE_FIELDS = (*MOTION_FIELDS, "valid")
SIZE_FIELDS = ("length_m", "width_m")
AGENT_FIELDS = (*SIZE_FIELDS, "agent_type", "track_id")


@dataclasses.dataclass(frozen=True, eq=False)
class Tracks:
    """Agent states over time: the one (A, T) agent-state type of the project.

    Scenes, the closed loop's live buffers, what a policy observes and a finished rollout all hold a
    `Tracks`; the cheap views (`upto`, `window`, `since`) slice its steps without copying (numpy
    views of the same buffers) and without validating again (the parent was validated).

    Attributes:
      x_m, y_m:      (A, T) float, centre position in the scene frame, metres.
      heading_rad:   (A, T) float, yaw of the box, radians, counter-clockwise from +x.
      vx_mps, vy_mps:(A, T) float, velocity in the scene frame, m/s.
      valid:         (A, T) bool, whether the state was observed; invalid entries hold
                     finite filler values and must be masked by consumers.
      length_m, width_m: (A,) float, box size, metres (> 0).
      agent_type:    (A,) int, `AgentType` values.
      track_id:      (A,) int, identifiers unique within the scene.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    vx_mps: np.ndarray
    vy_mps: np.ndarray
    valid: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    agent_type: np.ndarray
    track_id: np.ndarray

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def _unchecked(cls, fields: dict[str, np.ndarray]) -> Tracks:
        """Tracks of arrays known to be valid (views of a validated parent), without `__post_init__`."""
        tracks = object.__new__(cls)
        for name, value in fields.items():
            object.__setattr__(tracks, name, value)
        return tracks

    def _steps(self, cut: slice) -> Tracks:
        """The steps `cut` (a slice with step 1) of every agent: views, no copy, no validation."""
        fields = {name: getattr(self, name)[:, cut] for name in STATE_FIELDS}
        fields.update((name, getattr(self, name)) for name in AGENT_FIELDS)
        return Tracks._unchecked(fields)

    def upto(self, step: int) -> Tracks:
        """Steps 0 .. `step` (inclusive, clipped to the last step): what has happened by `step`."""
        if step < 0:
            raise ScenarioError(f"Tracks.upto: step must be >= 0, got {step}")
        return self._steps(slice(0, step + 1))

    def window(self, num_steps: int) -> Tracks:
        """The last `num_steps` steps (all of them when there are fewer)."""
        if num_steps < 1:
            raise ScenarioError(f"Tracks.window: num_steps must be >= 1, got {num_steps}")
        return self._steps(slice(max(self.num_steps - num_steps, 0), self.num_steps))

    def since(self, step: int) -> Tracks:
        """Steps `step` .. T - 1 (e.g. a rollout's closed-loop part, from "now" on)."""
        if step < 0:
            raise ScenarioError(f"Tracks.since: step must be >= 0, got {step}")
        return self._steps(slice(step, self.num_steps))

    @property
    def num_agents(self) -> int:
        return int(self.x_m.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x_m.shape[1])

    @property
    def xy_m(self) -> np.ndarray:
        """(A, T, 2) positions (a new array)."""
        return np.stack([self.x_m, self.y_m], axis=-1)

    @property
    def velocity_mps(self) -> np.ndarray:
        """(A, T, 2) velocities (a new array)."""
        return np.stack([self.vx_mps, self.vy_mps], axis=-1)

    @property
    def speed_mps(self) -> np.ndarray:
        """(A, T) speed."""
        return np.hypot(self.vx_mps, self.vy_mps)

    def validate(self) -> None:
        if not isinstance(self.x_m, np.ndarray) or self.x_m.ndim != 2:
            fail("Tracks.x_m", "expected a 2-D (A, T) numpy array", error=ScenarioError)
        num_agents, num_steps = self.x_m.shape
        for name in MOTION_FIELDS:
            _check_array(f"Tracks.{name}", getattr(self, name), (num_agents, num_steps), "f")
        _check_array("Tracks.valid", self.valid, (num_agents, num_steps), "b")
        for name in SIZE_FIELDS:
            value = _check_array(f"Tracks.{name}", getattr(self, name), (num_agents,), "f")
            if (value <= 0).any():
                fail(f"Tracks.{name}",
                     f"sizes must be positive, agent {int(np.argmax(value <= 0))} has {value[value <= 0][0]}",
                     error=ScenarioError)
        kinds = _check_array("Tracks.agent_type", self.agent_type, (num_agents,), "iu")
        if kinds.size and (kinds.min() < 0 or kinds.max() > max(AgentType)):
            fail("Tracks.agent_type", f"values must be AgentType codes 0..{int(max(AgentType))}", error=ScenarioError)
        ids = _check_array("Tracks.track_id", self.track_id, (num_agents,), "iu")
        if len(np.unique(ids)) != num_agents:
            fail("Tracks.track_id", "identifiers must be unique within the scene", error=ScenarioError)


@dataclasses.dataclass(frozen=True, eq=False)
class RoadMap:
    """Map polylines, stored flat.

    Attributes:
      points_m:        (P, 2) float, all polyline vertices, metres.
      polyline_start:  (L + 1,) int, polyline l is points_m[polyline_start[l]:polyline_start[l + 1]].
      polyline_type:   (L,) int, `RoadType` values.
      polyline_id:     (L,) int, map feature identifiers, unique.
      lane_successors: (E, 2) int, optional lane connectivity as (from id, to id) pairs.
    """

    points_m: np.ndarray
    polyline_start: np.ndarray
    polyline_type: np.ndarray
    polyline_id: np.ndarray
    lane_successors: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int64))

    def __post_init__(self) -> None:
        self.validate()

    @property
    def num_polylines(self) -> int:
        return int(self.polyline_type.shape[0])

    def polyline(self, index: int) -> np.ndarray:
        """(n, 2) vertices of polyline `index`."""
        return self.points_m[self.polyline_start[index] : self.polyline_start[index + 1]]

    def polylines_of_type(self, road_type: RoadType) -> list[np.ndarray]:
        return [self.polyline(i) for i in np.flatnonzero(self.polyline_type == road_type)]

    def validate(self) -> None:
        points = _check_array("RoadMap.points_m", self.points_m, (None, 2), "f")
        types = _check_array("RoadMap.polyline_type", self.polyline_type, (None,), "iu")
        num_lines = types.shape[0]
        starts = _check_array("RoadMap.polyline_start", self.polyline_start, (num_lines + 1,), "iu")
        if starts[0] != 0 or starts[-1] != points.shape[0] or (np.diff(starts) < 1).any():
            fail("RoadMap.polyline_start", "offsets must start at 0, end at len(points_m) and strictly increase",
                 error=ScenarioError)
        ids = _check_array("RoadMap.polyline_id", self.polyline_id, (num_lines,), "iu")
        if len(np.unique(ids)) != num_lines:
            fail("RoadMap.polyline_id", "identifiers must be unique", error=ScenarioError)
        if num_lines and (types.min() < min(RoadType) or types.max() > max(RoadType)):
            fail("RoadMap.polyline_type", f"values must be RoadType codes {int(min(RoadType))}..{int(max(RoadType))}",
                 error=ScenarioError)
        _check_array("RoadMap.lane_successors", self.lane_successors, (None, 2), "iu")

    @staticmethod
    def from_polylines(polylines: list[np.ndarray], types: list[RoadType], ids: list[int] | None = None,
                       lane_successors: np.ndarray | None = None) -> RoadMap:
        """Build a map from a list of (n_l, 2) vertex arrays."""
        if len(polylines) != len(types):
            raise ScenarioError(f"RoadMap.polyline_type: {len(types)} types for {len(polylines)} polylines")
        lengths = [len(p) for p in polylines]
        starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = (np.concatenate(polylines, axis=0) if polylines else np.zeros((0, 2))).astype(np.float32)
        return RoadMap(
            points_m=points,
            polyline_start=starts,
            polyline_type=np.asarray([int(t) for t in types], np.int8),
            polyline_id=np.asarray(ids if ids is not None else range(len(polylines)), np.int64),
            lane_successors=(np.zeros((0, 2), np.int64) if lane_successors is None
                             else np.asarray(lane_successors, np.int64).reshape(-1, 2)),
        )


# WOMD TrafficSignalLaneState codes a driver must stop for: ARROW_STOP, ARROW_CAUTION, STOP, CAUTION (the flashing
# ones are a stop sign's or a warning's, not a phase)
RED_SIGNAL_STATES = (1, 2, 4, 5)


@dataclasses.dataclass(frozen=True, eq=False)
class TrafficLights:
    """Traffic-signal states per controlled lane.

    Attributes:
      lane_id:      (S,) int, id of the controlled lane (a `RoadMap.polyline_id`).
      state:        (T, S) int, WOMD signal state codes (0 = unknown / not reported).
      stop_point_m: (S, 2) float, where the signal's stop line is.
    """

    lane_id: np.ndarray
    state: np.ndarray
    stop_point_m: np.ndarray

    def __post_init__(self) -> None:
        lanes = _check_array("TrafficLights.lane_id", self.lane_id, (None,), "iu")
        _check_array("TrafficLights.state", self.state, (None, lanes.shape[0]), "iu")
        _check_array("TrafficLights.stop_point_m", self.stop_point_m, (lanes.shape[0], 2), "f")


@dataclasses.dataclass(frozen=True)
class Relation:
    """Who influences whom: indices into the scene's agents, or both -1 when the relation is NONE."""

    influencer: int
    reactor: int

    def __post_init__(self) -> None:
        if (self.influencer < 0) != (self.reactor < 0):
            raise ScenarioError("Relation: influencer and reactor must both be set or both be -1 (NONE)")
        if self.influencer >= 0 and self.influencer == self.reactor:
            raise ScenarioError(f"Relation: agent {self.influencer} cannot influence itself")

    @staticmethod
    def none() -> Relation:
        return Relation(-1, -1)

    @property
    def is_none(self) -> bool:
        return self.influencer < 0

    def label_for(self, first: int, second: int) -> RelationLabel:
        """The `RelationLabel` of the ordered pair (first, second)."""
        if self.is_none:
            return RelationLabel.NONE
        if (self.influencer, self.reactor) == (first, second):
            return RelationLabel.FIRST_INFLUENCES
        if (self.influencer, self.reactor) == (second, first):
            return RelationLabel.SECOND_INFLUENCES
        raise ScenarioError(f"Relation: {self} does not concern the pair ({first}, {second})")

    @staticmethod
    def from_label(label: RelationLabel, first: int, second: int) -> Relation:
        if label == RelationLabel.FIRST_INFLUENCES:
            return Relation(first, second)
        if label == RelationLabel.SECOND_INFLUENCES:
            return Relation(second, first)
        return Relation.none()


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """One scene window: tracks, map, the interacting pair and (when known) their relation.

    Attributes:
      scenario_id:   unique name of the scene.
      source:        where it came from: "synthetic/<family>/<seed>" or "womd/<file>".
      tracks:        `Tracks` with T steps.
      road:          `RoadMap`.
      interacting:   (2,) int, the designated interacting pair (indices into agents).
      relation:      `Relation` of that pair, or None when unknown.
      dt_s:          step length, seconds.
      current_index: index of "now" in T; earlier steps are history, later ones future.
      tracks_to_predict: (K,) int, agent indices to predict (may be empty).
      traffic_lights: optional `TrafficLights`.
    """

    scenario_id: str
    source: str
    tracks: Tracks
    road: RoadMap
    interacting: np.ndarray
    relation: Relation | None = None
    dt_s: float = DT_S
    current_index: int = CURRENT_INDEX
    tracks_to_predict: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    traffic_lights: TrafficLights | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if not isinstance(self.tracks, Tracks):
            fail("Scenario.tracks", f"expected Tracks, got {type(self.tracks).__name__}", error=ScenarioError)
        if not isinstance(self.road, RoadMap):
            fail("Scenario.road", f"expected RoadMap, got {type(self.road).__name__}", error=ScenarioError)
        num_agents, num_steps = self.tracks.num_agents, self.tracks.num_steps
        if not (isinstance(self.dt_s, float | int) and np.isfinite(self.dt_s) and self.dt_s > 0):
            fail("Scenario.dt_s", f"must be a positive finite number of seconds, got {self.dt_s!r}",
                 error=ScenarioError)
        if not (isinstance(self.current_index, int | np.integer) and 0 <= self.current_index < num_steps):
            fail("Scenario.current_index", f"must be an index into the {num_steps} steps, got {self.current_index!r}",
                 error=ScenarioError)
        pair = _check_array("Scenario.interacting", self.interacting, (2,), "iu")
        if pair.min() < 0 or pair.max() >= num_agents or pair[0] == pair[1]:
            fail("Scenario.interacting", f"must be two distinct agent indices below {num_agents}, got {pair.tolist()}",
                 error=ScenarioError)
        if self.relation is not None:
            if not isinstance(self.relation, Relation):
                fail("Scenario.relation", f"expected Relation or None, got {type(self.relation).__name__}",
                     error=ScenarioError)
            if not self.relation.is_none and {self.relation.influencer, self.relation.reactor} != set(pair.tolist()):
                fail("Scenario.relation", f"{self.relation} does not match the interacting pair {pair.tolist()}",
                     error=ScenarioError)
        predict = _check_array("Scenario.tracks_to_predict", self.tracks_to_predict, (None,), "iu")
        if predict.size and (predict.min() < 0 or predict.max() >= num_agents):
            fail("Scenario.tracks_to_predict", f"indices must be below {num_agents}", error=ScenarioError)
        if self.traffic_lights is not None and self.traffic_lights.state.shape[0] != num_steps:
            fail("Scenario.traffic_lights.state",
                 f"expected {num_steps} steps, got {self.traffic_lights.state.shape[0]}", error=ScenarioError)

    @property
    def relation_label(self) -> RelationLabel | None:
        """The label of the ordered pair `interacting`, or None when the relation is unknown."""
        if self.relation is None:
            return None
        return self.relation.label_for(int(self.interacting[0]), int(self.interacting[1]))

    @property
    def family(self) -> str:
        """The synthetic family ("intersection", ...) or "womd"."""
        parts = self.source.split("/")
        return parts[1] if parts[0] == "synthetic" and len(parts) > 1 else parts[0]

    def as_dict(self) -> dict[str, Any]:
        """Plain numpy values for tools outside the project (keys as documented in the README)."""
        relation = self.relation if self.relation is not None else Relation.none()
        t = self.tracks
        return {
            "scenario_id": self.scenario_id,
            "source": self.source,
            "x": t.x_m.copy(), "y": t.y_m.copy(), "heading": t.heading_rad.copy(),
            "vx": t.vx_mps.copy(), "vy": t.vy_mps.copy(), "valid": t.valid.copy(),
            "length": t.length_m.copy(), "width": t.width_m.copy(),
            "agent_type": t.agent_type.copy(), "track_id": t.track_id.copy(),
            "dt_s": float(self.dt_s), "current_index": int(self.current_index),
            "interacting": self.interacting.copy(),
            "influencer": int(relation.influencer), "reactor": int(relation.reactor),
            "relation_known": self.relation is not None,
        }
