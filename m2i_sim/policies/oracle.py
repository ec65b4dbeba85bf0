"""The oracle policy: the Foundation's reactive driver, in the closed loop.

All oracle agents of a scene share one `OracleTraffic`: each step it projects every agent of the
oracle's world (oracle or not; on a real scene, whoever can come near the driven agents) onto its
route, keeps the arc-length / speed history the driver perceives with its reaction delay (and, on a
real scene, who was present), and computes the driver's accelerations once for everybody. Each `OraclePolicy` turns its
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
    """The oracle driver of one scene, stepped from observations (shared by its oracle policies).

    `drivers`: the scene agents the oracle drives (a real scene's world is made for them: their lane
    routes and whoever can come near them; a synthetic scene's world is every agent, whoever drives).
    """

    def __init__(self, context: SceneContext, drivers: tuple[int, ...] = ()) -> None:
        if context.oracle is None:
            raise SpecError("policy: the oracle needs routes and conflict tables for its agents; this scene "
                            "has none (use log, idm or cv for its agents)")
        world = context.oracle.world(tuple(sorted(int(d) for d in drivers)))
        self.context, self.world, self.tables = context, world, world.tables
        self.driver = OracleDriver(world.tables, world.route_index, world.length_m, world.width_m, world.driver,
                                   BehaviourSpec(), context.dt_s)
        self.routes = [world.tables.routes[r] for r in world.route_index]
        self.members = world.members
        self._member = {int(agent): m for m, agent in enumerate(world.members)}
        self._identity = bool(np.array_equal(world.members, np.arange(context.num_agents)))
        num = len(world.members)
        self._progress: list[RouteProgress | None] = [None] * num
        # (capacity, M) arc lengths, speeds and presence of the steps seen so far (rows 0 .. _steps - 1),
        # grown by doubling: the driver reads the whole history every step, without restacking it.
        self._s_m = np.zeros((0, num))
        self._v_mps = np.zeros((0, num))
        self._present = np.zeros((0, num), bool)
        self._steps = 0
        self._state: DriverState = self.driver.initial_state()
        self._pending_locks: np.ndarray | None = None
        self._accel_step = -1
        self._accel = np.zeros(num)

    def member(self, agent: int) -> int:
        """The member index of a scene agent the oracle drives (a SpecError for one outside its world)."""
        if agent not in self._member:
            raise SpecError(f"policy: the oracle's world of this scene was made without agent {agent}; make "
                            f"its OracleTraffic with the agents it drives")
        return self._member[agent]

    def _grow(self, last: int) -> None:
        if last <= len(self._s_m):
            return
        first, capacity = self._steps, max(last, 2 * len(self._s_m))
        pad = ((0, capacity - first), (0, 0))
        self._s_m = np.pad(self._s_m[:first], pad)
        self._v_mps = np.pad(self._v_mps[:first], pad)
        self._present = np.pad(self._present[:first], pad)

    def _observe(self, obs: Observation) -> None:
        """Append the arc lengths, speeds and presence of the steps not seen yet."""
        tracks, members = obs.tracks, self.members
        first, last = self._steps, obs.step + 1
        self._grow(last)
        for step in range(first, last):
            x, y = tracks.x_m[:, step], tracks.y_m[:, step]
            vx, vy = tracks.vx_mps[:, step], tracks.vy_mps[:, step]
            present = tracks.valid[:, step]
            known = obs.arc_length_m[:, step] if obs.arc_length_m is not None else None
            if not self._identity:
                x, y, vx, vy, present = x[members], y[members], vx[members], vy[members], present[members]
                known = None if known is None else known[members]
            known_list = [math.nan] * len(members) if known is None else known.tolist()
            s, previous = self._s_m[step], self._s_m[step - 1] if step else None
            for m, (progress, s_known) in enumerate(zip(self._progress, known_list)):
                if not (self.world.always_present or present[m]):
                    s[m] = previous[m] if previous is not None else 0.0  # unseen: not perceived (`present`)
                    continue
                if progress is None:
                    route = self.routes[m]
                    progress = self._progress[m] = RouteProgress(route, float(route.project(np.array([x[m], y[m]]))[0]))
                if self.world.tracked[m] and math.isfinite(s_known):  # the simulator tracks it already
                    s[m] = progress.s_m = s_known
                else:
                    s[m] = progress.update(float(x[m]), float(y[m]))[0]
            self._v_mps[step] = np.hypot(vx, vy)
            self._present[step] = present
        self._steps = max(self._steps, last)

    def arc_length_m(self, agent: int) -> float:
        return float(self._s_m[self._steps - 1, self.member(agent)])

    def speed_mps(self, agent: int) -> float:
        return float(self._v_mps[self._steps - 1, self.member(agent)])

    def _stop_lines(self, step: int) -> np.ndarray | None:
        """(M,) where each member must stop for a red light at `step` (inf: nowhere), or None."""
        signals = self.world.signals
        if signals is None or not len(signals.member):
            return None
        lines = np.full(len(self.members), np.inf)
        red = signals.red[min(step, len(signals.red) - 1)]
        s_now = self._s_m[step]
        ahead = red & (signals.s_m > s_now[signals.member])
        np.minimum.at(lines, signals.member[ahead], signals.s_m[ahead])
        return lines

    def accelerations(self, obs: Observation) -> np.ndarray:
        """(M,) the driver's accelerations of the world's members at `obs.step` (computed once per step)."""
        if obs.step == self._accel_step:
            return self._accel
        if obs.step < self._accel_step:
            raise SpecError(f"oracle: observations must move forward in time (step {obs.step} after "
                            f"{self._accel_step}); reset the policies for a new rollout")
        self._observe(obs)
        steps = self._steps
        s_hist, v_hist = self._s_m[:steps], self._v_mps[:steps]  # (steps, M)
        present = None if self.world.always_present else self._present[:steps]
        if self._pending_locks is not None:
            self._state = self.driver.advance(self._state, self._pending_locks, s_hist[-1], v_hist[-1])
        self._accel, self._pending_locks = self.driver.accelerations(obs.step, s_hist, v_hist, self._state, present,
                                                                     self._stop_lines(obs.step))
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
            self.traffic = OracleTraffic(context, (agent,))
        self.traffic.member(agent)  # fails early for an agent outside the traffic's world
        self.agent = agent

    def act(self, observation: Observation) -> PolicyOutput:
        traffic = self.traffic
        assert traffic is not None, "reset() first"
        accel = float(traffic.accelerations(observation)[traffic.member(self.agent)])
        s, v = traffic.arc_length_m(self.agent), traffic.speed_mps(self.agent)
        dt = traffic.context.dt_s
        steps = round(PLAN_HORIZON_S / dt)
        s_plan, v_plan = [s], [v]
        for _ in range(steps):  # the generator's integration: speed clamped at 0, trapezoidal position
            v_next = max(v_plan[-1] + accel * dt, 0.0)
            s_plan.append(s_plan[-1] + 0.5 * (v_plan[-1] + v_next) * dt)
            v_plan.append(v_next)
        route = traffic.routes[traffic.member(self.agent)]
        x, y, heading = route.pose_at(np.array(s_plan))
        t = observation.t_s + dt * np.arange(steps + 1)
        return PolicyOutput(Plan(t, x, y, heading, np.array(v_plan)), {"acceleration_mps2": accel, "arc_length_m": s})
