"""The relation-ceiling estimator (benchmarks/relation_ceiling.py) on a few real generated episodes.

Seeds (held-out split): 1000000 is a cut-in following pair whose lead got a braking HESITATE
(the generator's following-pair special case), 1000002 an intersection with a LATE_BRAKE, 1000007
another following pair whose lead drives FREE. 105 and 1379 (training split) are two of the few
intersection scenes where another route from the same approach lanes gives a bit-identical history
(found by searching seeds 0..1500: 2 of ~375 intersection scenes; none of the first 113 held-out ones).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from m2i_sim.scenario.synthetic import generator
from m2i_sim.scenario.synthetic.oracle import Behaviour, BehaviourSpec
from m2i_sim.scenario.synthetic.routes import route_tables
from m2i_sim.scenario.types import RelationLabel

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "relation_ceiling.py"
FOLLOWING_SEED, CONFLICT_SEED, FREE_SEED = 1_000_000, 1_000_002, 1_000_007
ROUTE_AMBIGUOUS_SEEDS = (105, 1379)  # intersections: arm3-straight or arm3-left against arm0-straight


def _load():
    spec = importlib.util.spec_from_file_location("benchmark_relation_ceiling", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


rc = _load()  # puts benchmarks/ on sys.path for its two sibling modules, imported below
import relation_ceiling_routes as rc_routes  # noqa: E402  (benchmarks/relation_ceiling_routes.py)
import relation_ceiling_summary as rc_summary  # noqa: E402  (benchmarks/relation_ceiling_summary.py)


@pytest.fixture(scope="module")
def conflict_scene():
    scene, setup = rc.reproduce_episode(CONFLICT_SEED)
    return scene, setup, route_tables(setup.family)


def test_script_has_a_main_guard():
    assert 'if __name__ == "__main__":' in SCRIPT.read_text(encoding="utf-8")
    assert callable(rc.main)


@pytest.mark.parametrize("seed", [FOLLOWING_SEED, CONFLICT_SEED])
def test_reproduction_equals_generate_episode(seed):
    scene, setup = rc.reproduce_episode(seed)
    expected = generator.generate_episode(seed)
    assert scene.relation == expected.relation
    np.testing.assert_array_equal(scene.tracks.xy_m, expected.tracks.xy_m)
    rc.check_reproduction(scene, seed)  # does not raise
    assert rc.has_conflict_zone(setup) is (seed == CONFLICT_SEED)


def test_check_reproduction_catches_a_different_scene():
    scene, _ = rc.reproduce_episode(CONFLICT_SEED)
    with pytest.raises(RuntimeError, match="differs"):
        rc.check_reproduction(scene, CONFLICT_SEED + 1)


@pytest.mark.parametrize("seed", [FOLLOWING_SEED, CONFLICT_SEED])
def test_draw_behaviour_is_the_generators_draw(seed, monkeypatch):
    """From the generator's stream state at its behaviour draw, `draw_behaviour` gives the setup's
    behaviour: checks the re-stated following-pair special case against `sample_setup` itself."""
    states = []
    original = generator._sample_behaviour

    def recording(rng, *args):
        states.append(copy.deepcopy(rng.bit_generator.state))
        return original(rng, *args)

    monkeypatch.setattr(generator, "_sample_behaviour", recording)
    _, setup = rc.reproduce_episode(seed)
    rng = np.random.default_rng()
    rng.bit_generator.state = states[-1]  # the accepted (last) attempt's draw
    drawn = rc.draw_behaviour(rng, setup, rc.has_conflict_zone(setup), redraw_agent=False)
    assert drawn == setup.behaviour
    if seed == FOLLOWING_SEED:
        assert setup.behaviour.kind is Behaviour.HESITATE and setup.behaviour.agent == 0


def test_own_setup_is_accepted_with_the_scene_label(conflict_scene):
    scene, setup, tables = conflict_scene
    own = rc.simulate_variant(scene, setup, tables, max_gap_m=0.0)
    assert own.matches(0.0)
    assert (own.position_gap_m, own.speed_gap_mps) == (0.0, 0.0)
    assert own.label is rc.scene_label(scene)


def test_short_simulation_is_a_prefix_of_the_full_one(conflict_scene):
    _, setup, tables = conflict_scene
    full = generator.simulate(setup, tables)
    short = generator.simulate(setup, tables, num_steps=generator.WARMUP_STEPS + rc.HISTORY_STEPS)
    np.testing.assert_array_equal(short.s_m, full.s_m[: short.s_m.shape[0]])
    np.testing.assert_array_equal(short.v_mps, full.v_mps[: short.v_mps.shape[0]])


def test_a_hesitation_is_invisible_until_it_starts():
    """In a FREE scene a hesitation starting after now leaves the history bit-identical; one
    starting a second before now changes it and is rejected."""
    scene, setup = rc.reproduce_episode(FREE_SEED)
    tables = route_tables(setup.family)
    assert setup.behaviour.kind is Behaviour.FREE
    agent, partner = setup.pair

    def hesitation(start_s):
        behaviour = BehaviourSpec(Behaviour.HESITATE, agent, partner, start_s=start_s, duration_s=3.0, factor=0.0)
        return rc.simulate_variant(scene, rc.with_behaviour(setup, behaviour), tables, max_gap_m=0.05)

    later = hesitation(rc_routes.NOW_S + 0.05)
    assert (later.position_gap_m, later.speed_gap_mps) == (0.0, 0.0) and later.matches(0.0)
    earlier = hesitation(rc_routes.NOW_S - 1.0)
    assert earlier.position_gap_m > 0.05
    assert earlier.problem == "history" and earlier.label is None and not earlier.matches(0.05)


def test_late_brake_is_visible_before_it_brakes(conflict_scene):
    """The LATE_BRAKE scene's agent does not yield where a FREE driver would: FREE is rejected at 0 m."""
    scene, setup, tables = conflict_scene
    free = BehaviourSpec(Behaviour.FREE, *setup.pair)
    variant = rc.simulate_variant(scene, rc.with_behaviour(setup, free), tables, max_gap_m=0.0)
    assert variant.position_gap_m > 0.0 and not variant.matches(0.0)


