"""The oracle policy: the Foundation's reactive driver, in the closed loop.

All oracle agents of a scene share one `OracleTraffic`: each step it projects every agent (oracle
or not) onto its route, keeps the arc-length / speed history the driver perceives with its reaction
delay, and computes the driver's accelerations once for everybody. Each `OraclePolicy` turns its
agent's acceleration into a short plan along the route (integrated exactly as the generator's
`simulate` does), so that with perfect tracking the closed loop reproduces `simulate`.
"""

from __future__ import annotations

import math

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
        # (capacity, A) arc lengths and speeds of the steps seen so far (rows 0 .. _steps - 1), grown
        # by doubling: the driver reads the whole history every step, without restacking it.
        self._s_m = np.zeros((0, setup.num_agents))
        self._v_mps = np.zeros((0, setup.num_agents))
        self._steps = 0
        self._state: DriverState = self.driver.initial_state()
        self._pending_locks: np.ndarray | None = None
        self._accel_step = -1
        self._accel = np.zeros(setup.num_agents)

    def _observe(self, obs: Observation) -> None:
        """Append the arc lengths and speeds of the steps not seen yet."""
        num, x, y = self.setup.num_agents, obs.tracks.x_m, obs.tracks.y_m
        if self._progress is None:
            self._progress = [RouteProgress(route, float(route.project(np.array([x[a, 0], y[a, 0]]))[0]))
                              for a, route in enumerate(self.routes)]
        first, last = self._steps, obs.step + 1
        if last > len(self._s_m):
            capacity = max(last, 2 * len(self._s_m))
            self._s_m = np.concatenate([self._s_m[:first], np.zeros((capacity - first, num))])
            self._v_mps = np.concatenate([self._v_mps[:first], np.zeros((capacity - first, num))])
        for step in range(first, last):
            known = obs.arc_length_m[:, step].tolist() if obs.arc_length_m is not None else [math.nan] * num
            s = self._s_m[step]
            for a, (progress, s_known) in enumerate(zip(self._progress, known)):
                if math.isfinite(s_known):  # the simulator tracks it already
                    s[a] = progress.s_m = s_known
                else:
                    s[a] = progress.update(float(x[a, step]), float(y[a, step]))[0]
            self._v_mps[step] = np.hypot(obs.tracks.vx_mps[:, step], obs.tracks.vy_mps[:, step])
        self._steps = max(self._steps, last)

    def arc_length_m(self, agent: int) -> float:
        return float(self._s_m[self._steps - 1, agent])

    def speed_mps(self, agent: int) -> float:
        return float(self._v_mps[self._steps - 1, agent])

    def accelerations(self, obs: Observation) -> np.ndarray:
        """(A,) the driver's accelerations at `obs.step` (computed once per step)."""
        if obs.step == self._accel_step:
            return self._accel
        if obs.step < self._accel_step:
            raise SpecError(f"oracle: observations must move forward in time (step {obs.step} after "
                            f"{self._accel_step}); reset the policies for a new rollout")
        self._observe(obs)
        s_hist, v_hist = self._s_m[:self._steps], self._v_mps[:self._steps]  # (steps, A)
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
        s_plan, v_plan = [s], [v]
        for _ in range(steps):  # the generator's integration: speed clamped at 0, trapezoidal position
            v_next = max(v_plan[-1] + accel * dt, 0.0)
            s_plan.append(s_plan[-1] + 0.5 * (v_plan[-1] + v_next) * dt)
            v_plan.append(v_next)
        route = traffic.routes[self.agent]
        x, y, heading = route.pose_at(np.array(s_plan))
        t = observation.t_s + dt * np.arange(steps + 1)
        return PolicyOutput(Plan(t, x, y, heading, np.array(v_plan)), {"acceleration_mps2": accel, "arc_length_m": s})
