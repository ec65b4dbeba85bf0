"""`SimScene`: a scene ready for closed-loop rollouts.

It holds the road (highway-env network and project map), every agent's history up to "now", the
interacting pair with the influencer's scripted `Plan`, the declared relations (edges of the
influence DAG), which policy drives each of the other agents, and the horizon. Specs
(`sim.spec`) and recorded scenes build them; rollouts and sweeps only read them.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np
from highway_env.road.road import RoadNetwork

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.types import SceneContext
from m2i_sim.scenario.types import Relation, Tracks


class PolicyKind(enum.Enum):
    """The policies a scene's agents can be driven by."""

    M2I = "m2i"
    MARGINAL = "marginal"
    ORACLE = "oracle"
    IDM = "idm"
    CV = "cv"
    LOG = "log"

    @staticmethod
    def parse(name: str, field: str = "policy") -> PolicyKind:
        try:
            return PolicyKind(name)
        except ValueError:
            known = ", ".join(k.value for k in PolicyKind)
            raise SpecError(f"{field}: unknown policy {name!r} (known: {known})") from None


REACTOR_POLICIES = (PolicyKind.M2I, PolicyKind.MARGINAL, PolicyKind.ORACLE, PolicyKind.IDM, PolicyKind.CV)


@dataclasses.dataclass(frozen=True, eq=False)
class SimScene:
    """A closed-loop scene.

    Attributes:
      name:        a short identifier (the spec's name).
      context:     the static scene the policies see (map, sizes, routes, oracle tables).
      network:     the highway-env road network the vehicles drive on.
      history:     (A, current_index + 1) tracks up to and including "now".
      influencer, reactor: the interacting pair.
      influencer_plan: the influencer's scripted future (scene time, t = 0 is now).
      relations:   declared influence edges (influencer, reactor), the pair's first.
      policies:    (A,) the policy of each agent; the influencer's entry is ignored (it is scripted)
                   and the reactor's is the default the caller may override.
      names:       (A,) agent names (from the spec).
      horizon_steps: closed-loop steps after "now".
      log:         full recorded tracks (for `log` replay and for comparison), if the scene has them.
      source:      where the scene came from (spec file, WOMD id).
    """

    name: str
    context: SceneContext
    network: RoadNetwork
    history: Tracks
    influencer: int
    reactor: int
    influencer_plan: Plan
    relations: tuple[Relation, ...]
    policies: tuple[PolicyKind, ...]
    names: tuple[str, ...]
    horizon_steps: int
    log: Tracks | None = None
    source: str = ""

    def __post_init__(self) -> None:
        num = self.history.num_agents
        if not (0 <= self.influencer < num and 0 <= self.reactor < num) or self.influencer == self.reactor:
            raise SpecError(f"pair: influencer {self.influencer} and reactor {self.reactor} must be distinct agents "
                            f"below {num}")
        if len(self.policies) != num or len(self.names) != num:
            raise SpecError(f"policies/names: expected {num} entries, got {len(self.policies)} / {len(self.names)}")
        if self.history.num_steps != self.context.current_index + 1:
            raise SpecError(f"history: expected {self.context.current_index + 1} steps, got {self.history.num_steps}")
        if self.horizon_steps < 1:
            raise SpecError(f"horizon: expected at least one step, got {self.horizon_steps}")
        for rel in self.relations:
            if rel.is_none or not (0 <= rel.influencer < num and 0 <= rel.reactor < num):
                raise SpecError(f"relations: {rel} is not an edge between agents of this scene")
        if not np.isfinite(self.history.x_m[self.history.valid]).all():
            raise SpecError("history: non-finite positions at valid steps")

    @property
    def num_agents(self) -> int:
        return self.history.num_agents

    @property
    def dt_s(self) -> float:
        return self.context.dt_s

    @property
    def current_index(self) -> int:
        return self.context.current_index

    def with_plan(self, plan: Plan) -> SimScene:
        """The same scene with another influencer plan (a counterfactual variant)."""
        return dataclasses.replace(self, influencer_plan=plan)
