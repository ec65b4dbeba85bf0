"""The learned policies: the M2I reactor (conditional predictor) and the marginal predictor.

At each replan the policy turns the live history into the same 11-step `Scenario` window the
training data uses (`features.window_from_states`), asks the model for N future samples, picks one
(`ModeChoice`: by default the most likely one whose footprint stays clear of the influencer's plan,
and, with `clear_of_leaders`, behind the agents ahead on its route, and when none does, braking to a
stop or holding the speed if that stays clear; or simply the most likely; or one sampled, seeded) and
returns it as a `Plan`.

The `m2i` reactor conditions on its influencer's current plan: the 80 future positions the plan
says the influencer will take from now. Two reactors answer (`Reactor`):
  - `PLAN_AWARE` (the default): the plan-aware reactor model (`models/reactor.py`), one forward per replan,
    conditioned on the plan in every case: it was trained to go first when the plan leaves room, to
    yield when it does not, and to ignore a plan that does not touch it (it needs `reactor.pt` beside
    the other checkpoints);
  - `PAPER`: the paper's models. By default the relation predictor runs first and decides whether to
    condition at all (if it calls the pair NONE, or names this agent the influencer, the reactor falls
    back to its marginal prediction, as M2I does for a NONE or swapped relation), then the
    conditional predictor, which saw only reactors in training.

Model calls are split up (`relation_item`, then `query`, then `finish` with the prediction) so that
a simulator can gather the queries of many agents, or of many what-if variants, into one batched
forward pass per model: `act_batched` does that; `act` is the one-agent case.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.features import SampleBase, prepare_sample, window_from_states
from m2i_sim.policies.perturbations import along_path
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.route_tracking import RouteProgress
from m2i_sim.policies.types import Observation, PolicyOutput, SceneContext
from m2i_sim.predict.m2i import ConditionalQuery, M2IPredictor, MarginalQuery
from m2i_sim.predict.types import AgentPrediction
from m2i_sim.scenario.synthetic.routes import ROUTE_STEP_M, Route
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, Relation, RelationLabel, Scenario

MIN_REPLAN_HZ, MAX_REPLAN_HZ = 1.0, 10.0
CLEARANCE_M = 1.0  # CLEAR_OF_PLANS: margin around the agent's box, metres
FALLBACK_DECEL_MPS2 = 4.0  # CLEAR_OF_PLANS: the braking of the stop plan tried when no mode is clear ...
HARD_BRAKE_MPS2 = 7.0  # ... and, when that stop is not clear either, of a harder one (the controller brakes at up to 8)
ROUTE_SWITCH_M = 1.0  # RouteChoice.BY_MODES: how much closer (mean distance) another candidate must fit a mode,
ON_ROUTE_M = 1.0  # ... and how close to it the agent must be now (before the fork: a switch is no jump)
# clear_of_leaders: an agent is ahead on the route when it lies within LEADER_LATERAL_M of the route,
# up to LEADER_AHEAD_M ahead, heading along it (within LEADER_HEADING_RAD) or standing (under
# STANDING_MPS); it is taken to go on at its speed along the route now
LEADER_LATERAL_M = 1.5
LEADER_AHEAD_M = 80.0
LEADER_HEADING_RAD = np.pi / 4
STANDING_MPS = 1.0
GATE_BOTH_ORDERS = False  # the paper reactor's relation gate reads the pair from the reactor's side only: the
# other order needs its own features every replan (`M2IPredictor.relation_log_probs(both_orders=...)`)


class ModeChoice(enum.Enum):
    MOST_LIKELY = "most_likely"  # the highest-scoring sample
    SAMPLE = "sample"  # one sample drawn by the samples' probabilities, from the policy's seeded generator
    # the highest-scoring sample whose footprint, with a margin, stays clear of the influencer's plan
    # (the one plan the reactor is given); if none does, braking to a stop (gently, then hard) or
    # holding the speed along the most likely path, if that stays clear; else the first candidate
    # clear without the margin; else the one whose first contact comes latest. With
    # LearnedPolicyConfig.clear_of_leaders, "clear" also means behind the agents ahead on its route.
    CLEAR_OF_PLANS = "clear_of_plans"


class RouteChoice(enum.Enum):
    """Which route a learned policy that follows routes drives."""

    GIVEN = "given"  # the scene's route for the agent (`SceneContext.routes`)
    # where the scene offers candidate routes (`SceneContext.route_candidates`, a real scene's reactor),
    # each mode drives the candidate its predicted positions follow most closely, so the model's modes
    # choose the way (the current route kept unless another fits by more than ROUTE_SWITCH_M)
    BY_MODES = "by_modes"


class Reactor(enum.Enum):
    """Which model answers the m2i reactor's question "what do I do, given the influencer's plan?"."""

    PAPER = "paper"  # the paper's relation gate, then the conditional (or the marginal) predictor
    PLAN_AWARE = "plan_aware"  # the plan-aware reactor: one forward, conditioned in every case