def test_refresh_one_field_changes_one_field_of_the_same_kind(conflict_scene):
    _, setup, _ = conflict_scene
    current = BehaviourSpec(Behaviour.HESITATE, setup.pair[0], setup.pair[1], start_s=3.0, duration_s=2.0, factor=0.2)
    new = rc.refresh_one_field(np.random.default_rng(0), current, setup, conflict=True)
    assert new.kind is Behaviour.HESITATE and (new.agent, new.partner) == (current.agent, current.partner)
    changed = [f for f in rc.BEHAVIOUR_FIELDS if getattr(new, f) != getattr(current, f)]
    assert len(changed) == 1 and changed[0] in ("start_s", "duration_s", "factor")
    free = BehaviourSpec(Behaviour.FREE, setup.pair[0], setup.pair[1])
    assert rc.refresh_one_field(np.random.default_rng(0), free, setup, conflict=True) is None


def test_refresh_driver_block_changes_one_agent_only(conflict_scene):
    _, setup, _ = conflict_scene
    new = rc.refresh_driver_block(np.random.default_rng(3), setup)
    changed = {f.name: np.nonzero(getattr(new, f.name) != getattr(setup.driver, f.name))[0]
               for f in dataclasses.fields(new)}
    agents = {int(a) for idx in changed.values() for a in idx}
    names = {name for name, idx in changed.items() if len(idx)}
    assert len(agents) <= 1 and agents <= {0, 1}  # one of the pair
    assert any(names <= set(block) for block in rc.DRIVER_BLOCKS)
    assert "desired_speed_mps" not in names


