"""What a rollout is configured with and what it produces."""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from typing import Any

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.sim.controller import ControllerConfig


class Tracking(enum.Enum):
    CONTROLLER = "controller"  # the tracking controller on highway-env's bicycle model
    PERFECT = "perfect"  # agents are placed on their plans (debugging; exact replays)


class RelationSource(enum.Enum):
    SCENE = "scene"  # the scene's declared influence edges
    PREDICTED = "predicted"  # the relation predictor over all nearby pairs at each replan, made a DAG


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """horizon_steps: None = the scene's; tracking: for reactive agents (scripted and replayed ones
    always follow exactly); relations: where each reactor's influencer comes from;
    relation_radius_m: with predicted relations, pairs further apart than this are not related."""

    horizon_steps: int | None = None
    tracking: Tracking = Tracking.CONTROLLER
    relations: RelationSource = RelationSource.SCENE
    relation_radius_m: float = 50.0
    controller: ControllerConfig = dataclasses.field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        if self.horizon_steps is not None and self.horizon_steps < 1:
            raise SpecError(f"horizon_steps: expected a positive number of steps, got {self.horizon_steps}")
        if not isinstance(self.tracking, Tracking):
            raise SpecError(f"tracking: expected a Tracking, got {self.tracking!r}")
        if not isinstance(self.relations, RelationSource):
            raise SpecError(f"relations: expected a RelationSource, got {self.relations!r}")


class EventKind(enum.Enum):
    COLLISION = "collision"  # two footprints start to overlap
    INFLUENCER_CHANGE = "influencer_change"  # a reactor's influencer (from the DAG) changes


@dataclasses.dataclass(frozen=True)
class Event:
    step: int
    kind: EventKind
    agents: tuple[int, ...]
    text: str


@dataclasses.dataclass(frozen=True, eq=False)
class Replan:
    """One policy output: at `step`, `agent`'s policy returned `plan` (conditioned on `influencer`)."""

    step: int
    agent: int
    plan: Plan
    influencer: int | None
    debug: Mapping[str, Any]


@dataclasses.dataclass(frozen=True, eq=False)
class Rollout:
    """Every agent's state at every step, every policy output, and the events of one rollout.

    Attributes (A agents, T = current_index + 1 + horizon steps):
      scene_name, names (A,), policies (A,): the scene, agent names, the policy name driving each agent.
      t_s:       (T,) scene times (0 at `current_index`; history times are negative).
      x_m, y_m, heading_rad, vx_mps, vy_mps: (A, T) states; valid: (A, T) bool.
      length_m, width_m: (A,) box sizes.
      influencer, reactor: the interacting pair; influencer_plan: its scripted plan.
      tracking_error_m: (A, T) distance between each agent and where its current plan put it at
                 that time (NaN where there is none, e.g. history or highway-env-driven agents).
      replans, events: in time order.
      wall_time_s: how long the closed loop took.
    """

    scene_name: str
    names: tuple[str, ...]
    policies: tuple[str, ...]
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    vx_mps: np.ndarray
    vy_mps: np.ndarray
    valid: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    current_index: int
    influencer: int
    reactor: int
    influencer_plan: Plan
    tracking_error_m: np.ndarray
    replans: tuple[Replan, ...]
    events: tuple[Event, ...]
    wall_time_s: float = 0.0

    @property
    def num_agents(self) -> int:
        return int(self.x_m.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x_m.shape[1])

    @property
    def xy_m(self) -> np.ndarray:
        """(A, T, 2)."""
        return np.stack([self.x_m, self.y_m], axis=-1)

    @property
    def velocity_mps(self) -> np.ndarray:
        """(A, T, 2)."""
        return np.stack([self.vx_mps, self.vy_mps], axis=-1)

    def future(self, agent: int) -> np.ndarray:
        """(T - current_index - 1, 2) an agent's positions after "now"."""
        return self.xy_m[agent, self.current_index + 1:]