@dataclasses.dataclass(frozen=True)
class LearnedPolicyConfig:
    """How a learned policy replans.

    replan_hz: replanning rate, 1 to 10 Hz (2 Hz: every 5 steps at 10 Hz).
    mode: which of the model's samples becomes the plan.
    seed: the generator for `ModeChoice.SAMPLE`.
    reactor: m2i only: the plan-aware reactor model (default) or the paper's models.
    gate_by_relation: m2i with the paper's reactor only: run the relation predictor first and condition
      only when it names this agent's influencer as the influencer (else predict marginally).
    follow_route: where the agent has a known route, keep the model's progress over time (how far
      it drives by when: the interactive decision) and take the path from the route, so that
      prediction noise across the lane does not accumulate in the closed loop. False: the raw
      predicted positions.
    route_choice: with follow_route, the scene's route (default: on a real scene the one its log follows,
      which a what-if changes the timing on, not the destination) or the candidate route the modes follow.
    clear_of_leaders: CLEAR_OF_PLANS with a route: a plan is clear only if it also stays behind the
      agents ahead on its route (others than the influencer, whose plan it has), each taken at constant
      speed along the route, with the margin (or the gap it has now, if smaller). Their plans are not
      given, so the conditional model's context is the one place they enter otherwise.
    """

    replan_hz: float = 2.0
    mode: ModeChoice = ModeChoice.CLEAR_OF_PLANS
    seed: int = 0
    gate_by_relation: bool = True
    follow_route: bool = True
    reactor: Reactor = Reactor.PLAN_AWARE
    route_choice: RouteChoice = RouteChoice.GIVEN
    clear_of_leaders: bool = True

    def __post_init__(self) -> None:
        if not MIN_REPLAN_HZ <= float(self.replan_hz) <= MAX_REPLAN_HZ:
            raise SpecError(f"replan_hz: expected {MIN_REPLAN_HZ} to {MAX_REPLAN_HZ} Hz, got {self.replan_hz}")
        if not isinstance(self.mode, ModeChoice):
            raise SpecError(f"mode: expected a ModeChoice, got {self.mode!r}")
        if not isinstance(self.reactor, Reactor):
            raise SpecError(f"reactor: expected a Reactor, got {self.reactor!r}")
        if not isinstance(self.route_choice, RouteChoice):
            raise SpecError(f"route_choice: expected a RouteChoice, got {self.route_choice!r}")

    def every_steps(self, dt_s: float) -> int:
        return max(1, round(1.0 / (self.replan_hz * dt_s)))


