"""Upper bound on the relation accuracy reachable from the history: re-draw the hidden scripted behaviour.

    python benchmarks/relation_ceiling.py [--episodes 300] [--seed 1000000] [--resamples 32]
        [--tolerance-m 0.0] [--redraw-agent] [--redraw-drivers]
        [--redraw-routes [--route-proposal {approach,prior}]] [--no-verify] [--json OUT]

The synthetic generator gives one agent of the interacting pair a random scripted behaviour
(free, hesitate, stop, late brake, speed-up), often starting after "now", so the FUTURE (and the
relation label taken from it) depends on a draw that the 1.1 s history does not show. This script
measures how much of the label is decided by such draws, on scenes drawn exactly like a dataset
made by `m2i-sim generate --seed SEED` (the held-out split: seeds 1,000,000 onward).
The chain lives here; its route move in `relation_ceiling_routes.py`, the results and their
summaries in `relation_ceiling_summary.py`.

Method, per episode seed:
  1. Reproduce the scene as `generate_episode` does (same `episode_rng`, family draw and
     `generate_scene`), keeping its `SceneSetup`; raise if the scene differs from
     `generate_episode(seed)` or if re-simulating the setup does not give the scene's tracks.
  2. Grant the predictor everything but the behaviour: routes, initial arc lengths and speeds,
     vehicle sizes, every driver's `DriverParams`, and (unless `--redraw-agent`) which of the
     pair is the scripted one. Conditioning on more can only raise the best reachable accuracy,
     so the result stays an upper bound for any predictor that sees less.
  3. Sample P(behaviour | history, granted) with a Metropolis-Hastings chain of K steps that
     starts at the scene's own setup (an exact posterior draw, so the chain needs no burn-in).
     Its target is prior x [the generator accepts the scene: no route end, no `physics_problem`]
     x [the recorded history -- x, y, vx, vy of every agent at steps 0..CURRENT_INDEX -- is within
     `--tolerance-m` metres and metres per second of the scene's; 0 means bit-identical float32].
     Every move proposes from the prior (or its conditional), so a proposal is accepted exactly
     when it lands in the target's support. The moves, in turn:
       fresh:  a new behaviour from the generator's own `_sample_behaviour`, with a generator
               seeded from (seed, step);
       field:  one drawn field (start_s, duration_s, factor or decel_mps2) of the current
               behaviour replaced by that field of a new draw of the same kind (a kind's fields
               are independent uniforms in `_sample_behaviour`, so this is the prior's
               conditional); a no-op for FREE. It matters when the behaviour visibly started
               before now: a hesitation whose start and factor show in the history is never
               matched by a fresh draw, but its unseen duration is still re-drawn here;
       driver: only with `--redraw-drivers` (the pair's drivers then are NOT granted, except
               their desired speed, which also set the initial speeds and positions): one of
               the pair's (max_accel, headway, critical_gap) -- one aggressiveness draw couples
               them -- or comfort_decel, min_gap or reaction_steps from a new
               `DriverParams.sample` (per-agent draws are independent: the prior's conditional);
       route:  only with `--redraw-routes` (the pair's routes then are NOT granted): both routes
               of the pair from the generator's own `_pick_pair`, with a generator seeded from
               (seed, step), conditioned by rejection on both approach lanes staying; everything
               else kept. See "Routes" below.
     Re-stated generator details (inline there, so they cannot be called): the following-pair
     special case of `sample_setup` (any scripted kind becomes a braking HESITATE of the lead),
     the route-end check of `generate_scene`, which `DriverParams` fields share a draw, and for
     route moves `sample_setup`'s arrival windows, s0 clip bounds and route-end reach check
     (`ARRIVE_FIRST_S` ... `REACH_SPEED_FACTOR`).
  4. Label every chain state with `label_pair` in the scene's interacting order. The label shares
     over the K + 1 states estimate P(label | history, granted); the Bayes-optimal predictor picks
     the argmax and is right with probability max_c P(c | ...). The CEILING is the mean over
     scenes of the largest share. Since max is convex, this estimate is biased UPWARD for finite
     K (and more so for correlated chain states): it stays an upper bound and falls towards the
     true value as K grows.

Reported, overall, per family and per behaviour of the scene (the family is seen; the behaviour
is the hidden draw, so within a behaviour group only the plug-in accuracy is an accuracy, the
"ceiling" there is just how sharp the posterior is): the ceiling; the ceiling of the
NONE-vs-interaction question; the share of scenes whose chain saw one label only ("determined",
also an overestimate for finite K); the accuracy against the ACTUAL labels of the plug-in
predictor "argmax of the accepted fresh draws" (without driver moves these are independent of
the scene's own behaviour given the history: an honest estimate, slightly below the Bayes
accuracy; scenes with no accepted fresh draw -- e.g. a speed-up that visibly began -- fall back to
the chain without its first state, which repeats the scene's own label while the chain has not
moved, and are counted separately); accepted moves per scene; and the fresh-draw-only ceiling for
a sweep of tolerances (larger ones model a predictor that cannot resolve differences that small).
With `--redraw-drivers` the fresh proposals carry the chain's current drivers, so the plug-in and
the sweep are no longer independent of the scene: read the chain's ceiling there. The same holds
for `--redraw-routes` (fresh proposals carry the chain's current routes).

Routes (`--redraw-routes`). The target becomes P(routes, behaviour | history, the rest granted). What
`sample_setup` draws after the pair's routes depends on them in a few places only, each handled:
  * s0 and v0 of a conflicting pair: s0 = entry - v0 (now + arrive), before the entry of the routes'
    FIRST conflict zone, arrive_a ~ U(0, 5.5) s, arrive_b - arrive_a ~ U(-2.5, 2.5) s, clipped to
    [0, entry - 5 m], and v0 = min(v, the route's speed cap at s = 0). Given v0 the arrivals map to s0
    by a shift whose Jacobian (v0_a v0_b) the routes do not change, so keeping s0 and v0 while
    changing the routes is a draw from the right distribution after all: p(s0 | routes, v0) is one
    constant times the indicator that the implied arrivals lie in their windows. A route proposal is
    therefore rejected unless that holds for the new first zone ("arrival window") and v0 is below
    the new cap or sits at an equal cap, the same point mass ("speed cap"). Scenes whose s0 sits at
    a clip bound (a point mass that the routes do weigh differently; 39 of the first 500 held-out
    scenes: 23 cut-in, 11 merge, 5 roundabout) keep their routes granted ("frozen"): granting more
    only raises the bound.
  * Conflict structure: which zone kinds (crossing, merge) the routes share matters only to the
    dynamics, which the re-simulation checks; whether they share a zone at all (conflicting vs
    following pair) changes the s0, v0 and behaviour priors (the following-pair special case).
    Moves between the two are left out ("structure"; on shared approach lanes they cannot occur:
    a following pair starts on one lane, a conflicting pair on two), so the behaviour prior is the
    same under old and new routes and the behaviour is kept; the oracle re-applies a STOP or
    LATE_BRAKE to the new routes' zone. The following-pair case thus needs nothing else (and on
    the highway a following pair has no alternative on its lane, merge scenes have one pair).
  * Placement: a pair agent's s0 >= 0 and route-end reach, and `_clear_of` (the generator's own)
    of the pair and of every other agent against the pair, are re-checked ("placement"); the
    route-end and physics checks of `generate_scene` and the history match apply as for any move.
Why the chain stays a valid MH sampler: the proposal q(r') = p(r' | approach(r') = approach(r)) is
the prior on a set that r and r' both belong to, so q(r | r') / q(r' | r) = p(r) / p(r') and the
MH ratio pi(r') q(r | r') / (pi(r) q(r' | r)) is the indicator of the target's support: the
acceptance test above. Route moves never leave the support and the other moves keep the routes, so
the states with the scene's own routes are draws of the routes-granted posterior: their label
shares give the routes-GRANTED ceiling of the same run (from fewer states, so biased up more).
Leaving out pairs on other approach lanes changes nothing: they start on another lane, metres
away, and never match the history (`--route-proposal prior` proposes from `_pick_pair` itself and
counts those proposals and their acceptances). The approximation: `sample_setup` places each other
agent by retrying until it is clear of those placed, so its placement probability carries a
normaliser 1 / P(clear) that depends slightly on the pair's routes (`_clear_of`'s shared-path test
projects onto the pair's whole route); only its indicator is re-checked and the normaliser ratio is
taken as 1. It can differ from 1 only through placements within ~20 m of a pair agent whose nearest
point on the pair's route lies past where the old and new routes part, so the chain targets the
posterior up to that factor: with routes hidden the ceiling is a fair estimate (still biased up for
finite K) but, strictly, not a proven upper bound. Routes and behaviour change in separate moves; a
search of the first 500 held-out scenes (20-30 prior behaviours per admissible route alternative)
found no alternative whose history matches only under another behaviour, and the chain left the
scene's routes in the same 97 roundabout scenes where that search found a matching alternative.

Deterministic: the same arguments give the same numbers. One process, one thread, ~1.45 s per
scene for K = 32 (the defaults take ~7 min); `--redraw-drivers` with K = 48 about 1.9 s per scene;
`--redraw-routes` with K = 64 about 1.8 s per scene.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from m2i_sim.atomic_write import write_json_atomically
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.synthetic.generator import (
    DEFAULT_FAMILIES,
    FAMILY_CONFIGS,
    WARMUP_STEPS,
    SceneSetup,
    _sample_behaviour,
    episode_rng,
    generate_episode,
    generate_scene,
    physics_problem,
    simulate,
    tracks_from_simulation,
)
from m2i_sim.scenario.synthetic.layouts import Family
from m2i_sim.scenario.synthetic.oracle import Behaviour, BehaviourSpec, DriverParams
from m2i_sim.scenario.synthetic.routes import RouteTables, route_tables
from m2i_sim.scenario.types import CURRENT_INDEX, NUM_STEPS, RelationLabel, Scenario, Tracks

sys.path.insert(0, str(Path(__file__).resolve().parent))
from relation_ceiling_routes import (  # noqa: E402  (benchmarks/relation_ceiling_routes.py)
    NOW_S,
    approach_of,
    pair_routes,
    propose_routes,
    route_prior_problem,
    s0_clipped,
)
from relation_ceiling_summary import (  # noqa: E402  (benchmarks/relation_ceiling_summary.py)
    SWEEP_TOLERANCES_M,
    SceneResult,
    counts_of,
    format_table,
    max_share,
    report,
    scene_record,
)

HISTORY_STEPS = CURRENT_INDEX + 1
BEHAVIOUR_FIELDS = ("start_s", "duration_s", "factor", "decel_mps2")  # the drawn numbers of a BehaviourSpec
# `DriverParams` fields re-drawn together (one aggressiveness draw sets the first three); the desired
# speed is never re-drawn: `sample_setup` derived the initial speeds and positions from it.
DRIVER_BLOCKS = (("max_accel_mps2", "headway_s", "critical_gap_s"), ("comfort_decel_mps2",), ("min_gap_m",),
                 ("reaction_steps",))
SEED_TAG = 0x43454C  # keeps this script's streams apart from the generator's
SAME_KIND_TRIES = 200  # prior draws to find one of a given kind (the rarest kind has prior 0.15)



@dataclasses.dataclass(frozen=True)
class Variant:
    """One re-simulated setup.

    position_gap_m / speed_gap_mps: largest history difference to the scene (all agents, steps
    0..CURRENT_INDEX). problem: None when the generator would accept it; "history" when the
    history is off by more than the largest tolerance of interest (its future was then not
    simulated); else the generator's rejection reason ("route end", "overlap", "acceleration",
    "teleport"). label: its relation in the scene's interacting order, or None when rejected.
    """

    setup: SceneSetup
    position_gap_m: float
    speed_gap_mps: float
    problem: str | None
    label: RelationLabel | None

    def matches(self, tolerance_m: float) -> bool:
        """Accepted by the generator, with a history within `tolerance_m` (m and m/s) of the scene's."""
        return (self.problem is None and self.position_gap_m <= tolerance_m
                and self.speed_gap_mps <= tolerance_m)


