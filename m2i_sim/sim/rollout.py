"""Closed-loop rollouts on highway-env: `rollout(scene, policies, config) -> Rollout`.

Each 0.1 s step: the policies due to replan act (in the influence DAG's topological order, so that
a reactor conditions on plans made earlier in the same step), every vehicle gets its plan, then
`road.act(); road.step(dt)` moves them (the tracking controller inside `PlanVehicle.act`,
highway-env's own logic for IDM vehicles), and the new states are recorded.

The loop is written as a generator, `closed_loop`, that yields whenever learned policies need a
model forward and resumes with their outputs. `rollout` serves one scene; `rollout_batched` drives
many scenes (what-if variants) in lockstep and answers all their pending model queries with one
batched forward pass per round. Given a `LoopView`, the generator also pauses once per simulated
step (yielding an empty list, which no learned round ever is) so that a caller can set an externally
driven agent's action and read the state step by step (`gym.env`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Generator, Mapping, Sequence

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from m2i_sim.errors import SpecError
from m2i_sim.policies.external import ExternalPolicy
from m2i_sim.policies.learned import LearnedPolicy, act_batched
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.route_tracking import RouteLanes, RouteProgress
from m2i_sim.policies.scripted import LogPolicy, ScriptedPolicy
from m2i_sim.policies.types import Observation, Policy, PolicyOutput
from m2i_sim.scenario.geometry import overlap_onsets
from m2i_sim.scenario.relation_labels import RelationGraph, graph_from_edges
from m2i_sim.scenario.types import MOTION_FIELDS, Tracks
from m2i_sim.sim.relations import predicted_graph
from m2i_sim.sim.scene import SimScene
from m2i_sim.sim.types import (
    Event,
    EventKind,
    RelationSource,
    Replan,
    Rollout,
    RolloutConfig,
    Tracking,
)
from m2i_sim.sim.vehicles import PlanVehicle

Requests = list[tuple[LearnedPolicy, Observation]]  # the learned replans a round of `closed_loop` asks for


@dataclasses.dataclass(eq=False)
class LoopView:
    """A live look at a running closed loop, filled in by `closed_loop(..., view=...)`.

    At each pause (the generator yields `[]`), `step` is the step whose state was recorded last
    and whose replans are done; the next `send` simulates it to `step + 1`. After the loop ends
    `step` is the last recorded step. `tracks` is the loop's own (A, T) `Tracks` (its buffers: read
    them, never write), headings wrapped, filled up to `step`; `t_s` (T,); `plans`: every agent's
    current plan; `replans`: every policy output so far.
    """

    step: int = -1
    t_s: np.ndarray | None = None
    tracks: Tracks | None = None
    plans: dict[int, Plan] = dataclasses.field(default_factory=dict)
    replans: list[Replan] = dataclasses.field(default_factory=list)


class MeasuredRoad(Road):
    """A highway-env road whose collisions are measured afterwards (from the recorded states), not
    simulated: stepping skips highway-env's pairwise collision handling (A^2 Python calls a step,
    30 ms with the 250 agents of a real scene), which our vehicles switch off anyway."""

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)


def _declared_graph(scene: SimScene) -> RelationGraph:
    edges = {(rel.influencer, rel.reactor): float(len(scene.relations) - k) for k, rel in enumerate(scene.relations)}
    return graph_from_edges(range(scene.num_agents), edges)


def _parents(graph: RelationGraph, num_agents: int) -> list[int | None]:
    """Each agent's influencer: its most confident incoming edge (None for roots)."""
    best: list[tuple[float, int] | None] = [None] * num_agents
    for (influencer, reactor), confidence in zip(graph.edges.tolist(), graph.confidence.tolist()):
        if best[reactor] is None or confidence > best[reactor][0]:
            best[reactor] = (confidence, influencer)
    return [None if b is None else b[1] for b in best]


def _levels(graph: RelationGraph, parents: list[int | None]) -> list[int]:
    """Depth of each agent in the DAG along its chosen influencer (roots 0)."""
    depth = [0] * len(parents)
    for agent in graph.order.tolist():
        p = parents[agent]
        depth[agent] = 0 if p is None else depth[p] + 1
    return depth