class LearnedPolicy:
    """What the m2i and marginal policies share: the window, the mode choice, the plan."""

    name = "learned"
    follows_exactly = False
    sees_plans = True  # whether the policy may use other agents' plans (the marginal one may not)

    def __init__(self, predictor: M2IPredictor, config: LearnedPolicyConfig | None = None) -> None:
        if not isinstance(predictor, M2IPredictor):
            raise SpecError(f"predictor: expected an M2IPredictor, got {type(predictor).__name__}")
        self.predictor = predictor
        self.config = config or LearnedPolicyConfig()
        self.replan_every_steps = 5
        self.agent = -1
        self.context: SceneContext | None = None
        self.rng = np.random.default_rng(self.config.seed)

    def __deepcopy__(self, memo: dict) -> LearnedPolicy:
        # highway-env deep-copies roads (conflict prediction); a policy and its torch models are
        # shared, read-only state, never copied.
        return self

    def reset(self, context: SceneContext, agent: int) -> None:
        self.context, self.agent = context, agent
        self.replan_every_steps = self.config.every_steps(context.dt_s)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.config.seed, agent]))
        self.route = context.routes[agent] if self.config.follow_route else None  # the route driven now
        candidates = context.route_candidates.get(agent, ()) if self.config.route_choice is RouteChoice.BY_MODES else ()
        self.candidates: tuple[Route, ...] = ((self.route,) + tuple(r for r in candidates if r is not self.route)
                                              if self.route is not None else ())
        self.progress: dict[str, RouteProgress] = {}  # by route name

    def _scene(self) -> SceneContext:
        """The scene `reset` gave this policy; its `dt_s` is the step of every window and plan."""
        if self.context is None:
            raise SpecError(f"{self.name} policy: call reset(context, agent) before act()")
        return self.context

    def window(self, obs: Observation, other: int) -> Scenario:
        """The 11-step window ending now, with (this agent, other) as the interacting pair."""
        c = self._scene()
        return window_from_states(obs.tracks, c.road, interacting=(self.agent, other), dt_s=c.dt_s,
                                  traffic_lights=c.traffic_lights_upto(obs.step))

    def _other(self, obs: Observation) -> int:
        """The agent whose role the features mark as "the other interacting agent"."""
        if obs.influencer is not None:
            return obs.influencer
        x, y = obs.tracks.x_m[:, -1], obs.tracks.y_m[:, -1]
        d = np.hypot(x - x[self.agent], y - y[self.agent])
        d[self.agent] = np.inf
        d[~obs.tracks.valid[:, -1]] = np.inf
        return int(np.argmin(d))

    def _order(self, prediction: AgentPrediction) -> list[int]:
        """Modes in the order they are considered: by score, or one drawn first (SAMPLE)."""
        ranked = [int(k) for k in np.argsort(-prediction.log_probs, kind="stable")]
        if self.config.mode is ModeChoice.SAMPLE:
            p = np.exp(prediction.log_probs - prediction.log_probs.max())
            drawn = int(self.rng.choice(len(p), p=p / p.sum()))
            return [drawn] + [k for k in ranked if k != drawn]
        return ranked

    def _route_for(self, obs: Observation, future: np.ndarray) -> Route | None:
        """The route a predicted future (T_f, 2) drives (`RouteChoice.BY_MODES`): of the candidates the agent
        is on now (within ON_ROUTE_M), the one the positions lie closest to on average, unless the current
        route fits within ROUTE_SWITCH_M of that."""
        if len(self.candidates) < 2:
            return self.route
        x, y, _, _ = obs.state(self.agent)
        best, best_fit, current_fit = self.route, np.inf, np.inf
        for route in self.candidates:
            if route is not self.route and abs(self._route_progress(obs, route).project(x, y)[1]) > ON_ROUTE_M:
                continue
            fit_m = float(route.project(future)[1].mean())
            if route is self.route:
                current_fit = fit_m
            if fit_m < best_fit:
                best, best_fit = route, fit_m
        return self.route if current_fit <= best_fit + ROUTE_SWITCH_M else best

    def _plan(self, obs: Observation, future: np.ndarray) -> tuple[Plan, Route | None]:
        """A predicted future (T_f, 2) as a plan from the agent's current state, and the route it drives."""
        dt = self._scene().dt_s
        x, y, heading, _ = obs.state(self.agent)
        t = obs.t_s + dt * np.arange(future.shape[0] + 1)
        path = np.concatenate([[[x, y]], future])  # (T_f + 1, 2)
        route = self._route_for(obs, future)
        if route is None:
            return Plan.from_positions(t, path, heading0_rad=heading), None
        step_m = np.linalg.norm(np.diff(path, axis=0), axis=1)  # (T_f,) the model's progress per step
        # Sample noise of the predicted positions is not driving: smooth the speeds over 0.5 s.
        speed = np.convolve(np.pad(step_m / dt, (2, 2), mode="edge"), np.ones(5) / 5, mode="valid")
        return self._route_plan(obs, t, speed, route), route

    def _route_plan(self, obs: Observation, t_s: np.ndarray, speed_mps: np.ndarray, route: Route) -> Plan:
        """The plan that drives `route` from here at `speed_mps` ((T_f,), one per step after now)."""
        dt = float(t_s[1] - t_s[0])
        s = np.minimum(self._route_progress(obs, route).s_m + np.concatenate([[0.0], np.cumsum(speed_mps * dt)]),
                       route.length_m)  # (T_f + 1,)
        px, py, ph = route.pose_at(s)
        return Plan(t_s, px, py, ph, np.concatenate([speed_mps[:1], speed_mps]))

    def _route_progress(self, obs: Observation, route: Route) -> RouteProgress:
        """The agent's progress along its route (the first projection searches the whole route, later
        ones near the last, at each replan).

        The closed loop tracks the same arc length every step (`Observation.arc_length_m`), but this
        one is not the same number: updated only at replans, it lags where the agent drives further
        between two replans than `route_tracking.AHEAD_WINDOW_M` (faster than 24 m/s at 2 Hz), and
        the plans start there. Reading the loop's instead changes those rollouts (braking_lead,
        cut_in_ahead, onramp_merge), so it is a behaviour change of its own, not a refactor."""
        progress = self.progress.get(route.spec.name)
        if progress is None:
            x, y, _, _ = obs.state(self.agent)
            progress = self.progress[route.spec.name] = RouteProgress(route, float(route.project(np.array([x, y]))[0]))
        return progress

    def _fallback_plans(self, obs: Observation, along: Plan, route: Route | None) -> list[tuple[str, Plan]]:
        """What CLEAR_OF_PLANS tries when no predicted mode stays clear: braking to a stop at
        FALLBACK_DECEL_MPS2 (yield), then at HARD_BRAKE_MPS2, then holding the current speed (go),
        all along `route`, the most likely mode's (or the path of `along`, that mode's plan, where the
        agent has no route)."""
        _, _, _, v0 = obs.state(self.agent)
        times = along.t_s  # (T_f + 1,), now first
        mid_s = 0.5 * (times[1:] + times[:-1]) - times[0]  # (T_f,) the middle of each step, from now
        profiles = (("stop", np.maximum(v0 - FALLBACK_DECEL_MPS2 * mid_s, 0.0)),
                    ("hard_stop", np.maximum(v0 - HARD_BRAKE_MPS2 * mid_s, 0.0)),
                    ("hold_speed", np.full_like(mid_s, v0)))  # speeds over each step (T_f,)
        if route is not None:
            return [(name, self._route_plan(obs, times, speed, route)) for name, speed in profiles]
        return [(name, along_path(along, times, np.concatenate([[0.0], np.cumsum(speed * np.diff(times))]),
                                  np.concatenate([speed[:1], speed]))) for name, speed in profiles]

    def _leaders(self, obs: Observation, route: Route) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The agents ahead on `route` now (see LEADER_*): their arc lengths along it (L,), speeds along
        it (L,), clipped at 0, and the gaps (L,) between their boxes and this agent's along it."""
        c, t = self._scene(), obs.tracks
        others = t.valid[:, -1].copy()
        others[self.agent] = False
        if obs.influencer is not None:
            others[obs.influencer] = False
        index = np.flatnonzero(others)
        if not len(index):
            return np.zeros(0), np.zeros(0), np.zeros(0)
        xy = np.stack([t.x_m[index, -1], t.y_m[index, -1]], axis=1).astype(np.float64)  # (N, 2)
        s_m, off_m = route.project(xy)  # to the nearest route point (ROUTE_STEP_M apart), then along its segments
        for k in np.flatnonzero(off_m <= LEADER_LATERAL_M + ROUTE_STEP_M):
            s_m[k], lateral = RouteProgress(route, float(s_m[k])).project(float(xy[k, 0]), float(xy[k, 1]))
            off_m[k] = abs(lateral)
        s_self = self._route_progress(obs, route).s_m
        _, _, heading = route.pose_at(s_m)
        turn = np.abs(np.angle(np.exp(1j * (t.heading_rad[index, -1] - heading))))
        speed = np.hypot(t.vx_mps[index, -1], t.vy_mps[index, -1])
        gap_m = s_m - s_self - 0.5 * (c.length_m[self.agent] + c.length_m[index])
        keep = ((s_m > s_self) & (s_m - s_self <= LEADER_AHEAD_M) & (off_m <= LEADER_LATERAL_M) & (gap_m > 0.0)
                & ((turn <= LEADER_HEADING_RAD) | (speed < STANDING_MPS)))
        return s_m[keep], np.maximum(speed * np.cos(turn), 0.0)[keep], gap_m[keep]

    def _first_leader_conflict_s(self, obs: Observation, plan: Plan, route: Route | None,
                                 clearance_m: float) -> float:
        """When the plan first comes closer than `clearance_m` (or than its gap now, if smaller) behind
        an agent ahead on its route going on at constant speed; infinity when it never does."""
        if route is None or not self.config.clear_of_leaders:
            return np.inf
        lead_s, lead_v, gap_m = self._leaders(obs, route)
        if not len(lead_s):
            return np.inf
        times = plan.t_s[1:] - obs.t_s  # (T,)
        advance_m = np.cumsum(np.linalg.norm(np.diff(plan.xy_m, axis=0), axis=1))  # (T,) along the route from here
        room_m = gap_m[:, None] + lead_v[:, None] * times[None, :] - np.minimum(clearance_m, gap_m)[:, None]  # (L, T)
        hit = (advance_m[None, :] > room_m).any(axis=0)
        return float(times[int(np.argmax(hit))]) if hit.any() else np.inf

    def _first_conflict_s(self, obs: Observation, plan: Plan, route: Route | None = None,
                          clearance_m: float = CLEARANCE_M) -> float:
        """When the plan's footprint (its length grown by `clearance_m` at both ends, its width by
        `clearance_m` in all) first overlaps the influencer's plan at the same time, or (with
        `clear_of_leaders`) the plan first closes on an agent ahead on `route`; infinity when it stays
        clear (or there is nothing to check)."""
        c = self._scene()
        leaders_s = self._first_leader_conflict_s(obs, plan, route, clearance_m)
        influencer = obs.influencer
        if influencer is None or influencer not in obs.plans or influencer == self.agent:
            return leaders_s
        times = plan.t_s[1:]
        hit = obs.plans[influencer].hits_box(times, c.length_m[influencer], c.width_m[influencer], plan.xy_m[1:],
                                             plan.heading_rad[1:], c.length_m[self.agent] + 2 * clearance_m,
                                             c.width_m[self.agent] + clearance_m)
        return min(float(times[int(np.argmax(hit))] - obs.t_s) if hit.any() else np.inf, leaders_s)

    def _clear_of_plans(self, obs: Observation, prediction: AgentPrediction,
                        order: list[int]) -> tuple[int, str | None, Plan, Route | None]:
        """CLEAR_OF_PLANS: (mode, fallback name or None, plan, its route). The first candidate in `order`
        (then the fallbacks) that stays clear of the influencer's plan with the margin; else the first
        that stays clear of it without the margin; else the one whose first contact comes latest."""
        plans: list[tuple[int, str | None, Plan, Route | None]] = []
        for k in order:
            plans.append((k, None, *self._plan(obs, prediction.trajectories[k])))
            if np.isinf(self._first_conflict_s(obs, plans[-1][2], plans[-1][3])):
                return plans[-1]
        first_route = plans[0][3]
        for name, candidate in self._fallback_plans(obs, plans[0][2], first_route):
            plans.append((order[0], name, candidate, first_route))
            if np.isinf(self._first_conflict_s(obs, candidate, first_route)):
                return plans[-1]
        contact_s = [self._first_conflict_s(obs, candidate, route, clearance_m=0.0) for _, _, candidate, route in plans]
        return plans[int(np.argmax(contact_s))]  # the first of the latest (all clear: the first clear one)

    def finish(self, obs: Observation, prediction: AgentPrediction, debug: dict) -> PolicyOutput:
        """The plan from the model's samples (scene frame, the 80 steps after now)."""
        if self.route is not None:
            x, y, _, _ = obs.state(self.agent)
            self._route_progress(obs, self.route)  # (made here the first time)
            for progress in self.progress.values():
                progress.update(x, y)
        order = self._order(prediction)
        if self.config.mode is ModeChoice.CLEAR_OF_PLANS and self.sees_plans:
            chosen, fallback, plan, route = self._clear_of_plans(obs, prediction, order)
        else:
            chosen, fallback = order[0], None
            plan, route = self._plan(obs, prediction.trajectories[order[0]])
        self.route = route
        debug = dict(debug, chosen=chosen, fallback=fallback, modes_xy_m=prediction.trajectories,
                     mode_log_probs=prediction.log_probs)
        if route is not None and len(self.candidates) > 1:
            debug["route"] = route.spec.name
        return PolicyOutput(plan, debug)