# --- reproducing the scene ------------------------------------------------------------------------


def reproduce_episode(seed: int, families: Sequence[Family] = DEFAULT_FAMILIES) -> tuple[Scenario, SceneSetup]:
    """The scene of an episode seed and its setup, drawn exactly as `generate_episode` draws it."""
    rng = episode_rng(seed)
    family = families[int(rng.integers(len(families)))]
    return generate_scene(family, rng, seed)


def check_reproduction(scene: Scenario, seed: int, families: Sequence[Family] = DEFAULT_FAMILIES) -> None:
    """Raise if `scene` is not what `generate_episode(seed)` gives (id, relation, pair, every track field)."""
    expected = generate_episode(seed, families)
    same = (scene.scenario_id == expected.scenario_id and scene.relation == expected.relation
            and np.array_equal(scene.interacting, expected.interacting)
            and all(np.array_equal(getattr(scene.tracks, f.name), getattr(expected.tracks, f.name))
                    for f in dataclasses.fields(scene.tracks)))
    if not same:
        raise RuntimeError(f"seed {seed}: the reproduced scene differs from generate_episode "
                           f"({scene.relation} vs {expected.relation})")


def has_conflict_zone(setup: SceneSetup) -> bool:
    """Whether the designated pair (agents 0 and 1) share a conflict zone; False for a following pair."""
    tables = route_tables(setup.family)
    return bool(tables.zone_kind[setup.route_index[0], setup.route_index[1]].any())


