"""What-if scene specs (TOML) -> `SimScene`.

A spec names the road family, the agents (route, where on it, how fast, optional driver
parameters and size), which agent is the influencer and which the reactor, the policies of the
others, the influencer's plan and the horizon:

    name = "unprotected-left"
    family = "intersection"
    horizon_s = 8.0
    seed = 3                      # draws the driver parameters a spec does not give

    [[agents]]
    name = "oncoming"
    route = "arm2-straight"
    s_m = 85.0                    # arc length along the route "now", metres
    speed_mps = 11.0
    role = "influencer"

    [[agents]]
    name = "left-turner"
    route = "arm0-left"
    s_m = 83.0
    speed_mps = 8.0
    role = "reactor"
    policy = "m2i"                # the default reactor policy (commands may override it)

    [plan]                        # the influencer's plan
    kind = "oracle"               # what the oracle driver does in this scene ...
    # kind = "profile"            # ... or a speed profile along its route:
    # times_s = [0.0, 2.0, 3.0]; speeds_mps = [11.0, 11.0, 0.0]

Other agents take `role = "other"` (the default) and `policy = "oracle" | "idm" | "cv"`.
`[[relations]]` entries (`influencer = "name"`, `reactor = "name"`) add influence edges beyond the
pair (chains of reactors). The history (the 1 s before "now") is each agent's constant-speed
approach along its route. Any error names the file, the field and why.

A `signalised` spec (the intersection's roads under traffic signals) needs a `[signals]` table: `green_s`
(each phase's green), optional `amber_s` (3), `all_red_s` (1) and `offset_s` (where in the two-phase cycle,
arms 0 and 2 first, the history's first step falls; 0); the oracle drivers stop at red and amber
(`scenario.synthetic.signals`).

A spec with a `[womd]` table instead runs a real scene from a WOMD file (see `_womd_scene`).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.policies.perturbations import PerturbationContext
from m2i_sim.policies.plan import Plan
from m2i_sim.policies.types import SceneContext, SyntheticRoutes
from m2i_sim.scenario.synthetic.signals import SignalPlan
from m2i_sim.scenario.synthetic.signals import traffic_lights as signal_lights
from m2i_sim.scenario.synthetic.generator import (
    FAMILY_CONFIGS,
    SceneSetup,
    Simulation,
    simulate,
    tracks_from_simulation,
)
from m2i_sim.scenario.synthetic.layouts import Family, layout_for
from m2i_sim.scenario.synthetic.oracle import BehaviourSpec, DriverParams
from m2i_sim.scenario.synthetic.routes import RouteTables, route_tables
from m2i_sim.scenario.types import CURRENT_INDEX, DT_S, AgentType, Relation
from m2i_sim.sim.scene import PolicyKind, SimScene
from m2i_sim.sim.womd_scene import (
    DEFAULT_HORIZON_S,
    TRAFFIC_POLICIES,
    scene_from_womd,
    womd_scenario,
    womd_scenario_ids,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PLAN_EXTRA_S = 8.0  # plans reach this far past the horizon, so a reactor near the end still sees 8 s ahead
DEFAULT_LENGTH_M, DEFAULT_WIDTH_M = 4.7, 1.9
ROLES = ("influencer", "reactor", "other")
DRIVER_FIELDS = tuple(f.name for f in dataclasses.fields(DriverParams))


class _Table:
    """Typed reads from one TOML table; every error names the file and the field."""

    def __init__(self, data: Mapping[str, Any], where: str, allowed: tuple[str, ...]) -> None:
        self.data, self.where = data, where
        unknown = sorted(set(data) - set(allowed))
        if unknown:
            raise SpecError(f"{self.field(unknown[0])}: unknown field (known: {', '.join(allowed)})")

    def field(self, key: str) -> str:
        """How errors name a field: `file: key` at the top level, `file: table.key` inside a table."""
        return f"{self.where} {key}" if self.where.endswith(":") else f"{self.where}.{key}"

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ..., *, positive: bool = False) -> Any:
        if key not in self.data:
            if default is ...:
                raise SpecError(f"{self.field(key)}: missing")
            return default
        value = self.data[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise SpecError(f"{self.field(key)}: expected {names}, got {type(value).__name__} {value!r}")
        if isinstance(value, float) and not np.isfinite(value):
            raise SpecError(f"{self.field(key)}: expected a finite number, got {value}")
        if positive and value <= 0:
            raise SpecError(f"{self.field(key)}: expected a positive value, got {value}")
        return value

    def numbers(self, key: str) -> np.ndarray:
        value = self.get(key, list)
        if not value or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            raise SpecError(f"{self.field(key)}: expected a non-empty list of numbers")
        arr = np.asarray(value, np.float64)
        if not np.isfinite(arr).all():
            raise SpecError(f"{self.field(key)}: expected finite numbers")
        return arr


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    name: str
    route: int
    s_m: float
    speed_mps: float
    role: str
    policy: PolicyKind
    length_m: float
    width_m: float
    driver: Mapping[str, float]


def _agent(raw: Any, k: int, where: str, tables: RouteTables) -> AgentSpec:
    at = f"{where}: agents[{k}]"
    if not isinstance(raw, Mapping):
        raise SpecError(f"{at}: expected a table")
    t = _Table(raw, at, ("name", "route", "s_m", "speed_mps", "role", "policy", "length_m", "width_m") + DRIVER_FIELDS)
    route_name = t.get("route", str)
    try:
        route = tables.route_index(route_name)
    except KeyError:
        known = ", ".join(r.spec.name for r in tables.routes)
        raise SpecError(f"{at}.route: unknown route {route_name!r} (known: {known})") from None
    s_m = t.get("s_m", float)
    if not 0.0 <= s_m < tables.routes[route].length_m:
        raise SpecError(f"{at}.s_m: {s_m} is not on the route (0 to {tables.routes[route].length_m:.0f} m)")
    speed = t.get("speed_mps", float)
    if speed < 0:
        raise SpecError(f"{at}.speed_mps: expected >= 0, got {speed}")
    role = t.get("role", str, "other")
    if role not in ROLES:
        raise SpecError(f"{at}.role: expected one of {', '.join(ROLES)}, got {role!r}")
    default_policy = "m2i" if role == "reactor" else "oracle"
    policy = PolicyKind.parse(t.get("policy", str, default_policy), f"{at}.policy")
    if policy is PolicyKind.LOG:
        raise SpecError(f"{at}.policy: a synthetic spec has no log to replay")
    driver = {name: t.get(name, (int, float) if name == "reaction_steps" else float, None, positive=True)
              for name in DRIVER_FIELDS}
    return AgentSpec(t.get("name", str, f"agent{k}"), route, s_m, speed, role, policy,
                     t.get("length_m", float, DEFAULT_LENGTH_M, positive=True),
                     t.get("width_m", float, DEFAULT_WIDTH_M, positive=True),
                     {n: v for n, v in driver.items() if v is not None})


def _driver_params(agents: list[AgentSpec], family: Family, seed: int) -> DriverParams:
    drawn = DriverParams.sample(np.random.default_rng(np.random.SeedSequence([0x5BEC, seed])), len(agents),
                                FAMILY_CONFIGS[family].speed_range_mps)
    fields = {}
    for name in DRIVER_FIELDS:
        values = getattr(drawn, name).copy()
        for a, agent in enumerate(agents):
            if name in agent.driver:
                values[a] = agent.driver[name]
        fields[name] = values
    fields["reaction_steps"] = fields["reaction_steps"].astype(np.int64)
    return DriverParams(**fields)


def _history(agents: list[AgentSpec], tables: RouteTables) -> Simulation:
    """(11, A) constant-speed approach along each route, ending at the spec's state."""
    t = (np.arange(CURRENT_INDEX + 1) - CURRENT_INDEX) * DT_S  # (11,) -1.0 .. 0
    s0 = np.array([a.s_m for a in agents])
    v0 = np.array([a.speed_mps for a in agents])
    s = np.maximum(s0[None, :] + v0[None, :] * t[:, None], 0.0)
    return Simulation(s, np.repeat(v0[None, :], len(t), axis=0))


