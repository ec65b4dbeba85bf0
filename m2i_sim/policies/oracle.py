"""The oracle policy: the Foundation's reactive driver, in the closed loop.

All oracle agents of a scene share one `OracleTraffic`: each step it projects every agent (oracle
or not) onto its route, keeps the arc-length / speed history the driver perceives with its reaction
delay, and computes the driver's accelerations once for everybody. Each `OraclePolicy` turns its
agent's acceleration into a short plan along the route (integrated exactly as the generator's
`simulate` does), so that with perfect tracking the closed loop reproduces `simulate`.
"""

from __future__ import annotations

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.route_tracking import RouteProgress
from m2i_sim.policies.types import Observation, PolicyOutput, SceneContext
from m2i_sim.scenario.synthetic.oracle import BehaviourSpec, DriverState, OracleDriver

PLAN_HORIZON_S = 1.0  # the oracle replans every step; its plan only has to cover the next few


class OracleTraffic:
    """The oracle driver of one scene, stepped from observations (shared by its oracle policies)."""

    def __init__(self, context: SceneContext) -> None:
        if context.synthetic is None:
            raise SpecError("policy: the oracle needs a synthetic scene (its routes and conflict tables); "
                            "this scene has none (use log, idm or cv for its agents)")
        setup, tables = context.synthetic.setup, context.synthetic.tables
        self.context, self.tables, self.setup = context, tables, setup
        self.driver = OracleDriver(tables, setup.route_index, setup.length_m, setup.width_m, setup.driver,
                                   BehaviourSpec(), context.dt_s)
        self.routes = [tables.routes[r] for r in setup.route_index]
        self._progress: list[RouteProgress] | None = None
        self._s_hist: list[np.ndarray] = []
        self._v_hist: list[np.ndarray] = []
        self._state: DriverState = self.driver.initial_state()
        self._pending_locks: np.ndarray | None = None
        self._accel_step = -1
        self._accel = np.zeros(setup.num_agents)

    def _observe(self, obs: Observation) -> None:
        """Append the arc lengths and speeds of the steps not seen yet."""
        num = self.setup.num_agents
        if self._progress is None:
            self._progress = [RouteProgress(route, float(route.project(np.array([obs.x_m[a, 0], obs.y_m[a, 0]]))[0]))
                              for a, route in enumerate(self.routes)]
        for step in range(len(self._s_hist), obs.step + 1):
            known = obs.arc_length_m[:, step] if obs.arc_length_m is not None else np.full(num, np.nan)
            s = np.empty(num)
            for a in range(num):
                if np.isfinite(known[a]):  # the simulator tracks it already
                    s[a] = self._progress[a].s_m = float(known[a])
                else:
                    s[a] = self._progress[a].update(float(obs.x_m[a, step]), float(obs.y_m[a, step]))[0]
            v = np.hypot(obs.vx_mps[:, step], obs.vy_mps[:, step])
            self._s_hist.append(s)
            self._v_hist.append(v)

    def arc_length_m(self, agent: int) -> float:
        return float(self._s_hist[-1][agent])

    def speed_mps(self, agent: int) -> float:
        return float(self._v_hist[-1][agent])

    def accelerations(self, obs: Observation) -> np.ndarray:
        """(A,) the driver's accelerations at `obs.step` (computed once per step)."""
        if obs.step == self._accel_step:
            return self._accel
        if obs.step < self._accel_step:
            raise SpecError(f"oracle: observations must move forward in time (step {obs.step} after "
                            f"{self._accel_step}); reset the policies for a new rollout")
        self._observe(obs)
        s_hist, v_hist = np.stack(self._s_hist), np.stack(self._v_hist)  # (steps, A)
        if self._pending_locks is not None:
            self._state = self.driver.advance(self._state, self._pending_locks, s_hist[-1], v_hist[-1])
        self._accel, self._pending_locks = self.driver.accelerations(obs.step, s_hist, v_hist, self._state)
        self._accel_step = obs.step
        return self._accel


class OraclePolicy:
    """Drives an agent with the oracle driver (the counterfactual ground truth of synthetic scenes).

    Pass the scene's shared `OracleTraffic` to every oracle policy of a rollout; without one the
    policy makes its own at `reset` (fine for a single oracle agent).
    """

    name = "oracle"
    follows_exactly = False

    def __init__(self, traffic: OracleTraffic | None = None, replan_every_steps: int = 1) -> None:
        self.traffic = traffic
        self.replan_every_steps = replan_every_steps
        self.agent = -1

    def reset(self, context: SceneContext, agent: int) -> None:
        if self.traffic is None or self.traffic.context is not context:
            self.traffic = OracleTraffic(context)
        self.agent = agent

    def act(self, observation: Observation) -> PolicyOutput:
        traffic = self.traffic
        assert traffic is not None, "reset() first"
        accel = float(traffic.accelerations(observation)[self.agent])
        s, v = traffic.arc_length_m(self.agent), traffic.speed_mps(self.agent)
        dt = traffic.context.dt_s
        steps = round(PLAN_HORIZON_S / dt)
        s_plan, v_plan = np.empty(steps + 1), np.empty(steps + 1)
        s_plan[0], v_plan[0] = s, v
        for k in range(steps):  # the generator's integration: speed clamped at 0, trapezoidal position
            v_plan[k + 1] = max(v_plan[k] + accel * dt, 0.0)
            s_plan[k + 1] = s_plan[k] + 0.5 * (v_plan[k] + v_plan[k + 1]) * dt
        route = traffic.routes[self.agent]
        x, y, heading = route.pose_at(s_plan)
        t = observation.t_s + dt * np.arange(steps + 1)
        return PolicyOutput(Plan(t, x, y, heading, v_plan), {"acceleration_mps2": accel, "arc_length_m": s})