def scene_label(scene: Scenario) -> RelationLabel:
    return scene.relation.label_for(*(int(a) for a in scene.interacting))


def label_of(tracks: Tracks, scene: Scenario) -> RelationLabel:
    """The relation of `tracks` in the scene's interacting order."""
    first, second = (int(a) for a in scene.interacting)
    return label_pair(tracks, first, second, CURRENT_INDEX).label_for(first, second)


# --- proposals ------------------------------------------------------------------------------------


def step_rng(seed: int, step: int) -> np.random.Generator:
    """The generator of chain step `step` of episode `seed`, independent of every other step's."""
    return np.random.default_rng(np.random.SeedSequence([SEED_TAG, seed, step]))


def draw_behaviour(rng: np.random.Generator, setup: SceneSetup, conflict: bool, redraw_agent: bool) -> BehaviourSpec:
    """A new behaviour from the generator's prior, given everything else of the setup.

    With a conflict zone the scripted agent is the setup's (with `redraw_agent`: drawn like
    `sample_setup` draws it). For a following pair this re-states `sample_setup`'s special case:
    any scripted kind becomes a braking HESITATE of the lead, agent 0 (FREE ignores its agent).
    """
    if conflict:
        agent = int(rng.integers(2)) if redraw_agent else setup.behaviour.agent
        return _sample_behaviour(rng, agent, 1 - agent, NOW_S)
    behaviour = _sample_behaviour(rng, 0, 1, NOW_S)
    if behaviour.kind is not Behaviour.FREE:
        behaviour = BehaviourSpec(Behaviour.HESITATE, 0, 1, start_s=NOW_S + rng.uniform(-0.5, 4.0),
                                  duration_s=rng.uniform(1.0, 4.0), factor=rng.uniform(0.0, 0.4))
    return behaviour


