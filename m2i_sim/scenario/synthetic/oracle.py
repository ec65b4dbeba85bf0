"""The oracle driver: route following, IDM car following and conflict-point gap acceptance.

Every agent drives along its route (arc length s, speed v). Each step a driver
  1. follows whoever occupies its path ahead (IDM on the gap to it),
  2. for each conflict zone it shares with another agent (routes crossing or merging),
     estimates when it could clear the zone and when the other will reach it, and either goes
     or yields (an IDM stop line before the zone); when both would yield, the one with right
     of way (then the earlier arrival) goes,
  3. slows for curves ahead (the route's speed cap).
Drivers differ in desired speed, acceleration, headway, critical gap (aggressiveness) and
reaction time: they perceive the others as they were `reaction_steps` ago, extrapolated.
Because it reacts to what the others actually do, re-running a scene with one agent's motion
replaced (a perturbed influencer plan) gives the true counterfactual response of the rest.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from m2i_sim.scenario.synthetic.routes import ROUTE_STEP_M, RouteTables, ZoneKind

MAX_DECEL_MPS2 = 8.0  # physical braking limit of the oracle's vehicles
IDM_EXPONENT = 4.0
LOOKAHEAD_M = 120.0
MIN_SPEED_FOR_ETA_MPS = 0.5  # others' arrival times use at least this speed
ZONE_ENTRY_MARGIN_M = 1.0  # a yielding driver stops this far before the zone
ZONE_EXIT_MARGIN_M = 0.5  # a zone counts as cleared this far past its end
LATERAL_CLEARANCE_M = 0.2
STOP_DECEL_FACTOR = 1.5  # a driver can still stop when that takes at most this many times its comfortable braking
MERGE_HORIZON_S = 10.0  # a vehicle further than this (in time) from a merge point does not order it yet


class Behaviour(enum.IntEnum):
    """Scripted deviations of one agent (the influencer candidate) from plain oracle driving."""

    FREE = 0  # drives like everyone else
    HESITATE = 1  # slows to a fraction of its desired speed for a while, then resumes
    STOP = 2  # stops before the conflict zone and waits, then proceeds (still yielding)
    LATE_BRAKE = 3  # approaches the conflict fast and brakes hard late to a stop, waits, proceeds
    SPEED_UP = 4  # from some time on: faster, harder accelerating, accepts much smaller gaps


@dataclasses.dataclass(frozen=True)
class BehaviourSpec:
    """One agent's scripted behaviour.

    agent: index of the agent; partner: the agent whose conflict zone STOP / LATE_BRAKE act on;
    start_s: when HESITATE / SPEED_UP begin (scene time, s); duration_s: how long HESITATE lasts or
    how long STOP / LATE_BRAKE wait; factor: speed factor of HESITATE (< 1) or SPEED_UP (> 1);
    decel_mps2: the late brake's deceleration.
    """

    kind: Behaviour = Behaviour.FREE
    agent: int = 0
    partner: int = 1
    start_s: float = 0.0
    duration_s: float = 0.0
    factor: float = 1.0
    decel_mps2: float = 5.0


@dataclasses.dataclass(frozen=True, eq=False)
class DriverParams:
    """Per-agent driver parameters, (A,) arrays."""

    desired_speed_mps: np.ndarray
    max_accel_mps2: np.ndarray
    comfort_decel_mps2: np.ndarray
    headway_s: np.ndarray
    min_gap_m: np.ndarray
    critical_gap_s: np.ndarray
    reaction_steps: np.ndarray

    @staticmethod
    def sample(rng: np.random.Generator, num_agents: int, speed_range_mps: tuple[float, float]) -> DriverParams:
        aggressiveness = rng.uniform(0.0, 1.0, num_agents)
        return DriverParams(
            desired_speed_mps=rng.uniform(*speed_range_mps, num_agents),
            max_accel_mps2=1.2 + 1.3 * aggressiveness + rng.uniform(-0.2, 0.2, num_agents),
            comfort_decel_mps2=rng.uniform(1.8, 3.0, num_agents),
            headway_s=1.8 - 0.8 * aggressiveness,
            min_gap_m=rng.uniform(2.0, 3.0, num_agents),
            critical_gap_s=2.2 - 1.4 * aggressiveness,
            reaction_steps=rng.integers(1, 5, num_agents),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class DriverState:
    """What drivers remember between steps.

    phase, waited_s: progress of the scripted behaviour (0 approach, 1 braking, 2 waiting, 3 done).
    go_locked: (N,) bool per conflict triple: the driver chose to go there while close to the
    zone, and sticks to that choice (no last-moment flip-flopping) until the zone is behind it.
    """

    phase: int = 0
    waited_s: float = 0.0
    go_locked: np.ndarray | None = None


def time_to_cover(distance_m: np.ndarray, speed_mps: np.ndarray, accel_mps2: np.ndarray,
                  top_speed_mps: np.ndarray) -> np.ndarray:
    """Time to drive `distance_m` from `speed_mps`, accelerating at `accel_mps2` up to `top_speed_mps`."""
    v = np.maximum(speed_mps, 0.0)
    top = np.maximum(np.maximum(top_speed_mps, v), MIN_SPEED_FOR_ETA_MPS)
    d = np.maximum(distance_m, 0.0)
    v2, twice_accel = v**2, 2 * accel_mps2
    d_acc = (top**2 - v2) / twice_accel
    t_partial = (np.sqrt(v2 + twice_accel * d) - v) / accel_mps2
    t_full = (top - v) / accel_mps2 + (d - d_acc) / top
    return np.where(d <= d_acc, t_partial, t_full)


class OracleDriver:
    """The oracle's decisions for all agents of one scene.

    Args:
      tables: the family's routes and conflict tables.
      route_index: (A,) route of each agent.
      length_m, width_m: (A,) vehicle sizes.
      params: driver parameters.
      behaviour: the scripted behaviour of one agent (FREE for none).
      dt_s: step length.
    """

    def __init__(self, tables: RouteTables, route_index: np.ndarray, length_m: np.ndarray, width_m: np.ndarray,
                 params: DriverParams, behaviour: BehaviourSpec, dt_s: float) -> None:
        self.tables, self.route_index, self.params, self.behaviour, self.dt_s = tables, route_index, params, behaviour, dt_s
        self.length_m, self.width_m = length_m, width_m
        num = len(route_index)
        self.last_sample = tables.num_samples[route_index] - 1  # (A,)
        ii, jj = np.nonzero(~np.eye(num, dtype=bool))
        self.pair_i, self.pair_j = ii, jj  # all ordered pairs (A(A-1),)
        # Conflict zones as flat triples (i, j, z).
        kinds = tables.zone_kind[route_index[:, None], route_index[None, :]]  # (A, A, Z)
        kinds[np.arange(num), np.arange(num)] = 0
        zi, zj, zz = np.nonzero(kinds)
        self.zone_i, self.zone_j = zi, zj
        self.zone_kind = kinds[zi, zj, zz]
        a_m = tables.zone_a_m[route_index[zi], route_index[zj], zz]  # (N, 2)
        b_m = tables.zone_b_m[route_index[zi], route_index[zj], zz]
        # Zones are where bodies can touch (centre arc lengths), so no vehicle length is added.
        self.i_enter_m = a_m[:, 0] - ZONE_ENTRY_MARGIN_M
        self.i_exit_m = a_m[:, 1] + ZONE_EXIT_MARGIN_M
        self.j_enter_m = b_m[:, 0] - ZONE_ENTRY_MARGIN_M
        self.j_exit_m = b_m[:, 1] + ZONE_EXIT_MARGIN_M
        self.i_merge_m, self.j_merge_m = a_m[:, 1], b_m[:, 1]  # for merges: where the lanes have joined
        self.is_merge = self.zone_kind == ZoneKind.MERGE
        i_minor = tables.zone_a_minor[route_index[zi], route_index[zj], zz]
        j_minor = tables.zone_a_minor[route_index[zj], route_index[zi], zz]
        m = np.nonzero(self.is_merge)[0]  # the merge triples, sliced once (`_merge_leaders` runs every step)
        self.merge = {"i": zi[m], "j": zj[m], "i_merge_m": self.i_merge_m[m], "j_merge_m": self.j_merge_m[m],
                      "i_minor": i_minor[m], "j_minor": j_minor[m], "half_m": 0.5 * (length_m[zi] + length_m[zj])[m]}
        # The reverse triple (j, i, z) of each triple, for resolving mutual yields.
        index_of = {(int(i), int(j), int(z)): n for n, (i, j, z) in enumerate(zip(zi, zj, zz))}
        self.zone_reverse = np.array([index_of[(int(j), int(i), int(z))] for i, j, z in zip(zi, zj, zz)], np.int64)
        self.zone_priority = tables.priority[route_index[zi]]
        self.behaviour_zone = self._behaviour_zone()
        self._precompute_step_constants()

    def _precompute_step_constants(self) -> None:
        """What `accelerations` would otherwise gather or derive anew every step from the fixed
        setup: index arrays into the flattened tables and per-pair / per-triple constants. The
        driver runs every step on arrays of a few dozen entries, where each numpy call costs more
        than its arithmetic; each constant is the same numpy expression the step computed, so the
        results are bitwise the same (the same numpy functions on the same machine)."""
        tables, route_index, num = self.tables, self.route_index, len(self.route_index)
        p = self.params
        n_max = tables.heading_rad.shape[1]
        self._flat_speed_cap = tables.speed_cap_mps.reshape(-1)
        self._cap_base = route_index * n_max  # (A,) row offsets into the flat speed caps
        self._neg_comfort_decel = -p.comfort_decel_mps2
        # 2 x the deceleration a driver still stops with (STOP_DECEL_FACTOR x comfortable): v^2 over it is
        # its stopping distance, before a conflict zone or a red light
        self._stop_decel = 2 * STOP_DECEL_FACTOR * p.comfort_decel_mps2
        self._max_reaction_steps = int(p.reaction_steps.max(initial=0))
        self._reaction_s = (p.reaction_steps * self.dt_s)[:, None]  # (A, 1) each driver's delay
        # Ordered pairs (i, j): car following.
        i, j = self.pair_i, self.pair_j
        ri, rj = route_index[i], route_index[j]
        self._pair_flat = i * num + j  # into flattened (A, A) arrays
        self._pair_proj_base = (ri * len(tables.routes) + rj) * n_max  # into the flat projection tables
        self._flat_proj_index = tables.proj_index.reshape(-1)
        self._flat_proj_dist = tables.proj_dist_m.reshape(-1)
        self._flat_heading = tables.heading_rad.reshape(-1)
        self._pair_heading_i_base, self._pair_heading_j_base = ri * n_max, rj * n_max
        self._pair_last_j = self.last_sample[j]
        self._pair_width_j, self._pair_length_j = self.width_m[j], self.length_m[j]
        self._pair_half_width_i, self._pair_half_length_i = 0.5 * self.width_m[i], 0.5 * self.length_m[i]
        # Conflict triples (i, j, z): gap acceptance.
        zi, zj, rev = self.zone_i, self.zone_j, self.zone_reverse
        self._zone_flat = zi * num + zj
        self._zone_not_merge = ~self.is_merge
        self._zone_length_m = self.i_exit_m - self.i_enter_m
        self._zone_stop_decel = self._stop_decel[zi]
        self._zone_brake_decel = 2 * p.comfort_decel_mps2[zi]
        pr_i, pr_j = self.zone_priority, self.zone_priority[rev]
        self._zone_priority_higher, self._zone_priority_equal = pr_i > pr_j, pr_i == pr_j
        self._zone_i_lower, self._zone_i_higher = zi < zj, zi > zj
        # Merge triples.
        mg = self.merge
        mg["flat"] = mg["i"] * num + mg["j"]
        mg["min_gap_m"] = p.min_gap_m[mg["i"]]

    def _behaviour_zone(self) -> int:
        """The first conflict zone of the behaving agent against its partner, or -1."""
        b = self.behaviour
        hits = np.nonzero((self.zone_i == b.agent) & (self.zone_j == b.partner))[0]
        return int(hits[np.argmin(self.i_enter_m[hits])]) if hits.size else -1

    def _rows_seen(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """The history row each driver perceives now ((A,)), and its delay ((A, 1) seconds)."""
        if step >= self._max_reaction_steps:  # every driver's full delay fits in the history (all but the start)
            rows, lag_s = step - self.params.reaction_steps, self._reaction_s
        else:
            lag = np.minimum(self.params.reaction_steps, step)  # (A,)
            rows, lag_s = step - lag, (lag * self.dt_s)[:, None]
        return rows, lag_s

    def _perceived(self, step: int, s_hist: np.ndarray, v_hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A, A) arc length and speed of agent j as perceived by driver i (delayed, extrapolated)."""
        rows, lag_s = self._rows_seen(step)
        s_seen, v_seen = s_hist[rows], v_hist[rows]  # (A, A): row i is what driver i saw
        return s_seen + v_seen * lag_s, v_seen

    def initial_state(self) -> DriverState:
        return DriverState(go_locked=np.zeros(len(self.zone_i), bool))

    def accelerations(self, step: int, s_hist: np.ndarray, v_hist: np.ndarray,
                      state: DriverState, present_hist: np.ndarray | None = None,
                      stop_line_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(A,) accelerations at `step` given all arc lengths and speeds so far ((steps, A)), and
        the new (N,) go-locks to carry into `advance`.

        `present_hist` ((steps, A) bool, optional): whether each agent was in the scene at each step (a
        real scene's agents appear and leave as in their log). A driver ignores an agent it did not see
        present (at the step it perceives); without it every agent is always present.
        `stop_line_m` ((A,), optional): an arc length where each driver must stop now (a red light; inf
        for none). A driver that can no longer stop comfortably before it goes on, as at a yield.
        """
        p, b = self.params, self.behaviour
        s, v = s_hist[step], v_hist[step]
        s_seen, v_seen = self._perceived(step, s_hist, v_hist)
        seen = None if present_hist is None else present_hist[self._rows_seen(step)[0]]  # (A, A)
        time_s = step * self.dt_s

        # The parameters as the behaviour changes them now (copied only then: they are read-only below).
        desired, max_accel, critical_gap = p.desired_speed_mps, p.max_accel_mps2, p.critical_gap_s
        if b.kind == Behaviour.HESITATE and b.start_s <= time_s < b.start_s + b.duration_s:
            desired = desired.copy()
            desired[b.agent] *= b.factor
        if b.kind == Behaviour.SPEED_UP and time_s >= b.start_s:
            desired, max_accel, critical_gap = desired.copy(), max_accel.copy(), critical_gap.copy()
            desired[b.agent] *= b.factor
            max_accel[b.agent] *= 1.3
            critical_gap[b.agent] *= 0.4
        # (np.minimum/np.maximum rather than np.clip: this runs ~100 times per scene on tiny arrays)
        k = np.minimum(np.maximum(s / ROUTE_STEP_M, 0).astype(np.int64), self.last_sample)
        cap = self._flat_speed_cap[self._cap_base + k]  # speed_cap_mps[route_index, k]
        desired = np.maximum(np.minimum(desired, cap), 0.1)
        free = max_accel * (1.0 - (v / desired) ** IDM_EXPONENT)
        free = np.maximum(free, self._neg_comfort_decel)

        # Obstacles: (agent, gap_m, speed of the obstacle along the agent's path).
        obst_agent, obst_gap, obst_speed = self._leaders(s, v, s_seen, v_seen, seen)
        yield_agent, yield_gap, go_locked = self._yields(s, v, s_seen, v_seen, desired, max_accel, critical_gap, state,
                                                         seen)
        merge_agent, merge_gap, merge_speed, merge_need = self._merge_leaders(s, v, s_seen, v_seen, critical_gap, seen)
        obst_agent = np.concatenate([obst_agent, yield_agent, merge_agent])
        obst_gap = np.concatenate([obst_gap, yield_gap, merge_gap])
        obst_speed = np.concatenate([obst_speed, np.zeros(len(yield_agent)), merge_speed])
        if stop_line_m is not None:
            front_gap = stop_line_m - s - 0.5 * self.length_m  # (A,) from the vehicle's front to the line
            can_stop = v**2 / self._stop_decel <= front_gap + 0.5
            stops = np.flatnonzero(np.isfinite(front_gap) & (front_gap > 0) & can_stop)
            obst_agent = np.concatenate([stops, obst_agent])
            obst_gap = np.concatenate([front_gap[stops], obst_gap])
            obst_speed = np.concatenate([np.zeros(len(stops)), obst_speed])

        accel = free.copy()
        if len(obst_agent):
            va = v[obst_agent]
            dv = va - obst_speed
            accel_o, comfort_o = max_accel[obst_agent], p.comfort_decel_mps2[obst_agent]
            s_star = p.min_gap_m[obst_agent] + np.maximum(
                0.0, va * p.headway_s[obst_agent] + va * dv / (2 * np.sqrt(accel_o * comfort_o)))
            idm = free[obst_agent] - accel_o * (s_star / np.maximum(obst_gap, 0.1)) ** 2
            # IDM over-brakes when an obstacle is close but slow to close in; brake no harder than
            # comfort or what stopping short of it takes, whichever is more (kinematic need).
            need = np.maximum(dv, 0.0) ** 2 / (2 * np.maximum(obst_gap - 0.5, 0.1))
            need[len(need) - len(merge_need):] = merge_need
            idm = np.maximum(idm, -np.maximum(comfort_o, need))
            np.minimum.at(accel, obst_agent, idm)
        accel = self._late_brake(accel, s, v, state)
        return np.minimum(np.maximum(accel, -MAX_DECEL_MPS2), max_accel), go_locked

    def _leaders(self, s: np.ndarray, v: np.ndarray, s_seen: np.ndarray, v_seen: np.ndarray,
                 seen: np.ndarray | None = None):
        """Agents occupying each driver's path ahead: (driver, gap_m, speed along the driver's path)."""
        i = self.pair_i
        s_ij, v_ij = s_seen.take(self._pair_flat), v_seen.take(self._pair_flat)  # s_seen[i, j], v_seen[i, j]
        k_j = np.minimum(np.maximum(np.rint(s_ij / ROUTE_STEP_M), 0).astype(np.int64), self._pair_last_j)
        cell = self._pair_proj_base + k_j
        near = self._flat_proj_index[cell]  # proj_index[ri, rj, k_j]
        lateral = self._flat_proj_dist[cell]
        heading_i = self._flat_heading[self._pair_heading_i_base + near]  # heading_rad[ri, near]
        heading_j = self._flat_heading[self._pair_heading_j_base + k_j]
        relative = heading_j - heading_i
        cos_signed = np.cos(relative)
        cos, sin = np.abs(cos_signed), np.abs(np.sin(relative))
        width_j, length_j = self._pair_width_j, self._pair_length_j
        across_j = 0.5 * (cos * width_j + sin * length_j)
        along_j = 0.5 * (cos * length_j + sin * width_j)
        ahead_m = near * ROUTE_STEP_M - s[i]
        occupies = lateral < self._pair_half_width_i + across_j + LATERAL_CLEARANCE_M
        gap = ahead_m - self._pair_half_length_i - along_j
        keep = occupies & (ahead_m > 0) & (gap < LOOKAHEAD_M)
        if seen is not None:
            keep &= seen.take(self._pair_flat)
        speed_along = np.maximum(v_ij * cos_signed, 0.0)
        return i[keep], gap[keep], speed_along[keep]

    def _yields(self, s, v, s_seen, v_seen, desired, max_accel, critical_gap, state: DriverState,
                seen: np.ndarray | None = None):
        """Stop lines of the drivers that must yield at a conflict zone: (driver, gap_m to the line)."""
        i = self.zone_i
        if not len(i):
            return i, np.zeros(0), np.zeros(0, bool)
        s_i, v_i = s[i], v[i]
        s_j, v_j = s_seen.take(self._zone_flat), v_seen.take(self._zone_flat)  # s_seen[i, j], v_seen[i, j]
        to_line = self.i_enter_m - s_i
        active = (s_i < self.i_exit_m) & (s_j < self.j_exit_m) & (to_line < LOOKAHEAD_M)
        if seen is not None:
            active &= seen.take(self._zone_flat)
        i_inside = s_i >= self.i_enter_m
        j_inside = s_j >= self.j_enter_m
        v_i2 = v_i**2
        stopping = v_i2 / self._zone_stop_decel
        # Too close to stop comfortably: keep going, unless the other is already in the zone.
        committed = i_inside | ((stopping > to_line) & ~j_inside)
        t_i_clear = time_to_cover(self.i_exit_m - s_i, v_i, max_accel[i], desired[i])
        t_i_arrive = np.maximum(to_line, 0.0) / np.maximum(v_i, MIN_SPEED_FOR_ETA_MPS)
        speed_j = np.maximum(v_j, MIN_SPEED_FOR_ETA_MPS)
        t_j_arrive = np.where(j_inside, 0.0, np.maximum(self.j_enter_m - s_j, 0.0) / speed_j)
        t_j_clear = (self.j_exit_m - s_j) / speed_j
        gap_i = critical_gap[i]
        i_first = t_i_clear + gap_i < t_j_arrive
        j_first = t_j_clear + gap_i < t_i_arrive  # it will be through before we get there
        # Merges are not gap-accepted at a stop line: the driver falls in behind whoever is nearer
        # the merge point (`_merge_leaders`), like zip merging.
        wants_yield = active & ~committed & ~i_first & ~j_first & self._zone_not_merge
        # Both would yield: the one with right of way, then the earlier arrival, then the lower index goes.
        rev = self.zone_reverse
        mutual = wants_yield & wants_yield[rev]
        arrive_i = t_i_arrive
        arrive_j = t_i_arrive[rev]
        wins = self._zone_priority_higher | (self._zone_priority_equal & (
            (arrive_i < arrive_j) | ((arrive_i == arrive_j) & self._zone_i_lower)))
        yields = wants_yield & ~(mutual & wins) & ~(state.go_locked & active)
        # Both already in the zone (one stalled there): the one further through goes, the other stops.
        progress = (s_i - self.i_enter_m) / self._zone_length_m
        progress_j = progress[rev]
        behind = (progress < progress_j) | ((progress == progress_j) & self._zone_i_higher)
        yields |= active & i_inside & j_inside & behind & self._zone_not_merge
        near = to_line < v_i2 / self._zone_brake_decel + 2.0 * v_i + 2.0
        # Only a choice to pass first is kept; "it will be through before I get there" is re-checked
        # every step, since the other may stall in the zone.
        go_locked = active & ~yields & ((near & i_first) | state.go_locked)
        b = self.behaviour
        if b.kind == Behaviour.STOP and self.behaviour_zone >= 0 and state.phase < 3:
            yields[self.behaviour_zone] = s_i[self.behaviour_zone] < self.i_enter_m[self.behaviour_zone]
        if b.kind == Behaviour.LATE_BRAKE and self.behaviour_zone >= 0 and state.phase < 3:
            yields[self.behaviour_zone] = False  # it brakes by itself, late
        return i[yields], to_line[yields] + ZONE_ENTRY_MARGIN_M, go_locked

    def _merge_leaders(self, s: np.ndarray, v: np.ndarray, s_seen: np.ndarray, v_seen: np.ndarray,
                       critical_gap: np.ndarray, seen: np.ndarray | None = None):
        """Virtual leaders at merges, measured by distance to the merge point.

        Before the merge point the two are in different lanes, where plain car following cannot
        see the other. Who goes first is decided by arrival time at the merge point: the side that
        bends in (ramp, lane change, roundabout entry) goes first only if it arrives half its
        critical gap earlier; the main side lets a merging vehicle in only when it is clearly ahead;
        alike sides zip by arrival. The later one follows the earlier one, the gap being the
        difference of their distances to the merge point. Returns (driver, gap_m, leader speed,
        the deceleration the situation justifies).
        """
        mg = self.merge
        i = mg["i"]
        if not len(i):
            return i, np.zeros(0), np.zeros(0), np.zeros(0)
        v_i = v[i]
        s_j, v_j = s_seen.take(mg["flat"]), v_seen.take(mg["flat"])  # s_seen[i, j], v_seen[i, j]
        to_merge_i = mg["i_merge_m"] - s[i]
        to_merge_j = mg["j_merge_m"] - s_j
        ahead_by = to_merge_i - to_merge_j  # > 0: the other is nearer the merge point
        half = mg["half_m"]
        # Arrival order at the merge point (a vehicle stopped far from it is not in the way).
        t_i = to_merge_i / np.maximum(v_i, 1.0)
        to_merge_j_ahead = np.maximum(to_merge_j, 0.0)
        t_j = to_merge_j_ahead / np.maximum(v_j, MIN_SPEED_FOR_ETA_MPS)
        i_goes_first = np.where(mg["i_minor"], t_i + 0.5 * critical_gap[i] < t_j,
                                np.where(mg["j_minor"], ~((t_j + 0.5 < t_i) & (ahead_by > half)), t_i < t_j))
        keep = ((to_merge_i > 0) & (to_merge_i < LOOKAHEAD_M) & (to_merge_j > -LOOKAHEAD_M)
                & (t_j < MERGE_HORIZON_S) & ~i_goes_first)
        if seen is not None:
            keep &= seen.take(mg["flat"])
        gap = ahead_by - half
        # Falling back behind the leader only has to be done by the time the merge point is reached.
        time_left = np.maximum(t_i, 0.5)
        deficit = np.maximum(mg["min_gap_m"] - gap, 0.0)
        closing = np.maximum(v_i - v_j, 0.0)
        need = 2 * deficit / time_left**2 + closing**2 / (2 * np.maximum(gap + to_merge_j_ahead, 1.0))
        return i[keep], gap[keep], v_j[keep], need[keep]

    def _late_brake(self, accel: np.ndarray, s: np.ndarray, v: np.ndarray, state: DriverState) -> np.ndarray:
        b = self.behaviour
        if b.kind != Behaviour.LATE_BRAKE or self.behaviour_zone < 0 or state.phase >= 3:
            return accel
        to_line = self.i_enter_m[self.behaviour_zone] - s[b.agent]
        if state.phase > 0 or (to_line > 0 and v[b.agent] ** 2 / (2 * b.decel_mps2) >= to_line - 0.5):
            accel = accel.copy()
            accel[b.agent] = min(accel[b.agent], -v[b.agent] ** 2 / (2 * max(to_line - 0.5, 0.3)))
        return accel

    def advance(self, state: DriverState, go_locked: np.ndarray, s: np.ndarray, v: np.ndarray) -> DriverState:
        """The state after a step (a new object): go-locks, and the STOP / LATE_BRAKE state machine."""
        b = self.behaviour
        phase, waited = state.phase, state.waited_s
        if b.kind in (Behaviour.STOP, Behaviour.LATE_BRAKE) and self.behaviour_zone >= 0 and phase < 3:
            to_line = self.i_enter_m[self.behaviour_zone] - s[b.agent]
            if to_line < -0.5:
                phase = 3  # already past: nothing to script
            elif phase == 0 and b.kind == Behaviour.LATE_BRAKE and v[b.agent] ** 2 / (2 * b.decel_mps2) >= to_line - 0.5:
                phase, waited = 1, 0.0
            elif v[b.agent] < 0.2 and to_line < 6.0:
                waited += self.dt_s
                phase = 3 if waited >= b.duration_s else 2
        return DriverState(phase, waited, go_locked)