def test_scene_posterior_counts_its_chain_and_is_deterministic():
    result = rc.scene_posterior(CONFLICT_SEED, resamples=6, verify=False)
    again = rc.scene_posterior(CONFLICT_SEED, resamples=6, verify=False)
    for field in ("chain_counts", "chain_without_first"):
        np.testing.assert_array_equal(getattr(result, field), getattr(again, field))
    assert (result.proposed, result.accepted, result.rejections) == (again.proposed, again.accepted, again.rejections)
    assert result.chain_counts.sum() == 7 and result.chain_without_first.sum() == 6
    # The first state is the scene's own: the two count vectors differ by one count of its label.
    own = (np.array(rc_summary.CLASSES) == result.actual).astype(np.int64)
    np.testing.assert_array_equal(result.chain_counts - result.chain_without_first, own)
    # Moves alternate fresh, field: three of each; every proposal is accepted or rejected, once.
    assert result.proposed == {"fresh": 3, "field": 3}
    assert sum(result.accepted.values()) + sum(result.rejections.values()) == 6
    # A fresh proposal enters the chain exactly when it matches at the chain's tolerance (0 m), and a
    # proposal within a tolerance is within every larger one.
    assert sorted(result.fresh_counts) == sorted(set(rc_summary.SWEEP_TOLERANCES_M) | {0.0})
    assert result.fresh_counts[0.0].sum() == result.accepted["fresh"]
    sizes = [int(result.fresh_counts[t].sum()) for t in sorted(result.fresh_counts)]
    assert sizes == sorted(sizes) and sizes[-1] <= result.proposed["fresh"]
    if sum(result.accepted.values()) == 0:  # a chain that never moves stays on the scene's label
        np.testing.assert_array_equal(result.chain_counts, 7 * own)


@pytest.mark.parametrize("counts, most, interacting", [
    ([3, 1, 0], 3 / 4, 1.0),  # (FIRST, SECOND, NONE)
    ([1, 1, 2], 2 / 4, 2 / 4),
    ([0, 0, 5], 1.0, 1.0),
    ([2, 2, 2], 1 / 3, 2 / 3),
    ([1, 0, 3], 3 / 4, 3 / 4),
])
def test_shares_of_hand_counted_chains(counts, most, interacting):
    assert rc_summary.max_share(np.array(counts)) == pytest.approx(most)
    assert rc_summary.interaction_share(np.array(counts)) == pytest.approx(interacting)


def test_summary_numbers():
    def result(chain, fresh, actual):
        return rc_summary.SceneResult(seed=0, family="merge", behaviour="FREE", actual=actual,
                              chain_counts=np.array(chain), chain_without_first=np.array(chain),
                              fresh_counts={0.0: np.array(fresh)}, proposed={"fresh": 1, "field": 1},
                              accepted={"fresh": 1, "field": 0}, rejections={})

    first, second = RelationLabel.FIRST_INFLUENCES, RelationLabel.SECOND_INFLUENCES
    results = [result([3, 1, 0], [2, 0, 0], first),  # max share 0.75, interaction 1.0, plug-in right
               result([1, 1, 2], [0, 1, 0], second),  # max share 0.5, interaction 0.5, plug-in right
               result([0, 0, 4], [0, 0, 0], first)]  # determined NONE, actual FIRST, fallback wrong
    s = rc_summary.summarise(results, 0.0)
    assert s["ceiling"] == pytest.approx((0.75 + 0.5 + 1.0) / 3)
    assert s["ceiling_none_vs_interaction"] == pytest.approx((1.0 + 0.5 + 1.0) / 3)
    assert s["determined_share"] == pytest.approx(1 / 3)
    assert s["plug_in_accuracy"] == pytest.approx(2 / 3)
    assert s["plug_in_accuracy_with_fresh"] == 1.0 and s["scenes_with_fresh"] == 2
    assert s["fresh_ceiling_by_tolerance_m"]["0.0"] == pytest.approx((1.0 + 1.0 + 1.0) / 3)
    assert "ceiling" in rc_summary.format_table(rc_summary.report(results, 0.0))


# --- --redraw-routes ------------------------------------------------------------------------------