def route_plan(tables: RouteTables, route: int, t_s: np.ndarray, s_m: np.ndarray, v_mps: np.ndarray) -> Plan:
    """A plan along a route from timed arc lengths and speeds."""
    x, y, heading = tables.routes[route].pose_at(s_m)
    return Plan(t_s, x, y, heading, v_mps)


def _profile_plan(t: _Table, agent: AgentSpec, tables: RouteTables, horizon_s: float) -> Plan:
    times, speeds = t.numbers("times_s"), t.numbers("speeds_mps")
    if times.shape != speeds.shape:
        raise SpecError(f"{t.where}.speeds_mps: expected {len(times)} values (one per time), got {len(speeds)}")
    if times[0] != 0.0 or (np.diff(times) <= 0).any():
        raise SpecError(f"{t.where}.times_s: expected strictly increasing times starting at 0.0")
    if (speeds < 0).any():
        raise SpecError(f"{t.where}.speeds_mps: expected speeds >= 0")
    grid = np.arange(0.0, horizon_s + PLAN_EXTRA_S + 1e-9, DT_S)
    v = np.interp(grid, times, speeds)  # held after the last knot
    s = agent.s_m + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT_S)])
    length = tables.routes[agent.route].length_m
    s = np.minimum(s, length)
    v = np.where(s >= length, 0.0, v)
    return route_plan(tables, agent.route, grid, s, v)