class MarginalPolicy(LearnedPolicy):
    """Drives an agent by its marginal prediction. It ignores everyone's plans, so `CLEAR_OF_PLANS`
    acts as `MOST_LIKELY` for it."""

    name = "marginal"
    sees_plans = False

    def relation_item(self, obs: Observation) -> None:
        """No relation to ask the relation model about."""
        del obs

    def query(self, obs: Observation, relation_log_probs: np.ndarray | None = None,
              window: Scenario | None = None, base: SampleBase | None = None) -> tuple[MarginalQuery, dict]:
        other = self._other(obs)
        return MarginalQuery(self.window(obs, other), self.agent, other), {"conditioned_on": None}

    def act(self, observation: Observation) -> PolicyOutput:
        return act_batched([(self, observation)])[0]


class M2IReactorPolicy(LearnedPolicy):
    """The M2I reactor given the influencer's plan: the paper's relation gate and conditional predictor,
    or the plan-aware reactor model (`LearnedPolicyConfig.reactor`)."""

    name = "m2i"

    def __init__(self, predictor: M2IPredictor, config: LearnedPolicyConfig | None = None) -> None:
        super().__init__(predictor, config)
        if self.config.reactor is Reactor.PLAN_AWARE:
            predictor.require_reactor()

    def _conditioning(self, obs: Observation) -> int | None:
        """The influencer whose plan this reactor may condition on (None: predict marginally)."""
        influencer = obs.influencer
        return influencer if influencer is not None and influencer in obs.plans else None

    def relation_item(self, obs: Observation) -> tuple[Scenario, tuple[int, int]] | None:
        """The (window, ordered pair) the relation gate asks about, or None when there is no gate."""
        influencer = self._conditioning(obs)
        if influencer is None or not self.config.gate_by_relation or self.config.reactor is Reactor.PLAN_AWARE:
            return None
        return self.window(obs, influencer), (self.agent, influencer)

    def query(self, obs: Observation, relation_log_probs: np.ndarray | None = None,
              window: Scenario | None = None, base: SampleBase | None = None
              ) -> tuple[ConditionalQuery | PlanQuery | MarginalQuery, dict]:
        """The model query for this replan; with the gate on, `relation_log_probs` ((3,), the relation
        model's answer to `relation_item`, whose `window` is reused, and `base`, its prepared features,
        if given) decides whether to condition (computed here if not given)."""
        influencer = self._conditioning(obs)
        if influencer is None:
            other = self._other(obs)
            return MarginalQuery(self.window(obs, other), self.agent, other), {"conditioned_on": None}
        scene = window if window is not None else self.window(obs, influencer)
        debug: dict = {"conditioned_on": influencer}
        if self.config.reactor is Reactor.PLAN_AWARE:
            return PlanQuery(self._conditional_query(obs, scene, influencer, base)), debug
        if self.config.gate_by_relation:
            if relation_log_probs is None:
                relation_log_probs = self.predictor.relation_log_probs([(scene, (self.agent, influencer))],
                                                                       both_orders=GATE_BOTH_ORDERS)[0]
            relation = Relation.from_label(RelationLabel(int(np.argmax(relation_log_probs))), self.agent, influencer)
            debug["relation"] = str(relation)
            debug["relation_log_probs"] = relation_log_probs
            if relation.is_none or relation.reactor != self.agent:
                debug["conditioned_on"] = None
                return MarginalQuery(scene, self.agent, influencer, base), debug
        return self._conditional_query(obs, scene, influencer, base), debug

    def _conditional_query(self, obs: Observation, scene: Scenario, influencer: int,
                           base: SampleBase | None) -> ConditionalQuery:
        """This agent given the 80 positions the influencer's current plan holds after now."""
        dt = self._scene().dt_s
        times = obs.t_s + dt * np.arange(1, NUM_FUTURE_STEPS + 1)
        future_xy, covered = obs.plans[influencer].positions_at(times)
        return ConditionalQuery(scene, self.agent, influencer, future_xy, covered, base)

    def act(self, observation: Observation) -> PolicyOutput:
        return act_batched([(self, observation)])[0]