def test_redraw_routes_runs_and_reports(conflict_scene):
    _, setup, tables = conflict_scene
    assert rc.moves_of(False, True) == ("fresh", "field", "route")
    assert rc_routes.route_prior_problem(setup, setup, tables) is None  # the scene's own routes pass the re-stated checks
    result = rc.scene_posterior(CONFLICT_SEED, resamples=6, verify=False, redraw_routes=True)
    assert set(result.proposed) == {"fresh", "field", "route"} and result.chain_counts.sum() == 7
    assert result.own_route_counts is not None and 1 <= result.own_route_counts.sum() <= 7
    assert not result.routes_frozen
    table = rc_summary.format_table(rc_summary.report([result], 0.0))
    assert "routes hidden" in table and "acc route" in table
    summary = rc_summary.summarise([result], 0.0)
    assert summary["ceiling_routes_granted"] >= 1 / 3 and 0.0 <= summary["other_route_state_share"] <= 1.0


def test_same_approach_route_proposals_keep_both_approach_lanes(conflict_scene):
    _, setup, tables = conflict_scene
    own = rc_routes.approach_of(tables, rc_routes.pair_routes(setup))
    kept = [rc_routes.propose_routes(np.random.default_rng(i), setup, tables) for i in range(40)]
    kept = [p for p in kept if p is not None]
    assert kept and all(rc_routes.approach_of(tables, rc_routes.pair_routes(p)) == own for p in kept)
    for p in kept:  # only the pair's routes change
        np.testing.assert_array_equal(p.route_index[2:], setup.route_index[2:])
        assert p.behaviour == setup.behaviour and p.s0_m is setup.s0_m
    drawn = [rc_routes.propose_routes(np.random.default_rng(i), setup, tables, same_approach=False) for i in range(40)]
    assert any(p is not None and rc_routes.approach_of(tables, rc_routes.pair_routes(p)) != own for p in drawn)


def test_route_proposals_that_change_the_approach_lane_fail_the_history(conflict_scene):
    """Prior draws of the pair's routes (`_pick_pair`) that start either agent on another arm put it
    metres away from the recorded history: the history match rejects every one of them."""
    scene, setup, tables = conflict_scene
    own = rc_routes.approach_of(tables, rc_routes.pair_routes(setup))
    moved = []
    for i in range(30):
        proposal = rc_routes.propose_routes(rc.step_rng(CONFLICT_SEED, i), setup, tables, same_approach=False)
        if proposal is not None and rc_routes.approach_of(tables, rc_routes.pair_routes(proposal)) != own:
            moved.append(rc.simulate_variant(scene, proposal, tables, max_gap_m=0.2))
    assert len(moved) >= 10
    assert all(v.problem == "history" and v.position_gap_m > 3.0 and not v.matches(0.2) for v in moved)


def test_route_structure_changes_are_left_out():
    """A following pair (one cut-in lane) re-routed into a cut-in (a lane change into the partner's
    lane: a merge zone) is another structure."""
    _, setup = rc.reproduce_episode(FOLLOWING_SEED)
    tables = route_tables(setup.family)
    index = setup.route_index.copy()
    lane = tables.routes[index[0]].spec.name  # "laneK"
    index[0] = next(i for i, r in enumerate(tables.routes) if r.spec.name.startswith(f"{lane}-to-"))
    index[1] = tables.route_index(f"lane{tables.routes[index[0]].spec.name.split('-to-')[1].split('-')[0]}")
    changed = dataclasses.replace(setup, route_index=index)
    assert rc_routes.first_zone_entries(tables, rc_routes.pair_routes(setup)) is None
    assert rc_routes.first_zone_entries(tables, rc_routes.pair_routes(changed)) is not None
    assert rc_routes.route_prior_problem(setup, setup, tables) is None
    assert rc_routes.route_prior_problem(changed, setup, tables) == "structure"


def test_route_proposals_are_accepted_on_some_intersection_scenes():
    accepted, elsewhere = 0, 0
    for seed in ROUTE_AMBIGUOUS_SEEDS:
        result = rc.scene_posterior(seed, resamples=12, verify=False, redraw_routes=True)
        assert result.family == "intersection"
        accepted += result.accepted["route"]
        elsewhere += result.chain_counts.sum() - result.own_route_counts.sum()
        assert result.route_moves.get("approach changed", 0) == 0
    assert accepted >= 1 and elsewhere >= 1
