"""The synthetic generator: determinism, physical cleanliness, label mix, counterfactual re-simulation."""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest

from m2i_sim.errors import SpecError
from m2i_sim.scenario.geometry import Boxes, boxes_overlap
from m2i_sim.scenario.synthetic.generator import (ACCEL_LIMIT_MPS2, DEFAULT_FAMILIES, WARMUP_STEPS, SyntheticEpisodes,
                                                  episode_rng, generate_episode, generate_scene,
                                                  physics_problem, simulate, tracks_from_simulation)
from m2i_sim.scenario.synthetic.layouts import Family
from m2i_sim.scenario.synthetic.routes import route_tables
from m2i_sim.scenario.types import CURRENT_INDEX, NUM_STEPS, RelationLabel


@pytest.fixture(scope="module")
def scenes():
    """A few hundred scenes of the default mix (shared by the checks below)."""
    return [generate_episode(seed) for seed in range(1000, 1240)]


def test_same_seed_same_scene():
    a, b = generate_episode(77), generate_episode(77)
    for key, value in a.as_dict().items():
        np.testing.assert_array_equal(np.asarray(value), np.asarray(b.as_dict()[key]), err_msg=key)
    c = generate_episode(78)
    assert not np.array_equal(a.tracks.x_m, c.tracks.x_m) or a.family != c.family


def test_scene_shape_and_pair(scenes):
    for scene in scenes:
        assert scene.tracks.num_steps == NUM_STEPS == 91
        assert scene.current_index == CURRENT_INDEX == 10
        assert 2 <= scene.tracks.num_agents <= 12
        assert scene.relation is not None
        assert scene.tracks.valid.all()


def test_no_overlaps_no_teleports_bounded_acceleration(scenes):
    for scene in scenes:
        t = scene.tracks
        # An independent brute-force overlap check over every pair and step.
        ii, jj = np.triu_indices(t.num_agents, 1)
        overlap = boxes_overlap(Boxes(t.xy_m[ii], t.heading_rad[ii], t.length_m[ii, None], t.width_m[ii, None]),
                                Boxes(t.xy_m[jj], t.heading_rad[jj], t.length_m[jj, None], t.width_m[jj, None]))
        assert not overlap.any(), scene.scenario_id
        vel = np.stack([t.vx_mps, t.vy_mps], -1)
        accel = np.linalg.norm(np.diff(vel, axis=1), axis=-1) / scene.dt_s
        assert accel.max() <= ACCEL_LIMIT_MPS2 + 1e-3, scene.scenario_id
        step = np.linalg.norm(np.diff(t.xy_m, axis=1), axis=-1)
        assert step.max() <= 4.0, scene.scenario_id  # 40 m/s at 10 Hz
        # Positions agree with the velocities (no silent jumps).
        np.testing.assert_allclose(np.diff(t.xy_m, axis=1) / scene.dt_s, 0.5 * (vel[:, 1:] + vel[:, :-1]), atol=0.6)


def test_label_mix_within_bounds(scenes):
    counts = collections.Counter(scene.relation_label for scene in scenes)
    for label in RelationLabel:
        share = counts[label] / len(scenes)
        assert 0.15 <= share <= 0.70, (label, share)


def test_every_default_family_appears(scenes):
    assert {scene.family for scene in scenes} == {f.value for f in DEFAULT_FAMILIES}


def test_the_arterial_family_is_opt_in():
    """A new family stays out of the default mix, so that an episode seed keeps its scene."""
    assert [f.value for f in DEFAULT_FAMILIES] == ["intersection", "roundabout", "merge", "cut_in"]
    assert SyntheticEpisodes().config()["families"] == ["intersection", "roundabout", "merge", "cut_in"]
    assert SyntheticEpisodes((Family.ARTERIAL,))(3).family == "arterial"


