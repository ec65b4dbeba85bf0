"""The pair's routes as a hidden draw (`benchmarks/relation_ceiling.py --redraw-routes`): the chain's route
move and the prior checks it needs, re-stated from the synthetic generator's `sample_setup`.

A route proposal re-draws the designated pair's routes with the generator's own `_pick_pair`
(`propose_routes`, by default given both approach lanes); `route_prior_problem` says why
`sample_setup` could not have drawn the proposal with the current state's prior weight.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.scenario.synthetic.generator import WARMUP_STEPS, SceneSetup, _clear_of, _pick_pair, _place
from m2i_sim.scenario.synthetic.routes import MAX_ROUTE_SPEED_MPS, RouteTables
from m2i_sim.scenario.types import CURRENT_INDEX, DT_S, NUM_STEPS

NOW_S = (WARMUP_STEPS + CURRENT_INDEX) * DT_S  # scene time of "now" in the simulation (warm-up included)
SAME_APPROACH_TRIES = 20_000  # `_pick_pair` draws to find one on the current approach lanes (rarest ~1 %)
# Re-stated from `sample_setup` (inline there, so they cannot be called): a conflicting pair arrives at
# its first zone arrive_a ~ U(0, 5.5) s and arrive_b = arrive_a + U(-2.5, 2.5) s after now, which sets
# s0 = zone entry - v0 * (now + arrive), clipped to [0, zone entry - 5 m]; a pair agent is placed only
# if min(1.3 * desired speed, MAX_ROUTE_SPEED_MPS) over the horizon keeps it on its route.
ARRIVE_FIRST_S = (0.0, 5.5)
ARRIVE_OFFSET_S = (-2.5, 2.5)
ZONE_MARGIN_M = 5.0
REACH_SPEED_FACTOR = 1.3
HORIZON_S = (WARMUP_STEPS + NUM_STEPS) * DT_S


def pair_routes(setup: SceneSetup) -> tuple[int, int]:
    """The routes of the designated pair (agents 0 and 1, as `sample_setup` places them)."""
    return int(setup.route_index[0]), int(setup.route_index[1])


def approach_of(tables: RouteTables, routes: tuple[int, int]) -> tuple[str, str]:
    """Where each route starts (`RouteSpec.origin`: the arm, ramp or lane, i.e. the first lane)."""
    return tables.routes[routes[0]].spec.origin, tables.routes[routes[1]].spec.origin


def first_zone_entries(tables: RouteTables, routes: tuple[int, int]) -> tuple[float, float] | None:
    """Where the pair's first conflict zone starts on each route, as `sample_setup` takes it (numpy
    floats, so that its clip bounds compare exactly); None for a following pair (no zone)."""
    a, b = routes
    zone = np.nonzero(tables.zone_kind[a, b])[0]
    if not zone.size:
        return None
    return tables.zone_a_m[a, b, zone[0], 0], tables.zone_b_m[a, b, zone[0], 0]


def s0_clipped(setup: SceneSetup, tables: RouteTables) -> bool:
    """Whether a conflicting pair's s0 sits at one of `sample_setup`'s clip bounds (0, or the zone
    entry - 5 m): a point mass whose weight depends on the routes, so such scenes keep their routes."""
    entries = first_zone_entries(tables, pair_routes(setup))
    return entries is not None and any(setup.s0_m[k] == 0.0 or setup.s0_m[k] == entries[k] - ZONE_MARGIN_M
                                       for k in range(2))


def route_prior_problem(setup: SceneSetup, current: SceneSetup, tables: RouteTables) -> str | None:
    """Why `sample_setup` could not have drawn `setup` (the pair on new routes, everything else as in
    `current`), or would have drawn it with another prior weight than `current`; None if neither.

    "structure": one pair conflicts and the other follows (s0, v0 and behaviour have other priors
    there; never on shared approach lanes anyway). "speed cap": v0 above the new routes' cap at 0, or
    v0 at the old cap (a point mass) where the new cap differs. "arrival window": an s0 the new first
    zone cannot give -- implied arrivals outside the windows, or s0 at a clip bound. "placement": an
    s0 below 0 or a reach past the route end (a pair agent), or a pair agent and anyone else closer
    than `_clear_of` allows.
    """
    routes, old = pair_routes(setup), pair_routes(current)
    entries = first_zone_entries(tables, routes)
    if (entries is None) != (first_zone_entries(tables, old) is None):
        return "structure"
    s0, v0, desired = setup.s0_m, setup.v0_mps, setup.driver.desired_speed_mps
    if entries is not None:
        for k, r in enumerate(routes):
            cap, old_cap = tables.routes[r].speed_cap_at(0.0), tables.routes[old[k]].speed_cap_at(0.0)
            if not (v0[k] < cap or v0[k] == cap == old_cap):
                return "speed cap"
        if not all(0.0 < s0[k] < entries[k] - ZONE_MARGIN_M for k in range(2)):
            return "arrival window"
        arrive = [(entries[k] - s0[k]) / v0[k] - NOW_S for k in range(2)]
        if not (ARRIVE_FIRST_S[0] <= arrive[0] <= ARRIVE_FIRST_S[1]
                and ARRIVE_OFFSET_S[0] <= arrive[1] - arrive[0] <= ARRIVE_OFFSET_S[1]):
            return "arrival window"
    placed = []
    for k, r in enumerate(routes):
        new = _place(tables, r, s0[k], v0[k])
        reach_m = s0[k] + min(REACH_SPEED_FACTOR * desired[k], MAX_ROUTE_SPEED_MPS) * HORIZON_S
        if s0[k] < 0 or reach_m > tables.routes[r].length_m or not _clear_of(tables, new, placed):
            return "placement"
        placed.append(new)
    for k in range(2, setup.num_agents):  # the others were placed clear of the pair (and of each other)
        if not _clear_of(tables, _place(tables, int(setup.route_index[k]), s0[k], v0[k]), placed):
            return "placement"
    return None


def propose_routes(rng: np.random.Generator, current: SceneSetup, tables: RouteTables,
                   same_approach: bool = True) -> SceneSetup | None:
    """`current` with the pair's routes re-drawn by the generator's `_pick_pair` (all else kept);
    None when the draw is the current pair.

    With `same_approach` the draw is from the prior conditioned on both approach lanes (route
    origins) staying as they are, by rejection: a pair on another approach lane starts elsewhere and
    cannot match the history, so it has no posterior weight.
    """
    old = pair_routes(current)
    for _ in range(SAME_APPROACH_TRIES):
        a, b = _pick_pair(current.family, tables, rng)
        routes = (int(a), int(b))
        if not same_approach or approach_of(tables, routes) == approach_of(tables, old):
            break
    else:
        raise RuntimeError(f"no {approach_of(tables, old)} pair in {SAME_APPROACH_TRIES} prior draws")
    if routes == old:
        return None
    index = current.route_index.copy()
    index[:2] = routes
    return dataclasses.replace(current, route_index=index)
