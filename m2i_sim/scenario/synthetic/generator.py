"""Synthetic interactive scenes: sample a setup, drive it with the oracle, check it, label it.

A scene is 9.1 s at 10 Hz (11 history + 80 future steps) on one family's road, with one
designated interacting pair whose routes conflict (or who follow each other), plus other
traffic. One of the pair gets a randomised scripted behaviour (free flow, hesitation, stop
before the conflict, late braking, speed-up), so the other's future depends on it. Scenes that
are not physically clean (overlapping boxes, accelerations beyond the vehicle limit, running
off the end of a route) are rejected and resampled from the same generator, so a seed always
gives the same scene.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence

import numpy as np

from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.scenario.geometry import Boxes, boxes_overlap
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.synthetic.layouts import Family, Maneuver, layout_for
from m2i_sim.scenario.synthetic.oracle import (Behaviour, BehaviourSpec, DriverParams,
                                               OracleDriver)
from m2i_sim.scenario.synthetic.routes import MAX_ROUTE_SPEED_MPS, RouteTables, route_tables
from m2i_sim.scenario.synthetic.signals import (SignalPlan, SignalState, green_on_arrival, sample_signal_plan,
                                                 stop_arc_lengths_m, stop_lines_m, traffic_lights)
from m2i_sim.scenario.types import ACCEL_LIMIT_MPS2, CURRENT_INDEX, DT_S, NUM_STEPS, AgentType, Scenario, Tracks

GENERATOR_VERSION = "synthetic-1"
WARMUP_STEPS = 10  # simulated before the recorded window, so the history is already settled
MAX_ATTEMPTS = 50
# The families a dataset draws from unless told otherwise. Newer families are opt-in (`--families`), so that
# an episode seed keeps giving the scene it gave before they existed.
DEFAULT_FAMILIES = (Family.INTERSECTION, Family.ROUNDABOUT, Family.MERGE, Family.CUT_IN)


@dataclasses.dataclass(frozen=True)
class FamilyConfig:
    speed_range_mps: tuple[float, float]
    max_others: int


FAMILY_CONFIGS = {
    Family.INTERSECTION: FamilyConfig((8.0, 13.0), 8),
    Family.ROUNDABOUT: FamilyConfig((7.0, 11.0), 6),
    Family.MERGE: FamilyConfig((17.0, 25.0), 6),
    Family.CUT_IN: FamilyConfig((20.0, 30.0), 8),
    Family.ARTERIAL: FamilyConfig((9.0, 16.0), 10),
    Family.SIGNALISED: FamilyConfig((8.0, 13.0), 8),
}

BEHAVIOUR_MIX = {Behaviour.FREE: 0.3, Behaviour.HESITATE: 0.15, Behaviour.STOP: 0.2,
                 Behaviour.LATE_BRAKE: 0.15, Behaviour.SPEED_UP: 0.2}


@dataclasses.dataclass(frozen=True, eq=False)
class SceneSetup:
    """Everything needed to (re-)simulate a scene; (A,) arrays.

    `pair` is the designated interacting pair in scene order (the first is the behaving agent).
    `signals`: the junction's signal cycle (the `signalised` family), None where there are no signals.
    """

    family: Family
    route_index: np.ndarray
    s0_m: np.ndarray
    v0_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    driver: DriverParams
    behaviour: BehaviourSpec
    pair: tuple[int, int]
    signals: SignalPlan | None = None

    @property
    def num_agents(self) -> int:
        return len(self.route_index)


@dataclasses.dataclass(frozen=True, eq=False)
class Simulation:
    """Arc lengths and speeds along each route, (steps, A), warm-up included."""

    s_m: np.ndarray
    v_mps: np.ndarray


def simulate(setup: SceneSetup, tables: RouteTables, num_steps: int = WARMUP_STEPS + NUM_STEPS,
             forced_s_m: dict[int, np.ndarray] | None = None, history: Simulation | None = None,
             forced_v_mps: dict[int, np.ndarray] | None = None) -> Simulation:
    """Drive a setup with the oracle for `num_steps` steps.

    `forced_s_m` maps agents to prescribed arc lengths (num_steps,): those agents follow them
    exactly (a scripted plan) and everyone else reacts to what they do. The others see a forced
    agent's speeds `forced_v_mps[agent]` (num_steps,) when given, else central differences of its
    arc lengths (which differ from the speeds the oracle integrated: replaying a simulation's own
    arc lengths reproduces it exactly only with its speeds too). `history`, when given,
    fixes everyone's first steps ((H, A) arc lengths and speeds; the setup's s0 / v0 are then
    unused) and the oracle drives from its last step on. Under the setup's `signals` every free driver
    stops at its arm's stop line while it is red or amber, unless it can no longer stop comfortably.
    """
    forced_s_m = forced_s_m or {}
    forced_v_mps = forced_v_mps or {}
    if not set(forced_v_mps) <= set(forced_s_m):
        raise SpecError(f"forced_v_mps: agents {sorted(set(forced_v_mps) - set(forced_s_m))} have speeds "
                        f"but no forced arc lengths")
    driver = OracleDriver(tables, setup.route_index, setup.length_m, setup.width_m, setup.driver,
                          setup.behaviour, DT_S)
    num = setup.num_agents
    s_hist, v_hist = np.zeros((num_steps, num)), np.zeros((num_steps, num))
    s_hist[0], v_hist[0] = setup.s0_m, setup.v0_mps
    first = 0
    if history is not None:
        first = history.s_m.shape[0] - 1
        s_hist[:first + 1], v_hist[:first + 1] = history.s_m, history.v_mps
    for agent, s_plan in forced_s_m.items():
        s_hist[:, agent] = s_plan
        v_hist[:, agent] = forced_v_mps[agent] if agent in forced_v_mps else np.gradient(s_plan, DT_S)
    free = np.array([a not in forced_s_m for a in range(num)])
    stop_lines = None if setup.signals is None else stop_lines_m(setup.signals, layout_for(setup.family), tables,
                                                                 setup.route_index, num_steps, DT_S)  # (T, A)
    state = driver.initial_state()
    for step in range(first, num_steps - 1):
        accel, go_locked = driver.accelerations(step, s_hist, v_hist, state,
                                                stop_line_m=None if stop_lines is None else stop_lines[step])
        v, s = v_hist[step], s_hist[step]
        v_next = np.maximum(v + accel * DT_S, 0.0)
        s_hist[step + 1, free] = (s + 0.5 * (v + v_next) * DT_S)[free]
        v_hist[step + 1, free] = v_next[free]
        state = driver.advance(state, go_locked, s_hist[step + 1], v_hist[step + 1])
    return Simulation(s_hist, v_hist)


def _pick_pair(family: Family, tables: RouteTables, rng: np.random.Generator) -> tuple[int, int]:
    """Routes of the designated pair: conflicting (or, on the highway, sometimes one following the other)."""
    names = [r.spec.name for r in tables.routes]
    idx = names.index
    if family in (Family.INTERSECTION, Family.SIGNALISED):
        k = int(rng.integers(4))
        roll = rng.uniform()
        # under signals crossing straight paths rarely meet (one of them has a red): mostly the permissive
        # left turn against the oncoming traffic of the same green
        if roll < (0.15 if family is Family.SIGNALISED else 0.4):
            return idx(f"arm{k}-straight"), idx(f"arm{(k + int(rng.choice([1, 3]))) % 4}-straight")
        if roll < 0.8:
            return idx(f"arm{k}-left"), idx(f"arm{(k + 2) % 4}-straight")  # the oncoming arm shares the phase
    if family is Family.MERGE:
        return idx("ramp"), idx("main-right")
    if family is Family.CUT_IN and rng.uniform() < 0.3:
        lane = idx(f"lane{int(rng.integers(3))}")
        return lane, lane
    if family is Family.ARTERIAL and rng.uniform() < 0.35:  # car following on a through lane
        lane = idx(str(rng.choice(["east-inner", "east-outer", "west-inner", "west-outer"])))
        return lane, lane
    if family is Family.CUT_IN:
        changers = [i for i, r in enumerate(tables.routes) if r.spec.maneuver is Maneuver.LANE_CHANGE]
        a = int(rng.choice(changers))
        dst = tables.routes[a].spec.name.split("-to-")[1].split("-")[0]
        return a, idx(f"lane{dst}")
    origins = [r.spec.origin for r in tables.routes]
    candidates = [(a, b) for a in range(len(names)) for b in range(len(names))
                  if origins[a] != origins[b] and tables.zone_kind[a, b].any()]
    return candidates[int(rng.integers(len(candidates)))]


def _sample_behaviour(rng: np.random.Generator, agent: int, partner: int, now_s: float) -> BehaviourSpec:
    kinds = list(BEHAVIOUR_MIX)
    kind = kinds[int(rng.choice(len(kinds), p=list(BEHAVIOUR_MIX.values())))]
    if kind is Behaviour.HESITATE:
        return BehaviourSpec(kind, agent, partner, start_s=now_s + rng.uniform(-1.0, 4.0),
                             duration_s=rng.uniform(1.0, 3.5), factor=rng.uniform(0.0, 0.5))
    if kind is Behaviour.STOP:
        return BehaviourSpec(kind, agent, partner, duration_s=rng.uniform(0.5, 4.0))
    if kind is Behaviour.LATE_BRAKE:
        return BehaviourSpec(kind, agent, partner, duration_s=rng.uniform(0.3, 2.5), decel_mps2=rng.uniform(4.0, 6.5))
    if kind is Behaviour.SPEED_UP:
        return BehaviourSpec(kind, agent, partner, start_s=now_s + rng.uniform(-1.0, 3.0), factor=rng.uniform(1.15, 1.5))
    return BehaviourSpec(Behaviour.FREE, agent, partner)


@dataclasses.dataclass(frozen=True)
class _Placed:
    route: int
    s_m: float
    x_m: float
    y_m: float
    speed_mps: float


def _clear_of(tables: RouteTables, new: _Placed, placed: list[_Placed]) -> bool:
    """Whether a new agent keeps its distance: 7 m from everyone, and a headway from whoever shares its path."""
    for other in placed:
        gap = float(np.hypot(new.x_m - other.x_m, new.y_m - other.y_m))
        if gap < 7.0:
            return False
        _, lateral_new = tables.routes[other.route].project(np.array([new.x_m, new.y_m]))
        _, lateral_old = tables.routes[new.route].project(np.array([other.x_m, other.y_m]))
        shares_path = min(float(lateral_new), float(lateral_old)) < 3.0
        if shares_path and gap < 7.0 + 1.0 * max(new.speed_mps, other.speed_mps):
            return False
    return True


def _place(tables: RouteTables, route: int, s_m: float, speed_mps: float) -> _Placed:
    x, y, _ = tables.routes[route].pose_at(np.array(s_m))
    return _Placed(route, float(s_m), float(x), float(y), float(speed_mps))


def sample_setup(family: Family, rng: np.random.Generator) -> SceneSetup | None:
    """Draw one scene setup; None when the draw cannot be placed without overlap."""
    tables, config = route_tables(family), FAMILY_CONFIGS[family]
    now_s = (WARMUP_STEPS + CURRENT_INDEX) * DT_S
    route_a, route_b = _pick_pair(family, tables, rng)
    num_others = int(rng.integers(0, config.max_others + 1))
    num = 2 + num_others
    driver = DriverParams.sample(rng, num, config.speed_range_mps)
    routes, s0, v0 = [route_a, route_b], [], []
    zone = np.nonzero(tables.zone_kind[route_a, route_b])[0]
    if zone.size:
        arrive_a = rng.uniform(0.0, 5.5)
        arrive = (arrive_a, arrive_a + rng.uniform(-2.5, 2.5))
        zone_in = (tables.zone_a_m[route_a, route_b, zone[0], 0], tables.zone_b_m[route_a, route_b, zone[0], 0])
        for k, r in enumerate((route_a, route_b)):
            v = driver.desired_speed_mps[k] * rng.uniform(0.75, 1.0)
            v0.append(min(v, tables.routes[r].speed_cap_at(0.0)))
            s0.append(float(np.clip(zone_in[k] - v0[k] * (now_s + arrive[k]), 0.0, zone_in[k] - 5.0)))
    else:  # following on the same lane: the second starts behind the first
        v_lead = driver.desired_speed_mps[0] * rng.uniform(0.75, 1.0)
        v_follow = driver.desired_speed_mps[1] * rng.uniform(0.75, 1.0)
        s0 = [rng.uniform(60.0, 120.0)]
        s0.append(s0[0] - 8.0 - rng.uniform(0.4, 2.5) * v_follow)
        v0 = [v_lead, v_follow]
    horizon_s = (WARMUP_STEPS + NUM_STEPS) * DT_S
    placed: list[_Placed] = []
    for k, r in enumerate(routes):
        new = _place(tables, r, s0[k], v0[k])
        reach_m = s0[k] + min(1.3 * driver.desired_speed_mps[k], MAX_ROUTE_SPEED_MPS) * horizon_s
        if s0[k] < 0 or reach_m > tables.routes[r].length_m or not _clear_of(tables, new, placed):
            return None
        placed.append(new)
    for k in range(2, num):
        for _ in range(30):
            r = int(rng.integers(len(tables.routes)))
            route = tables.routes[r]
            room_m = route.length_m - min(1.3 * driver.desired_speed_mps[k], MAX_ROUTE_SPEED_MPS) * horizon_s
            if room_m <= 0:
                continue
            s = rng.uniform(0.0, min(room_m, 0.55 * route.length_m))
            v = min(driver.desired_speed_mps[k] * rng.uniform(0.6, 1.0), float(route.speed_cap_at(np.array(s))))
            new = _place(tables, r, s, v)
            if _clear_of(tables, new, placed):
                routes.append(r)
                s0.append(s)
                v0.append(v)
                placed.append(new)
                break
    num = len(routes)
    driver = DriverParams(**{f.name: getattr(driver, f.name)[:num] for f in dataclasses.fields(DriverParams)})
    behave = int(rng.integers(2))
    behaviour = _sample_behaviour(rng, behave, 1 - behave, now_s)
    if not zone.size and behaviour.kind is not Behaviour.FREE:
        # Following pair: the lead (agent 0) brakes or dawdles; a braking lead is a HESITATE to near zero.
        behaviour = BehaviourSpec(Behaviour.HESITATE, 0, 1, start_s=now_s + rng.uniform(-0.5, 4.0),
                                  duration_s=rng.uniform(1.0, 4.0), factor=rng.uniform(0.0, 0.4))
    signals = None
    if family is Family.SIGNALISED:
        signals = sample_signal_plan(rng)
        if zone.size and rng.uniform() < 0.75:  # mostly a green for the pair's first arrival, else anywhere
            signals = green_on_arrival(signals, tables.routes[route_a].spec.name, now_s + arrive[0], rng)
    return SceneSetup(
        family=family,
        signals=signals,
        route_index=np.array(routes, np.int64),
        s0_m=np.array(s0, float),
        v0_mps=np.array(v0, float),
        length_m=rng.uniform(4.2, 5.2, num),
        width_m=rng.uniform(1.8, 2.1, num),
        driver=driver,
        behaviour=behaviour,
        pair=(behaviour.agent, behaviour.partner),
    )


def physics_problem(tracks: Tracks) -> str | None:
    """Why a track set is not physically clean (overlap, acceleration, teleport), or None if it is."""
    xy = tracks.xy_m  # (A, T, 2)
    step = np.linalg.norm(np.diff(xy, axis=1), axis=-1)  # (A, T-1)
    if (step > 40.0 * DT_S).any():
        return "teleport: a step longer than 40 m/s allows"
    vel = np.stack([tracks.vx_mps, tracks.vy_mps], axis=-1)
    accel = np.linalg.norm(np.diff(vel, axis=1), axis=-1) / DT_S
    if (accel > ACCEL_LIMIT_MPS2).any():
        return f"acceleration {accel.max():.1f} m/s^2 above the {ACCEL_LIMIT_MPS2} limit"
    num = tracks.num_agents
    ii, jj = np.triu_indices(num, 1)
    centre = np.linalg.norm(xy[ii] - xy[jj], axis=-1)  # (P, T)
    reach = 0.5 * np.hypot(tracks.length_m, tracks.width_m)
    near = centre < (reach[ii] + reach[jj])[:, None]
    if near.any():
        p, t = np.nonzero(near)
        a, b = ii[p], jj[p]
        hit = boxes_overlap(Boxes(xy[a, t], tracks.heading_rad[a, t], tracks.length_m[a], tracks.width_m[a]),
                            Boxes(xy[b, t], tracks.heading_rad[b, t], tracks.length_m[b], tracks.width_m[b]))
        if hit.any():
            k = int(np.argmax(hit))
            return f"overlap of agents {a[k]} and {b[k]} at step {t[k]}"
    return None


def runs_a_red(setup: SceneSetup, tables: RouteTables, sim: Simulation) -> bool:
    """Whether some vehicle's front crosses its stop line while its signal is red (not amber: a driver who can
    no longer stop when it turns amber goes on). Such a scene is redrawn: its drivers keep the law."""
    if setup.signals is None:
        return False
    arms, stop_s = stop_arc_lengths_m(layout_for(setup.family), tables, setup.route_index)  # (A,), (A,)
    front = sim.s_m + 0.5 * setup.length_m  # (T, A)
    crossing = (front[:-1] < stop_s) & (front[1:] >= stop_s)  # (T - 1, A) the front passes its line
    red = setup.signals.states(sim.s_m.shape[0], DT_S)[:-1, arms] == int(SignalState.STOP)
    return bool((crossing & red).any())


def tracks_from_simulation(setup: SceneSetup, tables: RouteTables, sim: Simulation, first_step: int = WARMUP_STEPS,
                           dtype: type = np.float32) -> Tracks:
    """World-frame tracks of the recorded window of a simulation (float32 as datasets store them;
    the closed loop keeps float64)."""
    s, v = sim.s_m[first_step:].T, sim.v_mps[first_step:].T  # (A, T)
    x, y, heading = np.zeros_like(s), np.zeros_like(s), np.zeros_like(s)
    for a, r in enumerate(setup.route_index):
        x[a], y[a], heading[a] = tables.routes[r].pose_at(s[a])
    num = setup.num_agents
    return Tracks(
        x_m=x.astype(dtype), y_m=y.astype(dtype), heading_rad=heading.astype(dtype),
        vx_mps=(v * np.cos(heading)).astype(dtype), vy_mps=(v * np.sin(heading)).astype(dtype),
        valid=np.ones(s.shape, bool), length_m=setup.length_m.astype(dtype),
        width_m=setup.width_m.astype(dtype), agent_type=np.full(num, int(AgentType.VEHICLE), np.int8),
        track_id=np.arange(num, dtype=np.int64),
    )


def generate_scene(family: Family, rng: np.random.Generator, scene_seed: int = 0,
                   rejections: collections.Counter[str] | None = None) -> tuple[Scenario, SceneSetup]:
    """One physically clean, labelled scene of a family, and the setup that reproduces it.

    `rejections`, when given, counts the discarded draws by reason ("placement", "route end",
    "overlap", "acceleration", "teleport").
    """
    tables = route_tables(family)
    rejections = rejections if rejections is not None else collections.Counter()
    for _ in range(MAX_ATTEMPTS):
        setup = sample_setup(family, rng)
        if setup is None:
            rejections["placement"] += 1
            continue
        sim = simulate(setup, tables)
        if (sim.s_m.max(axis=0) > np.array([tables.routes[r].length_m for r in setup.route_index]) - 1.0).any():
            rejections["route end"] += 1
            continue
        if setup.signals is not None and runs_a_red(setup, tables, sim):
            rejections["red light"] += 1
            continue
        tracks = tracks_from_simulation(setup, tables, sim)
        problem = physics_problem(tracks)
        if problem is not None:
            rejections[problem.split()[0]] += 1
            continue
        order = setup.pair if rng.uniform() < 0.5 else setup.pair[::-1]
        relation = label_pair(tracks, order[0], order[1], CURRENT_INDEX)
        scene = Scenario(
            scenario_id=f"{family.value}-{scene_seed:09d}",
            source=f"synthetic/{family.value}/{scene_seed}",
            tracks=tracks,
            road=layout_for(family).road_map,
            interacting=np.array(order, np.int64),
            relation=relation,
            tracks_to_predict=np.array(order, np.int64),
            traffic_lights=None if setup.signals is None else traffic_lights(
                setup.signals, layout_for(family), WARMUP_STEPS, NUM_STEPS, DT_S),
        )
        return scene, setup
    raise ScenarioError(f"generator: no physically clean {family.value} scene in {MAX_ATTEMPTS} attempts (seed {scene_seed})")


def episode_rng(episode_seed: int) -> np.random.Generator:
    """The generator of one episode: independent streams for distinct seeds."""
    return np.random.default_rng(np.random.SeedSequence([0x6D3269, episode_seed]))


def generate_episode(episode_seed: int, families: Sequence[Family] = DEFAULT_FAMILIES,
                     rejections: collections.Counter[str] | None = None) -> Scenario:
    """The scene of one episode seed: the family is drawn uniformly from `families`."""
    if not families:
        raise ScenarioError("families: at least one family is needed")
    rng = episode_rng(episode_seed)
    family = families[int(rng.integers(len(families)))]
    return generate_scene(family, rng, episode_seed, rejections)[0]


@dataclasses.dataclass(frozen=True)
class SyntheticEpisodes:
    """A picklable `episode seed -> Scenario` maker for dataset generation."""

    families: tuple[Family, ...] = DEFAULT_FAMILIES

    def __call__(self, episode_seed: int) -> Scenario:
        return generate_episode(episode_seed, self.families)

    def config(self) -> dict[str, object]:
        """What a dataset manifest records about the generator."""
        return {"families": [f.value for f in self.families], "warmup_steps": WARMUP_STEPS,
                "behaviour_mix": {b.name: p for b, p in BEHAVIOUR_MIX.items()}}
