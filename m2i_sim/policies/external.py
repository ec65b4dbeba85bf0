"""The `external` policy: an agent driven from outside the simulator (a planner, an RL agent).

Its control is not a plan: the caller sets an (acceleration, front-wheel steering) pair with
`set_action` before each simulation step, and the simulator's `PlanVehicle` applies it to the
bicycle model instead of running the tracking controller (`gym.env.CounterfactualEnv` does this).
`act` only reports a constant-velocity plan from the agent's current state, for logging and for the
reactors that condition on this agent's plan (what they would assume without knowing the caller).

It holds plain numbers, never a model: a vehicle refers to it, and highway-env deep-copies roads, so
a copy shares the one policy (whose action the copy then reads, as the original would).
"""

from __future__ import annotations

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.types import Observation, PolicyOutput, SceneContext

CV_HORIZON_S = 8.0  # the logged plan's length (what an M2I reactor reads of its influencer's future)


class ExternalPolicy:
    """Drives one agent by the action set from outside (`set_action`), applied every step."""

    name = "external"
    follows_exactly = False
    replan_every_steps = 1  # its logged plan follows the agent's state every step

    def __init__(self) -> None:
        self.agent = -1
        self.dt_s = 0.1
        self._action = np.zeros(2)  # (acceleration_mps2, steering_rad)

    def __deepcopy__(self, memo: dict) -> ExternalPolicy:
        return self  # shared by a vehicle and its deep copies (see the module docstring)

    @property
    def action(self) -> tuple[float, float]:
        """The latest (acceleration_mps2, steering_rad) set from outside."""
        return float(self._action[0]), float(self._action[1])

    def set_action(self, acceleration_mps2: float, steering_rad: float) -> None:
        action = np.array([acceleration_mps2, steering_rad], np.float64)
        if not np.isfinite(action).all():
            raise SpecError(f"action: expected finite (acceleration_mps2, steering_rad), got {action.tolist()}")
        self._action = action

    def reset(self, context: SceneContext, agent: int) -> None:
        self.agent, self.dt_s = agent, context.dt_s
        self._action = np.zeros(2)

    def act(self, observation: Observation) -> PolicyOutput:
        x, y, heading, speed = observation.state(self.agent)
        return PolicyOutput(Plan.constant_velocity(observation.t_s, x, y, heading, speed, CV_HORIZON_S, self.dt_s))
