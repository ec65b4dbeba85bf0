"""What a rollout is configured with and what it produces."""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from typing import Any

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.scenario.types import Tracks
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
      tracks:    (A, T) every agent's states (headings unwrapped along time), with the box sizes
                 (float64), agent types and track ids of the scene (`tracks.since(current_index)`:
                 the closed-loop part).
      influencer, reactor: the interacting pair; influencer_plan: its scripted plan.
      tracking_error_m: (A, T) distance between each agent and where its current plan put it at
                 that time (NaN where there is none, e.g. history or highway-env-driven agents).
      replans, events: in time order; the COLLISION events are every run of overlapping footprints
                 after "now" (its first step), which scoring reads instead of searching again.
      wall_time_s: how long the closed loop took.
    """

    scene_name: str
    names: tuple[str, ...]
    policies: tuple[str, ...]
    t_s: np.ndarray
    tracks: Tracks
    current_index: int
    influencer: int
    reactor: int
    influencer_plan: Plan
    tracking_error_m: np.ndarray
    replans: tuple[Replan, ...]
    events: tuple[Event, ...]
    wall_time_s: float = 0.0

    @property
    def dt_s(self) -> float:
        """The step length, seconds."""
        return float(self.t_s[1] - self.t_s[0])