def _check_policies(scene: SimScene, policies: Mapping[int, Policy]) -> dict[int, Policy]:
    full: dict[int, Policy] = {scene.influencer: ScriptedPolicy(scene.influencer_plan)}
    for agent, policy in policies.items():
        if not 0 <= int(agent) < scene.num_agents:
            raise SpecError(f"policies: agent {agent} is not in the scene ({scene.num_agents} agents)")
        if not isinstance(policy, Policy):
            raise SpecError(f"policies[{agent}]: {type(policy).__name__} does not implement the Policy interface")
        full[int(agent)] = policy
    missing = [a for a in range(scene.num_agents) if a not in full]
    if missing:
        raise SpecError(f"policies: no policy for agents {missing} ({', '.join(scene.names[a] for a in missing)})")
    return full


def closed_loop(scene: SimScene, policies: Mapping[int, Policy], config: RolloutConfig,
                view: LoopView | None = None) -> Generator[Requests, list[PolicyOutput], Rollout]:
    """The closed loop of one scene as a generator; `rollout` is the plain way to run it.

    `policies`: a policy per agent (the influencer's, if not given, follows `scene.influencer_plan`). The
    generator yields the learned replans it needs, as (policy, observation) pairs; send back their
    outputs, in the same order (`act_batched(requests)` answers them, batched with any other loop's).
    When the loop ends, `StopIteration.value` is the `Rollout`.

    With `view`, it also yields `[]` once per step, after the step's replans and before its physics
    (answer with `[]`), and keeps `view` current: a caller can then drive an `ExternalPolicy` agent
    step by step (`gym.env`)."""
    started = time.perf_counter()
    policies = _check_policies(scene, policies)
    num, ci, dt = scene.num_agents, scene.current_index, scene.dt_s
    horizon = config.horizon_steps or scene.horizon_steps
    total = ci + 1 + horizon
    context = scene.context
    tracks = _loop_buffers(scene, total)
    x, y = tracks.x_m, tracks.y_m
    t_s = (np.arange(total) - ci) * dt
    tracking_error = np.full((num, total), np.nan)

    road = MeasuredRoad(network=scene.network, vehicles=[], np_random=np.random.RandomState(0),
                        record_history=False)
    # Arc lengths along the routes (NaN without one), tracked once (through the history, then by the
    # plan-following vehicles) and shared with the policies.
    arc_length = np.full((num, total), np.nan)
    route_progress: dict[int, RouteProgress] = {}
    for agent, route in enumerate(context.routes):
        if route is not None:
            progress = RouteProgress(route, float(route.project(np.array([x[agent, 0], y[agent, 0]]))[0]))
            arc_length[agent, :ci + 1] = [progress.update(float(x[agent, k]), float(y[agent, k]))[0]
                                          for k in range(ci + 1)]
            route_progress[agent] = progress
    vehicles = []
    for agent in range(num):
        policy = policies[agent]
        policy.reset(context, agent)
        position = np.array([x[agent, ci], y[agent, ci]])
        speed = float(np.hypot(tracks.vx_mps[agent, ci], tracks.vy_mps[agent, ci]))
        heading = float(tracks.heading_rad[agent, ci])
        make_vehicle = getattr(policy, "make_vehicle", None)
        if make_vehicle is not None:
            vehicle = make_vehicle(road, position, heading, speed)
            vehicle.check_collisions = vehicle.collidable = False
        else:
            route = context.routes[agent]
            progress, lanes = route_progress.get(agent), None
            if route is not None:
                lanes = RouteLanes(route, scene.network)
            external = policy if isinstance(policy, ExternalPolicy) else None
            exact = external is None and (bool(getattr(policy, "follows_exactly", False))
                                          or config.tracking is Tracking.PERFECT)
            vehicle = PlanVehicle(road, position, heading, speed,
                                  length_m=float(context.length_m[agent]), width_m=float(context.width_m[agent]),
                                  controller=config.controller, exact=exact, clock_s=0.0, progress=progress,
                                  lanes=lanes, dt_s=dt, external=external)
        vehicles.append(vehicle)
        road.vehicles.append(vehicle)

    graph = _declared_graph(scene)
    parents = _parents(graph, num)
    levels = _levels(graph, parents)
    learned = [a for a in range(num) if isinstance(policies[a], LearnedPolicy)]
    plans: dict[int, Plan] = {}
    replans: list[Replan] = []
    events: list[Event] = []
    # Log-replayed agents are valid exactly at their logged valid steps (their plan's times): they
    # appear, disappear and skip gaps as in the log (the plan interpolates across a gap unseen).
    log_valid: dict[int, np.ndarray] = {}
    for a in range(num):
        if isinstance(policies[a], LogPolicy):
            logged = np.rint(policies[a].plan.t_s / dt).astype(np.int64) + ci
            log_valid[a] = np.zeros(total, bool)
            log_valid[a][logged[(logged >= 0) & (logged < total)]] = True
    # Per vehicle, fixed for the rollout: the plan-tracking ones (their tracking error is measured)
    # and the route progress trackers (their arc lengths are recorded).
    tracked = [isinstance(v, PlanVehicle) and not v.exact and v.external is None for v in vehicles]
    progresses: list[RouteProgress | None] = [getattr(v, "progress", None) for v in vehicles]
    if view is not None:
        view.t_s, view.tracks, view.plans, view.replans = t_s, tracks, plans, replans

    for step in range(ci, total - 1):
        now_s = float(t_s[step])
        due = [a for a in range(num) if (step - ci) % max(int(policies[a].replan_every_steps), 1) == 0]
        if due and config.relations is RelationSource.PREDICTED and any(a in learned for a in due):
            obs_now = _observation(step, now_s, tracks, arc_length, plans, None)
            predictor = policies[next(a for a in due if a in learned)].predictor  # type: ignore[attr-defined]
            graph = predicted_graph(predictor, obs_now, context, config.relation_radius_m)
            new_parents = _parents(graph, num)
            new_parents[scene.influencer] = None
            for a in learned:
                if new_parents[a] != parents[a]:
                    events.append(Event(step, EventKind.INFLUENCER_CHANGE, (a,),
                                        f"{scene.names[a]}: influencer {_name(scene, parents[a])} -> "
                                        f"{_name(scene, new_parents[a])}"))
            parents = new_parents
            levels = _levels(graph, parents)
        for level in sorted({levels[a] for a in due}):
            at_level = [a for a in due if levels[a] == level]
            observations = {a: _observation(step, now_s, tracks, arc_length, plans, parents[a]) for a in at_level}
            batch = [a for a in at_level if a in learned]
            outputs: dict[int, PolicyOutput] = {}
            if batch:
                answers = yield [(policies[a], observations[a]) for a in batch]  # type: ignore[misc]
                outputs.update(zip(batch, answers))
            for a in at_level:
                if a not in outputs:
                    outputs[a] = policies[a].act(observations[a])
            for a, out in outputs.items():
                plans[a] = out.plan
                replans.append(Replan(step, a, out.plan, parents[a], out.debug))
        for agent, vehicle in enumerate(vehicles):
            if isinstance(vehicle, PlanVehicle):
                vehicle.set_plan(plans[agent])
                vehicle.clock_s = now_s
        if view is not None:
            view.step = step
            yield []
        road.act()
        road.step(dt)
        _record(step + 1, float(t_s[step + 1]), vehicles, tracked, progresses, tracks, arc_length, tracking_error)
        for agent, logged in log_valid.items():
            tracks.valid[agent, step + 1] = logged[step + 1]
    if view is not None:
        view.step = total - 1
    recorded = dataclasses.replace(tracks, heading_rad=np.unwrap(tracks.heading_rad, axis=1))
    events.extend(_collision_events(scene, recorded, ci))
    events.sort(key=lambda e: e.step)
    return Rollout(
        scene_name=scene.name, names=scene.names, policies=tuple(str(policies[a].name) for a in range(num)),
        t_s=t_s, tracks=recorded, current_index=ci, influencer=scene.influencer, reactor=scene.reactor,
        influencer_plan=scene.influencer_plan, tracking_error_m=tracking_error, replans=tuple(replans),
        events=tuple(events), wall_time_s=time.perf_counter() - started)