def refresh_one_field(rng: np.random.Generator, current: BehaviourSpec, setup: SceneSetup,
                      conflict: bool) -> BehaviourSpec | None:
    """`current` with one drawn field replaced by the same field of a new same-kind draw; None for FREE.

    The field is picked uniformly among those the new draw sets differently (for continuous draws:
    all fields of the kind), so the move is symmetric in that choice.
    """
    for _ in range(SAME_KIND_TRIES):
        fresh = draw_behaviour(rng, setup, conflict, redraw_agent=False)
        if fresh.kind is current.kind:
            break
    else:
        raise RuntimeError(f"no {current.kind.name} behaviour in {SAME_KIND_TRIES} prior draws")
    fields = [name for name in BEHAVIOUR_FIELDS if getattr(fresh, name) != getattr(current, name)]
    if not fields:
        return None
    name = fields[int(rng.integers(len(fields)))]
    return dataclasses.replace(current, **{name: getattr(fresh, name)})


def refresh_driver_block(rng: np.random.Generator, setup: SceneSetup) -> DriverParams:
    """The setup's drivers with one `DRIVER_BLOCKS` entry of one of the pair (agent 0 or 1) taken
    from a new `DriverParams.sample`; the other agents' drivers stay granted."""
    agent = int(rng.integers(2))
    block = DRIVER_BLOCKS[int(rng.integers(len(DRIVER_BLOCKS)))]
    fresh = DriverParams.sample(rng, setup.num_agents, FAMILY_CONFIGS[setup.family].speed_range_mps)
    fields = {}
    for f in dataclasses.fields(DriverParams):
        values = getattr(setup.driver, f.name).copy()  # (A,)
        if f.name in block:
            values[agent] = getattr(fresh, f.name)[agent]
        fields[f.name] = values
    return DriverParams(**fields)