def test_arterial_layout_geometry():
    """Two 3.5 m lanes each way and a side street 15 degrees off square; the turns conflict with the traffic
    they cross or join, and the side street is the minor road where it merges."""
    from m2i_sim.scenario.synthetic.layouts import layout_for
    from m2i_sim.scenario.synthetic.routes import ZoneKind

    layout = layout_for(Family.ARTERIAL)
    assert layout.network.get_lane(("ea", "e1", 0)).width_at(0.0) == pytest.approx(3.5)
    side = layout.network.get_lane(("sa", "sb", 0))
    heading = np.degrees(side.heading_at(0.0))
    assert heading == pytest.approx(105.0, abs=1e-6)  # driving in towards the arterial, 15 degrees off north
    tables = route_tables(Family.ARTERIAL)
    idx = tables.route_index
    assert tables.zone_kind[idx("west-inner-left"), idx("east-outer"), 0] == ZoneKind.CROSSING
    assert tables.zone_kind[idx("side-left"), idx("east-inner"), 0] == ZoneKind.CROSSING
    assert tables.zone_kind[idx("side-right"), idx("east-outer"), 0] == ZoneKind.MERGE
    assert tables.zone_a_minor[idx("side-right"), idx("east-outer"), 0]
    assert not tables.zone_a_minor[idx("east-outer"), idx("side-right"), 0]
    assert tables.zone_kind[idx("east-inner-to-outer"), idx("east-outer"), 0] == ZoneKind.MERGE
    assert not tables.zone_kind[idx("east-inner"), idx("west-inner")].any()  # opposite directions never meet
    assert tables.priority[idx("east-outer")] > tables.priority[idx("side-left")]


def test_arterial_scenes_cruise_and_interact():
    """Arterial scenes: urban speeds, car following and junction conflicts, all three relation labels."""
    scenes = [generate_scene(Family.ARTERIAL, episode_rng(seed), seed)[0] for seed in range(60)]
    labels = collections.Counter(scene.relation_label for scene in scenes)
    assert set(labels) == set(RelationLabel), labels
    speed_now = np.array([np.hypot(s.tracks.vx_mps[a, CURRENT_INDEX], s.tracks.vy_mps[a, CURRENT_INDEX])
                          for s in scenes for a in s.interacting])
    assert 6.0 < float(np.median(speed_now)) < 16.0
    headings = np.array([s.tracks.heading_rad[a, -1] - s.tracks.heading_rad[a, 0]
                         for s in scenes for a in s.interacting])
    turned = np.abs(np.angle(np.exp(1j * headings))) > np.deg2rad(45.0)
    assert 0.05 < turned.mean() < 0.8  # some of the pair turn at the junction, most drive on


def test_influencer_reaches_conflict_first(scenes):
    """The labeller's influencer is the one that arrives first at the closest point."""
    for scene in scenes:
        if scene.relation.is_none:
            continue
        xy = scene.tracks.xy_m[:, scene.current_index + 1:]
        inf, rea = scene.relation.influencer, scene.relation.reactor
        d = np.linalg.norm(xy[inf][:, None] - xy[rea][None], axis=-1)
        t_inf, t_rea = np.unravel_index(d.argmin(), d.shape)
        assert t_inf < t_rea


def _interactive_scenes(family: Family, count: int):
    """(scene, setup) pairs of a family whose relation is not NONE."""
    found = []
    for seed in range(400):
        scene, setup = generate_scene(family, episode_rng(seed), seed)
        if not scene.relation.is_none:
            found.append((scene, setup))
        if len(found) == count:
            return found
    raise AssertionError("too few interactive scenes")


@pytest.mark.parametrize("family", list(Family))
def test_forcing_the_recorded_plan_reproduces_the_scene(family):
    """Replaying the influencer's own motion (arc lengths and speeds) as a plan reproduces the scene exactly.

    Exact equality is right here: both runs are the same numpy code on the same inputs in one process.
    """
    tables = route_tables(family)
    for scene, setup in _interactive_scenes(family, 2):
        base = simulate(setup, tables)
        inf = scene.relation.influencer
        again = simulate(setup, tables, forced_s_m={inf: base.s_m[:, inf].copy()},
                         forced_v_mps={inf: base.v_mps[:, inf].copy()})
        np.testing.assert_array_equal(again.s_m, base.s_m)
        np.testing.assert_array_equal(again.v_mps, base.v_mps)