def _loop_buffers(scene: SimScene, total: int) -> Tracks:
    """The loop's (A, total) state buffers: the scene's history up to "now", zeros after it (filled
    step by step), with the sizes (float64), agent types and track ids of the scene."""
    history, context, filled = scene.history, scene.context, scene.current_index + 1
    shape = (scene.num_agents, total)
    buffers = {name: np.zeros(shape) for name in MOTION_FIELDS}
    buffers["valid"] = np.zeros(shape, bool)
    for name, buffer in buffers.items():
        buffer[:, :filled] = getattr(history, name)
    return Tracks(**buffers, length_m=context.length_m.astype(np.float64),
                  width_m=context.width_m.astype(np.float64), agent_type=context.agent_type,
                  track_id=history.track_id)


def _record(k: int, t_s: float, vehicles: Sequence[Vehicle], tracked: Sequence[bool],
            progresses: Sequence[RouteProgress | None], tracks: Tracks, arc_length: np.ndarray,
            tracking_error: np.ndarray) -> None:
    """Write the vehicles' states after a step into column `k` of the loop's (A, T) buffers (every
    agent valid; the caller marks replayed agents' gaps), and each tracked vehicle's distance from
    where its plan puts it at `t_s`. One numpy write per buffer: the per-agent work is on Python floats."""
    num = len(vehicles)
    xs, ys, headings, vxs, vys = ([0.0] * num for _ in range(5))
    for agent, vehicle in enumerate(vehicles):
        px, py = vehicle.position.tolist()
        h = vehicle.heading
        speed = float(vehicle.speed)
        xs[agent], ys[agent], headings[agent] = px, py, h
        vxs[agent], vys[agent] = speed * math.cos(h), speed * math.sin(h)
        progress = progresses[agent]
        if progress is not None:
            arc_length[agent, k] = progress.s_m
        if tracked[agent]:
            samples = vehicle.plan_samples
            if samples.covers(t_s):
                ref_x, ref_y = samples.position_at(t_s)
                # (np.hypot: math.hypot rounds differently)
                tracking_error[agent, k] = float(np.hypot(ref_x - px, ref_y - py))
    tracks.x_m[:, k], tracks.y_m[:, k], tracks.heading_rad[:, k] = xs, ys, headings
    tracks.vx_mps[:, k], tracks.vy_mps[:, k] = vxs, vys
    tracks.valid[:, k] = True