def oracle_simulation(scene_setup: SceneSetup, tables: RouteTables, history: Simulation, steps_after_now: int,
                      forced_s_m: dict[int, np.ndarray] | None = None) -> Simulation:
    """The oracle driving everyone from the history (all rows up to now), with `forced_s_m` agents
    following prescribed arc lengths ((history + steps_after_now,) each)."""
    return simulate(scene_setup, tables, history.s_m.shape[0] + steps_after_now, forced_s_m, history)


def oracle_plan(setup: SceneSetup, tables: RouteTables, history: Simulation, agent: int, horizon_steps: int,
                driver_scale: Mapping[str, float] | None = None) -> Plan:
    """What the oracle driver makes `agent` do from the history on (everyone driven by the oracle),
    over the horizon plus `PLAN_EXTRA_S`; `driver_scale` multiplies its driver parameters
    (e.g. {"critical_gap_s": 0.5} for a bolder driver)."""
    if driver_scale:
        fields = {}
        for name in DRIVER_FIELDS:
            values = getattr(setup.driver, name).copy()
            if name in driver_scale:
                values[agent] = values[agent] * driver_scale[name]
            fields[name] = values
        setup = dataclasses.replace(setup, driver=DriverParams(**fields))
    extra = horizon_steps + round(PLAN_EXTRA_S / DT_S)
    sim = oracle_simulation(setup, tables, history, extra)
    t = (np.arange(CURRENT_INDEX, sim.s_m.shape[0]) - CURRENT_INDEX) * DT_S
    route = int(setup.route_index[agent])
    return route_plan(tables, route, t, sim.s_m[CURRENT_INDEX:, agent], sim.v_mps[CURRENT_INDEX:, agent])


def perturbation_context(scene: SimScene) -> PerturbationContext:
    """The road-aware perturbations' view of a scene: its routes by name, and the oracle re-driving
    the influencer (for synthetic scenes)."""
    synthetic = scene.context.synthetic
    if synthetic is None:
        return PerturbationContext()
    routes = {route.spec.name: route for route in synthetic.tables.routes}

    def replan(change: Mapping[str, float]) -> Plan:
        scale = {"critical_gap_s": float(change.get("critical_gap_factor", 1.0))}
        return oracle_plan(synthetic.setup, synthetic.tables, synthetic.history, scene.influencer,
                           scene.horizon_steps, scale)

    return PerturbationContext(routes=routes, replan=replan)