def with_behaviour(setup: SceneSetup, behaviour: BehaviourSpec) -> SceneSetup:
    return dataclasses.replace(setup, behaviour=behaviour, pair=(behaviour.agent, behaviour.partner))


def moves_of(redraw_drivers: bool, redraw_routes: bool = False) -> tuple[str, ...]:
    """The chain's moves, applied in turn (step k makes move k mod len)."""
    return ("fresh", "field") + (("driver",) if redraw_drivers else ()) + (("route",) if redraw_routes else ())


def propose(move: str, rng: np.random.Generator, current: SceneSetup, conflict: bool,
            redraw_agent: bool, tables: RouteTables | None = None, same_approach: bool = True) -> SceneSetup | None:
    """The proposal of one move from the current state; None when the move has nothing to change."""
    if move == "fresh":
        return with_behaviour(current, draw_behaviour(rng, current, conflict, redraw_agent))
    if move == "field":
        behaviour = refresh_one_field(rng, current.behaviour, current, conflict)
        return None if behaviour is None else with_behaviour(current, behaviour)
    if move == "route":
        return propose_routes(rng, current, tables or route_tables(current.family), same_approach)
    return dataclasses.replace(current, driver=refresh_driver_block(rng, current))


# --- re-simulation --------------------------------------------------------------------------------


def history_gap(tracks: Tracks, reference: Tracks) -> tuple[float, float]:
    """Largest position (m) and velocity (m/s) difference over the history steps of all agents."""
    h = slice(0, HISTORY_STEPS)
    dx = tracks.x_m[:, h].astype(np.float64) - reference.x_m[:, h]  # (A, H)
    dy = tracks.y_m[:, h].astype(np.float64) - reference.y_m[:, h]
    dvx = tracks.vx_mps[:, h].astype(np.float64) - reference.vx_mps[:, h]
    dvy = tracks.vy_mps[:, h].astype(np.float64) - reference.vy_mps[:, h]
    return float(np.hypot(dx, dy).max()), float(np.hypot(dvx, dvy).max())