class PlanQuery(NamedTuple):
    """A query for the plan-aware reactor model (the same fields as the paper's conditional query)."""

    query: ConditionalQuery


def act_batched(items: Sequence[tuple[LearnedPolicy, Observation]]) -> list[PolicyOutput]:
    """Replan many learned policies with one forward per model (they must share a predictor): one
    plan-aware reactor forward for every plan-aware reactor; for the paper's reactors one relation
    forward for every gated one, then one conditional forward; one marginal forward."""
    if not items:
        return []
    predictor = items[0][0].predictor
    if any(policy.predictor is not predictor for policy, _ in items):
        raise SpecError("act_batched: the policies must share one M2IPredictor")
    asks = [policy.relation_item(obs) for policy, obs in items]  # type: ignore[attr-defined]
    gated = [i for i, ask in enumerate(asks) if ask is not None]
    # the relation sample and the trajectory sample of a gated reactor share one target and window:
    # their geometry is prepared once
    bases: list[SampleBase | None] = [None] * len(items)
    for i in gated:
        window, (agent, other) = asks[i]
        bases[i] = prepare_sample(window, agent, predictor.relation_features, other=other)
    relation_lp: list[np.ndarray | None] = [None] * len(items)
    gate = predictor.relation_log_probs([asks[i] for i in gated], [bases[i] for i in gated],
                                        both_orders=GATE_BOTH_ORDERS)
    for i, lp in zip(gated, gate):
        relation_lp[i] = lp
    queries = [policy.query(obs, relation_lp[i], asks[i][0] if asks[i] is not None else None,  # type: ignore[attr-defined]
                            bases[i]) for i, (policy, obs) in enumerate(items)]
    plan_aware = [i for i, (q, _) in enumerate(queries) if isinstance(q, PlanQuery)]
    conditional = [i for i, (q, _) in enumerate(queries) if isinstance(q, ConditionalQuery)]
    marginal = [i for i, (q, _) in enumerate(queries) if isinstance(q, MarginalQuery)]
    predictions: list[AgentPrediction | None] = [None] * len(items)
    for i, p in zip(conditional, predictor.conditionals([queries[i][0] for i in conditional])):
        predictions[i] = p
    for i, response in zip(plan_aware, predictor.responses([queries[i][0].query for i in plan_aware])):
        policy = items[i][0]
        predictions[i] = response.prediction
        relation = Relation.from_label(RelationLabel(int(np.argmax(response.relation_log_probs))), policy.agent,
                                       queries[i][0].query.influencer)
        queries[i][1].update(relation=str(relation), relation_log_probs=response.relation_log_probs)
    for i, p in zip(marginal, predictor.marginals([queries[i][0] for i in marginal])):
        predictions[i] = p
    return [policy.finish(obs, predictions[i], queries[i][1])  # type: ignore[arg-type]
            for i, (policy, obs) in enumerate(items)]