def load_spec(path: str | Path) -> SimScene:
    """Read and validate a spec file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpecError(f"{path}: no such spec file") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise SpecError(f"{path}: not valid TOML ({err})") from None
    return scene_from_spec(data, str(path))


WOMD_TOP_FIELDS = ("name", "description", "womd", "horizon_s")
WOMD_FIELDS = ("file", "scenario_id", "influencer", "reactor", "horizon_s", "traffic")


def _womd_scene(data: Mapping[str, Any], where: str) -> SimScene:
    """A real scene from a spec with a `[womd]` table (no `family`, `agents`, `plan`, ...):

        name = "ped-crossing"             # optional (default: the spec file's name)
        [womd]
        file = "../data/womd/womd_scenario_input.tfrecord"   # relative to the spec file, or absolute
        scenario_id = "ee519cf571686d19"
        influencer = 2694                 # optional track ids (default: the interacting pair,
        reactor = 625                     #   ordered by its relation; see sim.womd_scene)
        horizon_s = 8.0                   # optional, here or at the top level; at most the log's 8 s
        traffic = "log"                   # optional: "log" (replay), or "idm" / "oracle" (reactive traffic)

    The influencer follows its logged future, the other agents replay their logs (with `traffic`
    "idm" or "oracle", that policy drives every routed vehicle that moves in its log), the reactor's
    policy is m2i (commands may override it). See `sim.womd_scene.scene_from_womd`.
    """
    for key in ("family", "agents", "plan", "relations", "seed"):
        if key in data:
            raise SpecError(f"{where}: {key}: not allowed with [womd] (a real scene takes its road, agents and "
                            f"the influencer's plan from the file)")
    top = _Table(data, f"{where}:", WOMD_TOP_FIELDS)
    table = _Table(top.get("womd", dict), f"{where}: womd", WOMD_FIELDS)
    if "horizon_s" in data and "horizon_s" in table.data:
        raise SpecError(f"{where}: womd.horizon_s: given twice (here and at the top level)")
    at = table if "horizon_s" in table.data else top
    horizon_s = at.get("horizon_s", float, DEFAULT_HORIZON_S, positive=True)
    file = Path(table.get("file", str)).expanduser()
    if not file.is_absolute():
        file = Path(where).parent / file
    if not file.exists():
        raise SpecError(f"{table.field('file')}: no such file or directory: {file}")
    if "scenario_id" not in table.data:
        found = ", ".join(womd_scenario_ids(file)) or "no scenario"
        raise SpecError(f"{table.field('scenario_id')}: missing (the file holds: {found})")
    scenario_id = table.get("scenario_id", str)
    pair = {key: table.get(key, int, None) for key in ("influencer", "reactor")}
    traffic_name = table.get("traffic", str, PolicyKind.LOG.value)
    choices = {k.value: k for k in TRAFFIC_POLICIES}
    if traffic_name not in choices:
        raise SpecError(f"{table.field('traffic')}: expected one of {', '.join(choices)}, got {traffic_name!r}")
    name = top.get("name", str, Path(where).stem)
    try:
        scenario = womd_scenario(file, scenario_id)
        return scene_from_womd(scenario, influencer=pair["influencer"], reactor=pair["reactor"],
                               horizon_s=horizon_s, traffic=choices[traffic_name], name=name,
                               source=f"{where} ({scenario.source}#{scenario_id})")
    except SpecError as err:  # "<field>: why" from the loader -> "<file>: womd.<field>: why"
        message = str(err)
        raise SpecError((at if message.startswith("horizon_s") else table).field(message)) from None


def _signals(top: _Table, family: Family, where: str) -> SignalPlan | None:
    """The `[signals]` table of a signalised spec (required there, refused elsewhere)."""
    if family is not Family.SIGNALISED:
        if "signals" in top.data:
            raise SpecError(f"{top.field('signals')}: only the signalised family has traffic signals")
        return None
    if "signals" not in top.data:
        raise SpecError(f"{top.field('signals')}: missing (a signalised scene needs green_s, and may give "
                        f"amber_s, all_red_s, offset_s)")
    table = _Table(top.get("signals", dict), f"{where}: signals", ("green_s", "amber_s", "all_red_s", "offset_s"))
    defaults = SignalPlan(green_s=1.0)
    try:
        return SignalPlan(green_s=table.get("green_s", float, positive=True),
                          amber_s=table.get("amber_s", float, defaults.amber_s, positive=True),
                          all_red_s=table.get("all_red_s", float, defaults.all_red_s),
                          offset_s=table.get("offset_s", float, defaults.offset_s))
    except SpecError as err:
        message = str(err)
        raise SpecError(message if message.startswith(where) else f"{where}: {message}") from None


def scene_from_spec(data: Mapping[str, Any], where: str = "spec") -> SimScene:
    """A `SimScene` from a parsed spec (see the module docstring for the fields; a spec with a
    `[womd]` table is a real scene, see `_womd_scene`)."""
    if "womd" in data:
        return _womd_scene(data, where)
    top = _Table(data, f"{where}:", ("name", "description", "family", "horizon_s", "seed", "agents", "plan",
                                     "relations", "signals"))
    family_name = top.get("family", str)
    try:
        family = Family.parse(family_name)
    except SpecError as err:
        raise SpecError(f"{where}: {err}") from None
    horizon_s = top.get("horizon_s", float, 8.0, positive=True)
    horizon_steps = round(horizon_s / DT_S)
    seed = top.get("seed", int, 0)
    tables = route_tables(family)
    raw_agents = top.get("agents", list)
    if len(raw_agents) < 2:
        raise SpecError(f"{where}: agents: expected at least two agents (the influencer and the reactor)")
    agents = [_agent(raw, k, where, tables) for k, raw in enumerate(raw_agents)]
    names = [a.name for a in agents]
    if len(set(names)) != len(names):
        raise SpecError(f"{where}: agents: agent names must be unique, got {names}")
    for role in ("influencer", "reactor"):
        count = sum(a.role == role for a in agents)
        if count != 1:
            raise SpecError(f"{where}: agents: expected exactly one agent with role = {role!r}, got {count}")
    influencer = next(k for k, a in enumerate(agents) if a.role == "influencer")
    reactor = next(k for k, a in enumerate(agents) if a.role == "reactor")

    relations = [Relation(influencer, reactor)]
    for k, raw in enumerate(top.get("relations", list, [])):
        at = f"{where}: relations[{k}]"
        if not isinstance(raw, Mapping):
            raise SpecError(f"{at}: expected a table")
        t = _Table(raw, at, ("influencer", "reactor"))
        ends = []
        for key in ("influencer", "reactor"):
            name = t.get(key, str)
            if name not in names:
                raise SpecError(f"{at}.{key}: no agent named {name!r} (agents: {', '.join(names)})")
            ends.append(names.index(name))
        if ends[0] == ends[1]:
            raise SpecError(f"{at}: an agent cannot influence itself")
        relations.append(Relation(*ends))

    route_index = np.array([a.route for a in agents], np.int64)
    length = np.array([a.length_m for a in agents])
    width = np.array([a.width_m for a in agents])
    history = _history(agents, tables)
    setup = SceneSetup(family=family, route_index=route_index, s0_m=history.s_m[0], v0_mps=history.v_mps[0],
                       length_m=length, width_m=width, driver=_driver_params(agents, family, seed),
                       behaviour=BehaviourSpec(), pair=(influencer, reactor),
                       signals=_signals(top, family, where))

    raw_plan = top.get("plan", dict, {"kind": "oracle"})
    plan_table = _Table(raw_plan, f"{where}: plan", ("kind", "times_s", "speeds_mps"))
    kind = plan_table.get("kind", str)
    if kind == "profile":
        plan = _profile_plan(plan_table, agents[influencer], tables, horizon_s)
    elif kind == "oracle":
        plan = oracle_plan(setup, tables, history, influencer, horizon_steps)
    else:
        raise SpecError(f"{where}: plan.kind: expected 'oracle' or 'profile', got {kind!r}")

    layout = layout_for(family)
    routes = tuple(tables.routes[r] for r in route_index)
    synthetic = SyntheticRoutes(tables, setup, history)
    context = SceneContext(road=layout.road_map, length_m=length.astype(np.float32), width_m=width.astype(np.float32),
                           agent_type=np.full(len(agents), int(AgentType.VEHICLE), np.int8), routes=routes,
                           dt_s=DT_S, current_index=CURRENT_INDEX, synthetic=synthetic, oracle=synthetic,
                           traffic_lights=None if setup.signals is None else signal_lights(
                               setup.signals, layout, 0, history.s_m.shape[0] + horizon_steps, DT_S))
    return SimScene(name=top.get("name", str, Path(where).stem), context=context, network=layout.network,
                    history=tracks_from_simulation(setup, tables, history, first_step=0, dtype=np.float64),
                    influencer=influencer, reactor=reactor, influencer_plan=plan, relations=tuple(relations),
                    policies=tuple(a.policy for a in agents), names=tuple(names), horizon_steps=horizon_steps,
                    source=where)
