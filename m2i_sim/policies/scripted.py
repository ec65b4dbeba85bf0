"""Policies that do not react: a scripted plan, a log replay, constant velocity."""

from __future__ import annotations

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.types import Observation, PolicyOutput, SceneContext
from m2i_sim.scenario.types import Tracks

CV_HORIZON_S = 8.0


class ScriptedPolicy:
    """Follows a fixed `Plan` exactly (the influencer's scripted future). It never replans: the
    simulator places the agent on the plan at every step."""

    name = "scripted"
    follows_exactly = True
    replan_every_steps = 10**9

    def __init__(self, plan: Plan) -> None:
        if not isinstance(plan, Plan):
            raise SpecError(f"plan: expected a Plan, got {type(plan).__name__}")
        self.plan = plan

    def reset(self, context: SceneContext, agent: int) -> None:
        del context, agent

    def act(self, observation: Observation) -> PolicyOutput:
        del observation
        return PolicyOutput(self.plan)


class LogPolicy(ScriptedPolicy):
    """Replays an agent's recorded track (its valid steps) exactly."""

    name = "log"

    def __init__(self, tracks: Tracks, agent: int, current_index: int, dt_s: float) -> None:
        valid = tracks.valid[agent]
        if valid.sum() < 2:
            raise SpecError(f"log: agent {agent} has fewer than two valid steps to replay")
        steps = np.flatnonzero(valid)
        t = (steps - current_index) * dt_s
        speed = np.hypot(tracks.vx_mps[agent, steps], tracks.vy_mps[agent, steps])
        super().__init__(Plan(t, tracks.x_m[agent, steps], tracks.y_m[agent, steps],
                              np.unwrap(tracks.heading_rad[agent, steps]), speed))


class ConstantVelocityPolicy:
    """Keeps the agent's current heading and speed (the simplest baseline reactor)."""

    name = "cv"
    follows_exactly = False

    def __init__(self, replan_every_steps: int = 5) -> None:
        self.replan_every_steps = replan_every_steps
        self.dt_s = 0.1

    def reset(self, context: SceneContext, agent: int) -> None:
        self.dt_s = context.dt_s
        self.agent = agent

    def act(self, observation: Observation) -> PolicyOutput:
        x, y, heading, speed = observation.state(self.agent)
        return PolicyOutput(Plan.constant_velocity(observation.t_s, x, y, heading, speed, CV_HORIZON_S, self.dt_s))
