"""Counterfactual perturbations of a plan: named, composable, serialisable `Plan -> Plan` maps.

Most keep the plan's path and change when the agent is where on it (its arc length over time,
s(t)): a delay or advance, a speed scale, a stop-and-wait at an arc length, a hard brake at a
time. Others move the path: a lateral offset, another route of the road; and one re-drives the
influencer with a bolder or more timid gap acceptance (the oracle). Transitions are smooth, and the result is checked: a plan whose acceleration leaves the
kinematic limit raises `InfeasiblePlanError` naming the perturbation, instead of being produced.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.plan import Plan
from m2i_sim.scenario.synthetic.routes import ROUTE_STEP_M, Route
from m2i_sim.scenario.types import ACCEL_LIMIT_MPS2, DT_S


class InfeasiblePlanError(SpecError):
    """A perturbation asked for more than a vehicle can do."""


@dataclasses.dataclass(frozen=True, eq=False)
class PerturbationContext:
    """What the road-aware perturbations need of the scene.

    routes: the routes the influencer may take, by name (for `AlternateRoute`);
    replan: re-drives the influencer with changed driver parameters and returns its new plan
      (the oracle, for `GapAcceptance`), or None where the scene has no oracle.
    """

    routes: Mapping[str, Route] = dataclasses.field(default_factory=dict)
    replan: Callable[[Mapping[str, float]], Plan] | None = None


def _path(plan: Plan) -> tuple[np.ndarray, np.ndarray]:
    """(T,) cumulative arc length of the plan's points and (T,) its s(t) (the same numbers)."""
    step = np.linalg.norm(np.diff(plan.xy_m, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    return s, s


def retime(plan: Plan, t_s: np.ndarray, s_m: np.ndarray, what: str) -> Plan:
    """The plan's path driven with arc lengths `s_m` at times `t_s` (checked for feasibility)."""
    path_s, _ = _path(plan)
    s = np.clip(s_m, 0.0, path_s[-1])
    speed = np.gradient(s, t_s)
    accel = np.gradient(speed, t_s)
    worst = float(np.abs(accel).max()) if len(accel) else 0.0
    if worst > ACCEL_LIMIT_MPS2:
        k = int(np.argmax(np.abs(accel)))
        raise InfeasiblePlanError(f"{what}: needs {worst:.1f} m/s^2 at t = {t_s[k]:.1f} s, above the "
                                  f"{ACCEL_LIMIT_MPS2} m/s^2 limit")
    return along_path(plan, t_s, s, np.maximum(speed, 0.0))


def along_path(plan: Plan, t_s: np.ndarray, s_m: np.ndarray, speed_mps: np.ndarray) -> Plan:
    """The plan's path driven with arc lengths `s_m` (from its first point, clipped to its length)
    and speeds `speed_mps` at times `t_s`, unchecked."""
    path_s, _ = _path(plan)
    s = np.clip(s_m, 0.0, path_s[-1])
    # np.interp needs increasing x; stationary stretches of the path repeat an arc length.
    keep = np.concatenate([[True], np.diff(path_s) > 1e-9])
    xs, ys, hs = plan.x_m[keep], plan.y_m[keep], plan.heading_rad[keep]
    ps = path_s[keep]
    return Plan(t_s, np.interp(s, ps, xs), np.interp(s, ps, ys), np.interp(s, ps, hs), speed_mps)


def _grid(plan: Plan) -> np.ndarray:
    return np.arange(plan.start_s, plan.end_s + 1e-9, DT_S)


def _s_of_t(plan: Plan, t: np.ndarray) -> np.ndarray:
    path_s, _ = _path(plan)
    return np.interp(t, plan.t_s, path_s)


def _warp(plan: Plan, t: np.ndarray, warped: np.ndarray, what: str) -> Plan:
    """The plan re-timed so that at time t the agent is where it was at time warped(t); a faster
    plan ends where the original runs out (it is not stretched past its end)."""
    keep = warped <= plan.end_s + 1e-9
    if keep.sum() < 2:
        raise InfeasiblePlanError(f"{what}: nothing of the plan is left")
    return retime(plan, t[keep], _s_of_t(plan, warped[keep]), what)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """Base: `apply(plan)`; `name` and `as_dict()` identify it in tables and files."""

    kind: ClassVar[str] = "identity"

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        return plan

    @property
    def name(self) -> str:
        fields = ",".join(f"{f.name}={getattr(self, f.name):g}" for f in dataclasses.fields(self))
        return f"{self.kind}({fields})" if fields else self.kind

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **dataclasses.asdict(self)}


@dataclasses.dataclass(frozen=True)
class TimeShift(Perturbation):
    """Arrive `delay_s` later everywhere along the path (negative: earlier), after a smooth
    transition of `transition_s` (at least 1.5 x |delay| so the agent never has to reverse)."""

    kind: ClassVar[str] = "delay"
    delay_s: float = 0.0
    transition_s: float = 0.0  # 0: max(3 s, 2.5 |delay|)

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        t = _grid(plan)
        span = self.transition_s or max(3.0, 2.5 * abs(self.delay_s))
        if span <= 1.5 * abs(self.delay_s):
            raise InfeasiblePlanError(f"{self.name}: the transition must last more than 1.5 x the delay")
        warped = t - self.delay_s * _smoothstep((t - plan.start_s) / span)
        return _warp(plan, t, warped, self.name)


@dataclasses.dataclass(frozen=True)
class SpeedScale(Perturbation):
    """Drive the path `factor` times as fast, reached smoothly over `ramp_s`."""

    kind: ClassVar[str] = "speed"
    factor: float = 1.0
    ramp_s: float = 2.0

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        if self.factor <= 0:
            raise SpecError(f"{self.name}: the factor must be positive")
        t = _grid(plan)
        rate = 1.0 + (self.factor - 1.0) * _smoothstep((t - plan.start_s) / max(self.ramp_s, DT_S))
        warped = plan.start_s + np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * DT_S)])
        return _warp(plan, t, warped, self.name)