def simulate_variant(scene: Scenario, setup: SceneSetup, tables: RouteTables, max_gap_m: float) -> Variant:
    """Simulate a variant of the scene's setup and apply the generator's acceptance.

    The history is simulated first; a variant off by more than `max_gap_m` is rejected without
    simulating its future (the oracle is causal: a full run's first steps are the same).
    """
    short = simulate(setup, tables, num_steps=WARMUP_STEPS + HISTORY_STEPS)
    position_gap_m, speed_gap_mps = history_gap(tracks_from_simulation(setup, tables, short), scene.tracks)
    if max(position_gap_m, speed_gap_mps) > max_gap_m:
        return Variant(setup, position_gap_m, speed_gap_mps, "history", None)
    sim = simulate(setup, tables, num_steps=WARMUP_STEPS + NUM_STEPS)
    route_length_m = np.array([tables.routes[r].length_m for r in setup.route_index])  # (A,)
    if (sim.s_m.max(axis=0) > route_length_m - 1.0).any():  # as `generate_scene` checks
        return Variant(setup, position_gap_m, speed_gap_mps, "route end", None)
    tracks = tracks_from_simulation(setup, tables, sim)
    problem = physics_problem(tracks)
    if problem is not None:
        return Variant(setup, position_gap_m, speed_gap_mps, problem.split()[0], None)
    return Variant(setup, position_gap_m, speed_gap_mps, None, label_of(tracks, scene))


def behaviour_group(behaviour: BehaviourSpec) -> str:
    """The kind, and for the timed kinds whether it started before now (then its start shows in the history)."""
    if behaviour.kind in (Behaviour.HESITATE, Behaviour.SPEED_UP):
        return f"{behaviour.kind.name}{'<now' if behaviour.start_s < NOW_S else '>now'}"
    return behaviour.kind.name


