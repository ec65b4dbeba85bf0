"""The policy interface: what a policy is told about a scene, what it observes, what it returns.

A policy drives one agent. `reset(context, agent)` hands it the static scene (map, sizes, routes);
then, every `replan_every_steps` simulation steps, `act(observation)` returns a `PolicyOutput`
whose `plan` the simulator's tracking controller follows until the next replan.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from m2i_sim.policies.plan import Plan
from m2i_sim.scenario.types import RoadMap, Tracks, TrafficLights

if TYPE_CHECKING:  # annotations only: importing the policy interface does not load the synthetic generator
    from m2i_sim.scenario.synthetic.generator import SceneSetup, Simulation
    from m2i_sim.scenario.synthetic.oracle import DriverParams
    from m2i_sim.scenario.synthetic.routes import Route, RouteTables


@dataclasses.dataclass(frozen=True, eq=False)
class SignalStops:
    """Traffic-signal stop lines on the oracle members' routes: signal k stops member `member[k]` at arc
    length `s_m[k]` at the steps where `red[:, k]` holds ((T, K) bool, scene steps from 0)."""

    member: np.ndarray
    s_m: np.ndarray
    red: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class OracleWorld:
    """What the oracle driver perceives of a scene; (M,) arrays over its members.

    Attributes:
      tables:      route tables over the members' routes.
      members:     the scene agent index of each member (the agents the oracle drives among them).
      route_index: each member's route in `tables`.
      length_m, width_m: member sizes.
      driver:      member driver parameters (only the driven members' matter).
      tracked:     (M,) bool, the member's route is its `SceneContext.routes` entry, so the simulator's
                   arc length along it applies; other members are projected onto their route.
      always_present: every member is in the scene at every step (synthetic scenes); else a member is
                   perceived only at the steps its track is valid.
      signals:     red-light stop lines, or None.
    """

    tables: RouteTables
    members: np.ndarray
    route_index: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    driver: DriverParams
    tracked: np.ndarray
    always_present: bool
    signals: SignalStops | None = None


@runtime_checkable
class OracleWorlds(Protocol):
    """Makes the oracle's world of a scene for a set of driven agents (scene indices, sorted)."""

    def world(self, drivers: tuple[int, ...]) -> OracleWorld: ...


SIGNAL_STEPS_AHEAD = 1200  # a synthetic scene's signal states are laid out this far past its history (120 s)


@dataclasses.dataclass(frozen=True, eq=False)
class SyntheticRoutes:
    """What the oracle driver needs of a synthetic scene: the family's route tables, the agents'
    setup (routes, sizes, driver parameters) and their history in route coordinates ((H, A) arc
    lengths and speeds up to "now")."""

    tables: RouteTables
    setup: SceneSetup
    history: Simulation

    def world(self, drivers: tuple[int, ...]) -> OracleWorld:
        """Every agent of the scene, on its family route, always present (whoever drives)."""
        return self._world

    @functools.cached_property
    def _world(self) -> OracleWorld:
        setup = self.setup
        signals = None
        if setup.signals is not None:  # every agent's stop line, red or amber from the history's first step on
            from m2i_sim.scenario.synthetic.layouts import layout_for
            from m2i_sim.scenario.synthetic.signals import stop_arc_lengths_m
            from m2i_sim.scenario.types import DT_S

            arms, stop_s = stop_arc_lengths_m(layout_for(setup.family), self.tables, setup.route_index)
            steps = self.history.s_m.shape[0] + SIGNAL_STEPS_AHEAD
            signals = SignalStops(member=np.arange(setup.num_agents), s_m=stop_s,
                                  red=setup.signals.must_stop(steps, DT_S)[:, arms])
        return OracleWorld(self.tables, np.arange(setup.num_agents), setup.route_index, setup.length_m,
                           setup.width_m, setup.driver, np.ones(setup.num_agents, bool), always_present=True,
                           signals=signals)


@dataclasses.dataclass(frozen=True, eq=False)
class SceneContext:
    """The static part of a scene, shared by all its policies; (A,) arrays.

    Attributes:
      road:        the map, scene frame.
      length_m, width_m: box sizes.
      agent_type:  `AgentType` codes.
      routes:      each agent's route (None where unknown, e.g. a logged WOMD agent).
      dt_s:        simulation step.
      current_index: history steps before the closed loop starts (the scene's "now" is this step).
      synthetic:   route tables and setup when the scene comes from the synthetic families, else None.
      oracle:      what the oracle driver needs to drive agents of this scene (the synthetic routes, or a
                   real scene's worlds made from its lane routes and logs), or None where it cannot.
      route_candidates: agent -> the routes it could take from where it is now, its own (`routes`) first,
                   where the scene offers a choice (a real scene's reactor: the branches of the lane graph);
                   a learned policy may drive the one its model's modes follow.
      traffic_lights: the scene's signals, their states by scene step from 0 (the first history step), or None.
    """

    road: RoadMap
    length_m: np.ndarray
    width_m: np.ndarray
    agent_type: np.ndarray
    routes: tuple[Route | None, ...]
    dt_s: float
    current_index: int
    synthetic: SyntheticRoutes | None = None
    oracle: OracleWorlds | None = None
    route_candidates: Mapping[int, tuple[Route, ...]] = dataclasses.field(default_factory=dict)
    traffic_lights: TrafficLights | None = None

    def traffic_lights_upto(self, step: int) -> TrafficLights | None:
        """The signals with their states at scene steps 0 .. `step` (a step past the last known repeats it), for
        a window ending at `step`; None in a scene without signals."""
        lights = self.traffic_lights
        if lights is None:
            return None
        rows = np.minimum(np.arange(step + 1), lights.state.shape[0] - 1)
        return TrafficLights(lane_id=lights.lane_id, state=lights.state[rows], stop_point_m=lights.stop_point_m)

    @property
    def num_agents(self) -> int:
        return int(self.length_m.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class Observation:
    """What every agent's state has been so far, seen at one step.

    Attributes:
      step:  the current step index (history included: the closed loop starts at `current_index`).
      t_s:   scene time of `step` (0 at `current_index`).
      tracks: (A, step + 1) every agent's states, oldest first: a view of the closed loop's buffers
             (`Tracks.upto(step)`; read it, never write).
      plans: the current plans of other agents that a reactor may condition on (the scripted
             influencer's, and those of reactors already replanned at this step), by agent.
      influencer: the agent this one reacts to (from the scene's relation DAG), or None.
      arc_length_m: (A, step + 1) each agent's arc length along its route (NaN without one), as the
             simulator tracks it, or None.
    """

    step: int
    t_s: float
    tracks: Tracks
    plans: Mapping[int, Plan]
    influencer: int | None = None
    arc_length_m: np.ndarray | None = None

    def state(self, agent: int) -> tuple[float, float, float, float]:
        """(x_m, y_m, heading_rad, speed_mps) of an agent now."""
        t = self.tracks
        vx, vy = float(t.vx_mps[agent, -1]), float(t.vy_mps[agent, -1])
        return (float(t.x_m[agent, -1]), float(t.y_m[agent, -1]), float(t.heading_rad[agent, -1]),
                float(np.hypot(vx, vy)))


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyOutput:
    """A policy's answer: the plan to follow, and what it wants to show (modes, scores, relation)."""

    plan: Plan
    debug: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@runtime_checkable
class Policy(Protocol):
    """Drives one agent. `name` identifies the kind of policy in tables and recordings."""

    name: str
    replan_every_steps: int

    def reset(self, context: SceneContext, agent: int) -> None: ...

    def act(self, observation: Observation) -> PolicyOutput: ...