def _speed_follow(plan: Plan, cap_fn, decel_mps2: float, accel_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Integrate a 1-D speed that follows the plan's speed at each arc length, capped by
    `cap_fn(t, s, v) -> max speed`, with bounded acceleration and braking."""
    t = _grid(plan)
    path_s, _ = _path(plan)
    orig_s = _s_of_t(plan, t)
    plan_v = np.gradient(orig_s, t)
    s, v = np.zeros_like(t), np.zeros_like(t)
    v[0] = plan_v[0]
    for k in range(len(t) - 1):
        # The speed the original plan has at this arc length (time of first reaching it).
        k_orig = min(int(np.searchsorted(orig_s, s[k], side="right")), len(t) - 1)
        want = min(plan_v[k_orig], cap_fn(t[k], s[k], v[k]))
        a = np.clip((want - v[k]) / DT_S, -decel_mps2, accel_mps2)
        v[k + 1] = max(v[k] + a * DT_S, 0.0)
        s[k + 1] = min(s[k] + 0.5 * (v[k] + v[k + 1]) * DT_S, path_s[-1])
    return t, s


@dataclasses.dataclass(frozen=True)
class StopAndWait(Perturbation):
    """Stop at `at_m` metres along the path (braking at up to `decel_mps2`), wait `wait_s`, go on
    (accelerating at up to `accel_mps2` back to the plan's speeds)."""

    kind: ClassVar[str] = "stop"
    at_m: float = 20.0
    wait_s: float = 2.0
    decel_mps2: float = 4.0
    accel_mps2: float = 2.5

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        state = {"stopped_at": None}

        def cap(t: float, s: float, v: float) -> float:
            if state["stopped_at"] is None:
                if s >= self.at_m - 0.05 and v < 0.05:
                    state["stopped_at"] = t
                else:
                    # Brake on a profile one step ahead, at 90% of the limit, so the stop is not overshot.
                    return float(np.sqrt(2.0 * 0.9 * self.decel_mps2 * max(self.at_m - s - v * DT_S, 0.0)))
            return 0.0 if t < state["stopped_at"] + self.wait_s else np.inf

        stopping_m = plan.speed_mps[0] ** 2 / (2 * self.decel_mps2)
        if self.at_m < stopping_m * 0.999:
            raise InfeasiblePlanError(f"{self.name}: stopping from {plan.speed_mps[0]:.1f} m/s at {self.decel_mps2} "
                                      f"m/s^2 takes {stopping_m:.1f} m, more than {self.at_m} m")
        t, s = _speed_follow(plan, cap, self.decel_mps2, self.accel_mps2)
        return retime(plan, t, s, self.name)


@dataclasses.dataclass(frozen=True)
class HardBrake(Perturbation):
    """Brake at `decel_mps2` from `at_s` (scene time) down to `to_speed_mps`, hold it for `hold_s`,
    then go on (accelerating at up to `accel_mps2` back to the plan's speeds)."""

    kind: ClassVar[str] = "brake"
    at_s: float = 2.0
    decel_mps2: float = 6.0
    to_speed_mps: float = 0.0
    hold_s: float = 1.0
    accel_mps2: float = 2.5

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        if self.decel_mps2 > ACCEL_LIMIT_MPS2:
            raise InfeasiblePlanError(f"{self.name}: braking at {self.decel_mps2} m/s^2 is above the "
                                      f"{ACCEL_LIMIT_MPS2} m/s^2 limit")
        state = {"reached": None}

        def cap(t: float, s: float, v: float) -> float:
            if t < self.at_s:
                return np.inf
            if state["reached"] is None and v <= self.to_speed_mps + 0.05:
                state["reached"] = t
            if state["reached"] is None or t < state["reached"] + self.hold_s:
                return self.to_speed_mps
            return np.inf

        t, s = _speed_follow(plan, cap, self.decel_mps2, self.accel_mps2)
        return retime(plan, t, s, self.name)


@dataclasses.dataclass(frozen=True)
class LateralOffset(Perturbation):
    """Drive `offset_m` to the left of the plan's path (negative: right), blended in over `ramp_s`."""

    kind: ClassVar[str] = "offset"
    offset_m: float = 0.5
    ramp_s: float = 2.0

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        blend = self.offset_m * _smoothstep((plan.t_s - plan.start_s) / max(self.ramp_s, DT_S))  # (T,)
        left = np.stack([-np.sin(plan.heading_rad), np.cos(plan.heading_rad)], axis=-1)
        xy = plan.xy_m + blend[:, None] * left
        moved = Plan.from_positions(plan.t_s, xy, heading0_rad=float(plan.heading_rad[0]))
        lateral_accel = np.abs(np.gradient(np.gradient(blend, plan.t_s), plan.t_s))
        if lateral_accel.max() > ACCEL_LIMIT_MPS2:
            raise InfeasiblePlanError(f"{self.name}: the offset needs {lateral_accel.max():.1f} m/s^2 sideways")
        return Plan(moved.t_s, moved.x_m, moved.y_m, moved.heading_rad, plan.speed_mps)


@dataclasses.dataclass(frozen=True)
class AlternateRoute(Perturbation):
    """Drive the same speed profile (arc length over time) along another route of the road, e.g.
    another exit from the same approach. Needs the scene's routes (a `PerturbationContext`)."""

    kind: ClassVar[str] = "route"
    route: str = ""

    @property
    def name(self) -> str:
        return f"route({self.route})"

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        routes = context.routes if context is not None else {}
        if self.route not in routes:
            known = ", ".join(routes) or "none: this scene has no routes"
            raise SpecError(f"{self.name}: unknown route {self.route!r} (known: {known})")
        route = routes[self.route]
        s0, lateral = (float(v) for v in route.project(plan.xy_m[0]))
        if lateral > 2.0:
            raise SpecError(f"{self.name}: the route does not pass where the plan starts ({lateral:.1f} m away)")
        path_s, _ = _path(plan)
        s = s0 + path_s
        if s[-1] > route.length_m:
            keep = s <= route.length_m
            s, t, speed = s[keep], plan.t_s[keep], plan.speed_mps[keep]
        else:
            t, speed = plan.t_s, plan.speed_mps
        x, y, heading = route.pose_at(s)
        curvature = np.abs(np.interp(s, np.arange(len(route.curvature_1pm)) * ROUTE_STEP_M, route.curvature_1pm))
        lateral_accel = speed**2 * curvature
        if lateral_accel.max() > ACCEL_LIMIT_MPS2:
            k = int(np.argmax(lateral_accel))
            raise InfeasiblePlanError(f"{self.name}: {speed[k]:.1f} m/s through its curve needs "
                                      f"{lateral_accel[k]:.1f} m/s^2 sideways")
        return Plan(t, x, y, heading, speed)


@dataclasses.dataclass(frozen=True)
class GapAcceptance(Perturbation):
    """A bolder (factor < 1) or more timid (> 1) influencer: its critical gap scaled, the plan
    re-driven by the oracle. Needs a scene with an oracle (a `PerturbationContext.replan`)."""

    kind: ClassVar[str] = "gap"
    factor: float = 0.5

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        if self.factor <= 0:
            raise SpecError(f"{self.name}: the factor must be positive")
        if context is None or context.replan is None:
            raise SpecError(f"{self.name}: needs a scene whose influencer the oracle can re-drive")
        return context.replan({"critical_gap_factor": self.factor})


@dataclasses.dataclass(frozen=True)
class Compose(Perturbation):
    """Several perturbations applied in order."""

    kind: ClassVar[str] = "compose"
    parts: tuple[Perturbation, ...] = ()

    def apply(self, plan: Plan, context: PerturbationContext | None = None) -> Plan:
        for part in self.parts:
            plan = part.apply(plan, context)
        return plan

    @property
    def name(self) -> str:
        return "+".join(p.name for p in self.parts) or "identity"

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "parts": [p.as_dict() for p in self.parts]}


PERTURBATIONS: dict[str, type[Perturbation]] = {
    cls.kind: cls for cls in (Perturbation, TimeShift, SpeedScale, StopAndWait, HardBrake, LateralOffset,
                              AlternateRoute, GapAcceptance)}


def perturbation_from_dict(data: dict[str, Any], where: str = "perturbation") -> Perturbation:
    """The inverse of `as_dict` (errors name the field)."""
    if not isinstance(data, dict) or "kind" not in data:
        raise SpecError(f"{where}: expected a table with a 'kind'")
    kind = data["kind"]
    if kind == "compose":
        parts: Sequence[Any] = data.get("parts", [])
        return Compose(tuple(perturbation_from_dict(p, f"{where}.parts[{i}]") for i, p in enumerate(parts)))
    cls = PERTURBATIONS.get(kind)
    if cls is None:
        raise SpecError(f"{where}.kind: unknown perturbation {kind!r} (known: {', '.join(PERTURBATIONS)}, compose)")
    names = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(data) - names - {"kind"})
    if extra:
        raise SpecError(f"{where}.{extra[0]}: not a field of {kind} (fields: {', '.join(sorted(names))})")
    values: dict[str, Any] = {}
    for key in names & set(data):
        value = data[key]
        if cls is AlternateRoute:
            if not isinstance(value, str):
                raise SpecError(f"{where}.{key}: expected a route name, got {value!r}")
            values[key] = value
            continue
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
            raise SpecError(f"{where}.{key}: expected a finite number, got {value!r}")
        values[key] = float(value)
    return cls(**values)