def scene_posterior(seed: int, resamples: int, tolerance_m: float = 0.0, redraw_agent: bool = False,
                    redraw_drivers: bool = False, families: Sequence[Family] = DEFAULT_FAMILIES,
                    verify: bool = True, redraw_routes: bool = False, same_approach: bool = True) -> SceneResult:
    """Run the chain of one episode seed (see the module docstring)."""
    scene, setup = reproduce_episode(seed, families)
    if verify:
        check_reproduction(scene, seed, families)
    tables = route_tables(setup.family)
    conflict = has_conflict_zone(setup)
    actual = scene_label(scene)
    max_gap_m = max(tolerance_m, *SWEEP_TOLERANCES_M)
    own = simulate_variant(scene, setup, tables, max_gap_m)
    if own.position_gap_m != 0.0 or own.speed_gap_mps != 0.0 or own.problem is not None or own.label is not actual:
        raise RuntimeError(f"seed {seed}: re-simulating the scene's own setup does not give the scene "
                           f"(gaps {own.position_gap_m} m, {own.speed_gap_mps} m/s, {own.problem}, {own.label})")

    own_routes = pair_routes(setup)
    frozen = redraw_routes and s0_clipped(setup, tables)
    if redraw_routes and not frozen and (problem := route_prior_problem(setup, setup, tables)) is not None:
        raise RuntimeError(f"seed {seed}: the scene's own routes fail the re-stated sample_setup checks ({problem})")
    moves = moves_of(redraw_drivers, redraw_routes)
    current, chain, fresh, on_own_routes = own, [own.label], [], [own.label]
    proposed: collections.Counter[str] = collections.Counter()
    accepted: collections.Counter[str] = collections.Counter()
    rejections: collections.Counter[str] = collections.Counter()
    route_moves: collections.Counter[str] = collections.Counter()
    for step in range(resamples):
        move = moves[step % len(moves)]
        proposal = None
        if not (move == "route" and frozen):
            proposal = propose(move, step_rng(seed, step), current.setup, conflict, redraw_agent, tables, same_approach)
        if proposal is not None:  # (None: nothing to re-draw, the chain stays)
            proposed[move] += 1
            prior_problem = route_prior_problem(proposal, current.setup, tables) if move == "route" else None
            if prior_problem is None:
                variant = simulate_variant(scene, proposal, tables, max_gap_m)
            else:  # outside the generator's support for the granted s0, v0 and placements: not simulated
                variant = Variant(proposal, float("inf"), float("inf"), prior_problem, None)
            if move == "fresh":
                fresh.append(variant)
            ok = variant.matches(tolerance_m)
            if move == "route":
                moved = approach_of(tables, pair_routes(proposal)) != approach_of(tables, pair_routes(current.setup))
                route_moves["proposed"] += 1
                route_moves["accepted"] += ok
                route_moves["approach changed"] += moved
                route_moves["approach changed accepted"] += moved and ok
                if not ok:
                    route_moves[f"rejected: {'history' if variant.problem is None else variant.problem}"] += 1
            if ok:
                current = variant
                accepted[move] += 1
            else:
                rejections["history" if variant.problem is None else variant.problem] += 1
        chain.append(current.label)
        if pair_routes(current.setup) == own_routes:
            on_own_routes.append(current.label)

    return SceneResult(
        seed=seed, family=setup.family.value, behaviour=behaviour_group(setup.behaviour), actual=actual,
        chain_counts=counts_of(chain), chain_without_first=counts_of(chain[1:]),
        fresh_counts={tol: counts_of([v.label for v in fresh if v.matches(tol)])
                      for tol in sorted({tolerance_m, *SWEEP_TOLERANCES_M})},
        proposed={m: proposed[m] for m in moves}, accepted={m: accepted[m] for m in moves},
        rejections=dict(sorted(rejections.items())),
        own_route_counts=counts_of(on_own_routes) if redraw_routes else None, routes_frozen=frozen,
        route_moves=dict(sorted(route_moves.items())),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1_000_000, help="first episode seed (held-out split)")
    parser.add_argument("--resamples", type=int, default=32, help="chain steps K per scene")
    parser.add_argument("--tolerance-m", type=float, default=0.0,
                        help="history match tolerance, m and m/s (0: bit-identical float32 histories)")
    parser.add_argument("--redraw-agent", action="store_true",
                        help="do not grant which of the pair is scripted (a tighter bound)")
    parser.add_argument("--redraw-drivers", action="store_true",
                        help="do not grant the pair's driver parameters but desired speed (a tighter bound)")
    parser.add_argument("--redraw-routes", action="store_true",
                        help="do not grant the pair's routes: re-draw them from the generator's prior (a tighter bound)")
    parser.add_argument("--route-proposal", choices=("approach", "prior"), default="approach",
                        help="route proposals from the prior given the pair's approach lanes (default), or the prior")
    parser.add_argument("--no-verify", action="store_true", help="skip the generate_episode cross-check")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    for family in DEFAULT_FAMILIES:
        route_tables(family)  # built once, before timing
    start = time.perf_counter()
    results = []
    for i, seed in enumerate(range(args.seed, args.seed + args.episodes)):
        results.append(scene_posterior(seed, args.resamples, args.tolerance_m, args.redraw_agent,
                                       args.redraw_drivers, verify=not args.no_verify,
                                       redraw_routes=args.redraw_routes,
                                       same_approach=args.route_proposal == "approach"))
        if (i + 1) % 20 == 0 or i + 1 == args.episodes:
            ceiling = np.mean([max_share(r.chain_counts) for r in results])
            print(f"[{i + 1}/{args.episodes}] {time.perf_counter() - start:.0f} s, ceiling so far {ceiling:.3f}",
                  file=sys.stderr, flush=True)
    wall_s = time.perf_counter() - start
    summary = report(results, args.tolerance_m)
    print(f"relation ceiling: seeds [{args.seed}, {args.seed + args.episodes}), K={args.resamples} chain steps "
          f"({'/'.join(moves_of(args.redraw_drivers, args.redraw_routes))}), history tolerance {args.tolerance_m} m "
          f"and m/s, redraw agent {args.redraw_agent}, redraw drivers {args.redraw_drivers}, redraw routes "
          f"{args.redraw_routes}{f' ({args.route_proposal} proposals)' if args.redraw_routes else ''}, {wall_s:.0f} s")
    print(format_table(summary))
    if args.json:
        arguments = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
        write_json_atomically(args.json, {"args": arguments, "wall_s": wall_s, "summary": summary,
                                          "scenes": [scene_record(r) for r in results]})
        print(f"written to {args.json}")


if __name__ == "__main__":
    main()