def test_forced_arc_lengths_alone_give_the_others_estimated_speeds():
    """Without its speeds a forced agent's speed is the central difference of its arc lengths (up to
    0.13 m/s off the integrated speed in the scenes measured): the others react to that, so the replay
    is close, not exact (it moved a reactor by up to 0.64 m in 52 intersection scenes, seeds 0-119)."""
    tables = route_tables(Family.INTERSECTION)
    moved = []
    for scene, setup in _interactive_scenes(Family.INTERSECTION, 6):
        base = simulate(setup, tables)
        inf, reactor = scene.relation.influencer, scene.relation.reactor
        again = simulate(setup, tables, forced_s_m={inf: base.s_m[:, inf].copy()})
        np.testing.assert_array_equal(again.s_m[:, inf], base.s_m[:, inf])
        np.testing.assert_allclose(again.v_mps[:, inf], np.gradient(base.s_m[:, inf], scene.dt_s), rtol=0, atol=1e-12)
        moved.append(np.abs(again.s_m[:, reactor] - base.s_m[:, reactor]).max())
    assert max(moved) < 1.0
    assert max(moved) > 0.0  # the estimated speeds do move a reactor: the exact replay needs the real ones


def test_speeds_for_an_agent_that_is_not_forced_are_a_spec_error():
    _, setup = _interactive_scenes(Family.MERGE, 1)[0]
    with pytest.raises(SpecError, match="forced_v_mps"):
        simulate(setup, route_tables(Family.MERGE), forced_v_mps={0: np.zeros(WARMUP_STEPS + NUM_STEPS)})


def test_counterfactual_reactor_reacts_to_a_stopped_influencer():
    """Stop the influencer before the conflict zone: the reactor no longer waits for it, and nobody collides."""
    tables = route_tables(Family.INTERSECTION)
    now = WARMUP_STEPS + CURRENT_INDEX
    changed = 0
    for scene, setup in _interactive_scenes(Family.INTERSECTION, 12):
        inf, reactor = scene.relation.influencer, scene.relation.reactor
        base = simulate(setup, tables)
        r_inf, r_rea = setup.route_index[inf], setup.route_index[reactor]
        zone_in = tables.zone_a_m[r_inf, r_rea, 0, 0]
        if not tables.zone_kind[r_inf, r_rea, 0] or base.s_m[now, inf] > zone_in - 15.0:
            continue  # it must still be able to stop well before the zone
        plan = base.s_m[:, inf].copy()
        plan[now:] = plan[now]
        other = simulate(setup, tables, forced_s_m={inf: plan})
        problem = physics_problem(tracks_from_simulation(setup, tables, other))
        assert problem is None or "acceleration" in problem, problem
        if not np.allclose(other.s_m[:, reactor], base.s_m[:, reactor], atol=0.5):
            changed += 1
            assert other.s_m[-1, reactor] >= base.s_m[-1, reactor] - 1.0
    assert changed >= 2


def test_unknown_family_is_a_spec_error():
    with pytest.raises(SpecError, match="family"):
        Family.parse("racetrack")


def test_episode_maker_is_deterministic_and_restricted():
    maker = SyntheticEpisodes((Family.MERGE,))
    assert maker(5).family == "merge"
    np.testing.assert_array_equal(maker(5).tracks.x_m, maker(5).tracks.x_m)


@pytest.mark.parametrize("family", list(Family))
def test_goal_thinning_never_fires_on_a_synthetic_layout(family):
    """Dense goal candidates: on every synthetic layout, anywhere along any route and facing along it, the
    nearest `max_goals` lane points reach at least `goal_min_reach_m` (or all fit), so the thinning meant
    for dense real maps leaves the synthetic features, and the models trained on them, as they were."""
    from m2i_sim.features.config import FeatureConfig
    from m2i_sim.features.frame import AgentFrame
    from m2i_sim.features.goals import goal_candidates
    from m2i_sim.scenario.synthetic.layouts import layout_for

    config = FeatureConfig()
    legacy = dataclasses.replace(config, goal_min_reach_m=0.0)
    road = layout_for(family).road_map
    for route in route_tables(family).routes:
        for k in range(0, len(route.xy_m), 7):
            frame = AgentFrame.of(float(route.xy_m[k, 0]), float(route.xy_m[k, 1]), float(route.heading_rad[k]))
            np.testing.assert_array_equal(goal_candidates(road, frame, config), goal_candidates(road, frame, legacy))