def _name(scene: SimScene, agent: int | None) -> str:
    return "none" if agent is None else scene.names[agent]


def _observation(step: int, now_s: float, tracks: Tracks, arc_length: np.ndarray, plans: Mapping[int, Plan],
                 influencer: int | None) -> Observation:
    """What the policies see at `step`: views of the loop's buffers up to it (no copy)."""
    return Observation(step, now_s, tracks.upto(step), dict(plans), influencer, arc_length[:, :step + 1])


def _collision_events(scene: SimScene, tracks: Tracks, ci: int) -> list[Event]:
    """A COLLISION event at the first step of each run of overlapping footprints (after "now")."""
    future = tracks.since(ci)  # (A, T') views
    onsets = overlap_onsets(future.xy_m, future.heading_rad, future.length_m, future.width_m, future.valid)
    return [Event(ci + t, EventKind.COLLISION, (a, b), f"{scene.names[a]} and {scene.names[b]} collide")
            for a, b, t in onsets.tolist()]


def rollout(scene: SimScene, policies: Mapping[int, Policy], config: RolloutConfig | None = None) -> Rollout:
    """Run one scene in closed loop (see the module docstring)."""
    loop = closed_loop(scene, policies, config or RolloutConfig())
    try:
        requests = next(loop)
        while True:
            requests = loop.send(act_batched(requests))
    except StopIteration as done:
        return done.value


def rollout_batched(items: Sequence[tuple[SimScene, Mapping[int, Policy], RolloutConfig | None]]) -> list[Rollout]:
    """Run many scenes in lockstep; all their learned policies' queries pending in a round go through
    the model together (the policies must share one predictor)."""
    loops = [closed_loop(scene, policies, config or RolloutConfig()) for scene, policies, config in items]
    results: list[Rollout | None] = [None] * len(loops)
    pending: dict[int, Requests] = {}
    for i, loop in enumerate(loops):
        try:
            pending[i] = next(loop)
        except StopIteration as done:
            results[i] = done.value
    while pending:
        order = sorted(pending)
        flat = [req for i in order for req in pending[i]]
        answers = act_batched(flat)
        nxt: dict[int, Requests] = {}
        start = 0
        for i in order:
            n = len(pending[i])
            try:
                nxt[i] = loops[i].send(answers[start:start + n])
            except StopIteration as done:
                results[i] = done.value
            start += n
        pending = nxt
    return [r for r in results if r is not None]
