"""Feature building: frame, masking, goals, raster, collate shapes, determinism, live window, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.features import (FeatureConfig, build_sample, collate, prepare_sample, window_from_scenario,
                              window_from_states)
from m2i_sim.features import raster as raster_lib
from m2i_sim.features import vectors as vec
from m2i_sim.features.builder import POLYLINE_INFLUENCER_FUTURE, POLYLINE_ROAD
from m2i_sim.features.frame import AgentFrame
from m2i_sim.features.goals import local_grid, resample_polyline
from m2i_sim.features.training import (conditional_samples, ground_truth_future, marginal_samples,
                                       relation_samples)
from m2i_sim.scenario.synthetic.generator import generate_episode
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, RelationLabel, RoadType

CPU = FeatureConfig.cpu()
CPU_COND = FeatureConfig.cpu(conditional=True)


@pytest.fixture(scope="module")
def scenes():
    return [generate_episode(seed) for seed in range(6)]


@pytest.fixture(scope="module")
def related(scenes):
    return next(s for s in scenes if s.relation is not None and not s.relation.is_none)


def test_frame_point_ahead_of_northbound_agent_is_on_plus_x():
    frame = AgentFrame.of(3.0, 4.0, np.pi / 2)
    local = frame.points_to_local(np.array([[3.0, 14.0], [2.0, 4.0]]))
    np.testing.assert_allclose(local, [[10.0, 0.0], [0.0, 1.0]], atol=1e-12)  # ahead -> +x, west (its left) -> +y
    np.testing.assert_allclose(frame.vectors_to_local(np.array([0.0, 5.0])), [5.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(frame.headings_to_local(np.array([np.pi / 2, np.pi])), [0.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(frame.points_to_scene(local), [[3.0, 14.0], [2.0, 4.0]], atol=1e-12)


def test_target_is_polyline_zero_at_origin(related):
    s = build_sample(related, related.relation.reactor, CPU, other=related.relation.influencer)
    assert s.polyline_agent[0] == related.relation.reactor and s.polyline_agent[1] == related.relation.influencer
    last = s.vectors[0, 9]  # the last history vector ends now
    np.testing.assert_allclose(last[vec.END_XY], [0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(last[vec.HEADING], [0.0, 1.0], atol=1e-5)  # sin, cos of heading 0
    assert last[vec.ROLE.start + vec.ROLE_TARGET] == 1 and last[vec.POLYLINE_TYPE.start + vec.PTYPE_AGENT] == 1
    assert s.vectors[1, 9, vec.ROLE.start + vec.ROLE_OTHER] == 1
    assert last[vec.TIME] == 0.0 and s.vectors[0, 0, vec.TIME] == pytest.approx(-0.9)
    assert s.vectors.shape[-1] == vec.NUM_CHANNELS == vec.POLYLINE_TYPE.stop
    road = s.polyline_agent == POLYLINE_ROAD
    assert road.any() and (s.vectors[road][..., vec.ROLE] == 0).all()


def _with_invalid_step(scene, agent, step, filler):
    t = scene.tracks
    valid, x = t.valid.copy(), t.x_m.copy()
    valid[agent, step] = False
    x[agent, step] = filler
    return dataclasses.replace(scene, tracks=dataclasses.replace(t, valid=valid, x_m=x))


def test_invalid_history_step_is_masked_not_zero(scenes):
    scene = scenes[0]
    agent = int(scene.interacting[0])
    a = build_sample(_with_invalid_step(scene, agent, 5, 123.0), agent, CPU)
    b = build_sample(_with_invalid_step(scene, agent, 5, -7.0), agent, CPU)
    full = build_sample(scene, agent, CPU)
    assert full.vector_mask[0, :10].all()
    assert not a.vector_mask[0, 4]  # vector 4 ends at the invalid step 5
    assert a.vector_mask[0, 5]  # vector 5 starts there: a point vector at step 6
    np.testing.assert_array_equal(a.vectors[0, 5, vec.START_XY], a.vectors[0, 5, vec.END_XY])
    np.testing.assert_array_equal(a.vectors, b.vectors)  # the filler value never leaks into features
    np.testing.assert_array_equal(a.raster, b.raster)
    assert (a.vectors[0, 4] == 0).all()  # masked slot carries nothing, and the mask says so


def test_goal_candidates_reach_far_on_a_dense_real_map(shared_scenes):
    """On the shared Scenario-proto file's arterial (5,200 lane points within 200 m) the nearest 1600 lane points
    stop 53-73 m ahead, short of where its cruising cars are 8 s later (81-87 m); thinned beyond 40 m, the
    candidates reach past that, with the near ones untouched, still nearest first and at most max_goals."""
    from m2i_sim.features.goals import DENSE_GOAL_RADIUS_M, goal_candidates

    scene = next(s for s in shared_scenes if s.scenario_id == "637f20cafde22ff8")
    t, ci = scene.tracks, scene.current_index
    legacy = dataclasses.replace(CPU, goal_min_reach_m=0.0)
    for track in (1645, 1670, 1678):
        a = int(np.flatnonzero(t.track_id == track)[0])
        frame = AgentFrame.of(float(t.x_m[a, ci]), float(t.y_m[a, ci]), float(t.heading_rad[a, ci]))
        old, new = goal_candidates(scene.road, frame, legacy), goal_candidates(scene.road, frame, CPU)
        logged_end = frame.points_to_local(np.array([[t.x_m[a, ci + 80], t.y_m[a, ci + 80]]]))[0]
        assert len(old) == CPU.max_goals and old[:, 0].max() < logged_end[0] - 5.0
        assert len(new) <= CPU.max_goals and new[:, 0].max() > logged_end[0] + 20.0
        assert np.hypot(*(new - logged_end).T).min() < 3.0  # a candidate near where the car drove to (was > 10 m)
        dist_new, dist_old = np.hypot(*new.T), np.hypot(*old.T)
        assert (np.diff(dist_new) >= -1e-4).all()  # nearest first (float32 candidates, as the spacing test reads them)
        np.testing.assert_array_equal(new[dist_new <= DENSE_GOAL_RADIUS_M], old[dist_old <= DENSE_GOAL_RADIUS_M])


def test_goal_candidates_spacing_and_radius(scenes):
    rng = np.random.default_rng(0)
    for _ in range(20):
        line = np.cumsum(rng.normal(size=(int(rng.integers(2, 8)), 2)) * 7.0, axis=0)
        pts = resample_polyline(line, 1.0)
        assert np.hypot(*np.diff(pts, axis=0).T).max() <= 1.0 + 1e-9
        np.testing.assert_allclose(pts[[0, -1]], line[[0, -1]])
    for scene in scenes:
        s = build_sample(scene, int(scene.interacting[0]), CPU)
        dist = np.hypot(*s.goals_m.T)
        assert len(s.goals_m) <= CPU.max_goals and (dist <= CPU.goal_radius_m + 1e-4).all()
        assert (s.goals_m[:, 0] >= -CPU.goal_behind_m - 1e-4).all()
        assert (np.diff(dist) >= -1e-4).all()  # nearest first
        gaps = np.hypot(*(s.goals_m[:, None] - s.goals_m[None]).transpose(2, 0, 1))
        np.fill_diagonal(gaps, np.inf)
        assert np.median(gaps.min(1)) <= 1.0


def test_goal_target_is_nearest_candidate_to_endpoint(scenes):
    for scene in scenes:
        s = build_sample(scene, int(scene.interacting[1]), CPU)
        end = s.future_m[np.flatnonzero(s.future_valid)[-1]]
        d = np.hypot(*(s.goals_m - end).T)
        assert s.goal_target == int(np.argmin(d))
        # the future really is the agent's track, in its frame
        t = scene.tracks
        now = scene.current_index
        np.testing.assert_allclose(s.frame.points_to_scene(s.future_m[-1]),
                                   [t.x_m[s.agent, now + 80], t.y_m[s.agent, now + 80]], atol=1e-3)


def test_raster_lanes_and_influencer_channels(related):
    reactor, influencer = related.relation.reactor, related.relation.influencer
    marginal = build_sample(related, reactor, CPU_COND, other=influencer)
    (cond,) = conditional_samples(related, CPU_COND)
    names = raster_lib.raster_channel_names(CPU_COND)
    infl = [i for i, n in enumerate(names) if n.startswith("influencer")]
    assert len(infl) == CPU_COND.raster_influencer_groups
    assert marginal.raster[infl].sum() == 0 and not marginal.has_influencer
    assert cond.raster[infl].sum() > 0 and cond.has_influencer
    np.testing.assert_array_equal(cond.raster[: infl[0]], marginal.raster[: infl[0]])
    # lane channel is lit where lane-centre points fall inside the image
    lanes = np.concatenate(related.road.polylines_of_type(RoadType.LANE_CENTER))
    px = np.round(raster_lib.to_pixels(cond.frame.points_to_local(lanes), CPU)).astype(int)
    inside = ((px >= 0) & (px < CPU.raster_size_px)).all(1)
    assert inside.any()
    lane = cond.raster[0]
    padded = np.pad(lane, 1)
    near = np.max([padded[1 + dr:1 + dr + lane.shape[0], 1 + dc:1 + dc + lane.shape[1]]  # lit within 1 px
                   for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=0)
    assert near[px[inside, 1], px[inside, 0]].all()
    assert lane.mean() < 0.5  # lines, not a flood fill
    assert cond.raster[raster_lib.history_channel(1, raster_lib.GROUP_TARGET)].sum() > 0
    centre = CPU.raster_size_px // 2  # overlapping boxes of one group stay filled (no even-odd holes)
    for group in range(CPU.raster_history_groups):
        assert cond.raster[raster_lib.history_channel(group, raster_lib.GROUP_TARGET)].sum() > 0
    assert cond.raster[raster_lib.history_channel(1, raster_lib.GROUP_TARGET), centre - 1:centre + 1,
                       centre - 1:centre + 1].all()
    # the influencer-future polyline is there, in the agent frame, labelled as such
    line = np.flatnonzero(cond.polyline_agent == POLYLINE_INFLUENCER_FUTURE)
    assert len(line) == 1
    v = cond.vectors[line[0]]
    assert (v[cond.vector_mask[line[0]], vec.POLYLINE_TYPE.start + vec.PTYPE_INFLUENCER_FUTURE] == 1).all()
    np.testing.assert_allclose(v[cond.vector_mask[line[0]]][-1, vec.END_XY], cond.influencer_future_m[-1], atol=1e-4)


@pytest.mark.parametrize("preset, channels", [("cpu", (15, 23)), ("paper", (60, 140))])
def test_collate_shapes(related, preset, channels):
    for conditional, R in zip((False, True), channels):
        config = FeatureConfig.preset(preset, conditional=conditional)
        samples = marginal_samples(related, config) + (conditional_samples(related, config) if conditional else [])
        batch = collate(samples, config)
        B, P, V, G, S = len(samples), config.max_polylines, config.max_vectors, config.max_goals, config.raster_size_px
        assert config.raster_channels == R
        expect = {"vectors": ((B, P, V, vec.NUM_CHANNELS), np.float32), "vector_mask": ((B, P, V), bool),
                  "polyline_mask": ((B, P), bool), "raster": ((B, R, S, S), np.float32),
                  "goals_m": ((B, G, 2), np.float32), "goal_mask": ((B, G), bool), "speed_mps": ((B,), np.float32),
                  "future_m": ((B, NUM_FUTURE_STEPS, 2), np.float32), "future_valid": ((B, NUM_FUTURE_STEPS), bool),
                  "goal_target": ((B,), np.int64), "relation_label": ((B,), np.int64),
                  "influencer_future_m": ((B, NUM_FUTURE_STEPS, 2), np.float32), "has_influencer": ((B,), bool)}
        for name, (shape, dtype) in expect.items():
            value = getattr(batch, name)
            assert value.shape == shape and value.dtype == dtype, name
        assert batch.polyline_mask[:, 0].all() and not batch.vector_mask[~batch.polyline_mask].any()
        assert (batch.goal_target < batch.goal_mask.sum(1)).all()
    if preset == "paper":
        assert (S, config.raster_resolution_m) == (224, 1.0)


def test_dataset_helpers_and_labels(scenes):
    for scene in scenes:
        first, second = (int(i) for i in scene.interacting)
        (rel,) = relation_samples(scene, CPU)
        assert (rel.agent, rel.other, rel.relation_label) == (first, second, int(scene.relation_label))
        m = marginal_samples(scene, CPU)
        assert [s.agent for s in m] == [first, second] and not any(s.has_influencer for s in m)
        cond = conditional_samples(scene, CPU_COND)
        if scene.relation.is_none:
            assert cond == [] and m[1].relation_label == RelationLabel.NONE
        else:
            assert cond[0].agent == scene.relation.reactor and cond[0].relation_label == RelationLabel.SECOND_INFLUENCES
    with pytest.raises(SpecError, match="conditional"):
        conditional_samples(scenes[0], CPU)


def test_deterministic(related):
    a = collate(marginal_samples(related, CPU_COND) + conditional_samples(related, CPU_COND), CPU_COND)
    b = collate(marginal_samples(related, CPU_COND) + conditional_samples(related, CPU_COND), CPU_COND)
    for field in dataclasses.fields(a):
        np.testing.assert_array_equal(getattr(a, field.name), getattr(b, field.name), err_msg=field.name)


def test_live_window_gives_identical_features(scenes):
    for scene in scenes[:3]:
        window = window_from_scenario(scene)
        assert window.tracks.num_steps == 11 and window.current_index == 10
        for agent in scene.interacting:
            a = build_sample(scene, int(agent), CPU_COND)
            b = build_sample(window, int(agent), CPU_COND)
            for name in ("vectors", "vector_mask", "polyline_agent", "raster", "goals_m"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
            assert a.speed_mps == b.speed_mps
            assert not b.future_valid.any() and b.goal_target == -1
    # a short buffer is padded with invalid steps; what invalid steps hold is replaced by 0
    t = scenes[0].tracks
    valid = t.valid.copy()
    valid[0, 6] = False
    x = t.x_m.copy()
    x[0, 6] = 1e6
    short = dataclasses.replace(t, x_m=x, valid=valid).upto(10).since(6)  # (A, 5): steps 6 .. 10
    w = window_from_states(short, scenes[0].road)
    assert w.tracks.valid[0].tolist() == [False] * 7 + [True] * 4
    assert w.tracks.x_m[0, 6] == 0.0 and w.tracks.x_m[0, 7] == np.float32(t.x_m[0, 7])
    s = build_sample(w, 0, CPU)
    assert s.vector_mask[0].tolist()[:10] == [False] * 6 + [True] * 4  # vector 6 is a point at step 7


def _assert_same_sample(a, b) -> None:
    for name in ("vectors", "vector_mask", "polyline_agent", "raster", "goals_m", "future_m", "future_valid",
                 "influencer_future_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("speed_mps", "goal_target", "relation_label", "has_influencer", "agent", "other"):
        assert getattr(a, name) == getattr(b, name), name


def test_one_prepared_base_serves_the_relation_and_the_conditional_sample(related):
    """The closed loop prepares a target's geometry once for both models: finishing it, conditioned or
    not and in any order, gives what separate builds give, and leaves the base as it was."""
    reactor, influencer = related.relation.reactor, related.relation.influencer
    future, valid = ground_truth_future(related, influencer)
    base = prepare_sample(related, reactor, CPU, other=influencer)
    scene_raster = base.scene_raster.copy()
    conditioned = base.sample(CPU_COND, influencer_future_xy_m=future, influencer_future_valid=valid)
    plain = base.sample(CPU)
    _assert_same_sample(conditioned, build_sample(related, reactor, CPU_COND, influencer_future_xy_m=future,
                                                  influencer_future_valid=valid, other=influencer))
    _assert_same_sample(plain, build_sample(related, reactor, CPU, other=influencer))
    np.testing.assert_array_equal(base.scene_raster, scene_raster)
    assert conditioned.polyline_agent[2] == POLYLINE_INFLUENCER_FUTURE  # the future is in, after the pair
    assert conditioned.raster[len(plain.raster):].any() and plain.raster is not base.scene_raster
    assert base.fits(CPU_COND) and not base.fits(dataclasses.replace(CPU, max_polylines=32))
    with pytest.raises(SpecError, match="config: .*differs"):
        base.sample(dataclasses.replace(CPU, max_polylines=32))
    with pytest.raises(ScenarioError, match="influencer_future_xy_m: .*conditional"):
        base.sample(CPU, influencer_future_xy_m=future)


def test_bad_inputs_name_the_argument(related):
    reactor = related.relation.reactor
    A = related.tracks.num_agents
    with pytest.raises(ScenarioError, match="agent: .*out of range"):
        build_sample(related, A, CPU)
    with pytest.raises(ScenarioError, match="agent"):
        build_sample(related, -1, CPU)
    with pytest.raises(ScenarioError, match="other"):
        build_sample(related, reactor, CPU, other=reactor)
    future, _ = ground_truth_future(related, related.relation.influencer)
    with pytest.raises(ScenarioError, match="influencer_future_xy_m: expected .*shape"):
        build_sample(related, reactor, CPU_COND, influencer_future_xy_m=future[:40])
    bad = future.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ScenarioError, match="influencer_future_xy_m: non-finite"):
        build_sample(related, reactor, CPU_COND, influencer_future_xy_m=bad)
    with pytest.raises(ScenarioError, match="influencer_future_xy_m: .*conditional"):
        build_sample(related, reactor, CPU, influencer_future_xy_m=future)
    with pytest.raises(ScenarioError, match="tracks: expected Tracks"):
        window_from_states(related.tracks.x_m, related.road)
    with pytest.raises(SpecError, match="max_vectors"):
        FeatureConfig(max_vectors=5)
    with pytest.raises(SpecError, match="goal_spacing_m"):
        FeatureConfig(goal_spacing_m=2.0)


def test_local_grid():
    grid = local_grid(np.array([[0.0, 0.0], [10.0, 5.0]]), spacing_m=0.5, half_size_m=1.0)
    assert grid.shape == (2 * 25, 2)
    np.testing.assert_allclose(grid[12], [0.0, 0.0])
    np.testing.assert_allclose(grid[25 + 12], [10.0, 5.0])
    np.testing.assert_allclose(grid[:25].min(0), [-1.0, -1.0])
    np.testing.assert_allclose(grid[:25].max(0), [1.0, 1.0])


@pytest.mark.parametrize("config", [CPU, CPU_COND, FeatureConfig.paper(), FeatureConfig.paper(conditional=True)])
def test_raster_channel_count_matches_names(config):
    assert config.raster_channels == len(raster_lib.raster_channel_names(config))


def test_crowded_scene_keeps_pair_influencer_and_road(scenes):
    scene = max((s for s in scenes if not s.relation.is_none), key=lambda s: s.tracks.num_agents)
    config = dataclasses.replace(CPU_COND, max_polylines=6)
    (s,) = conditional_samples(scene, config)
    assert s.vectors.shape[0] == 6
    assert s.polyline_agent[:3].tolist() == [scene.relation.reactor, scene.relation.influencer,
                                             POLYLINE_INFLUENCER_FUTURE]
    assert (s.polyline_agent == POLYLINE_ROAD).sum() >= 2  # context agents get at most half of the rest
    # the live window also carries the conditioning unchanged
    future, valid = ground_truth_future(scene, scene.relation.influencer)
    live = build_sample(window_from_scenario(scene), scene.relation.reactor, config, influencer_future_xy_m=future,
                        influencer_future_valid=valid, other=scene.relation.influencer)
    np.testing.assert_array_equal(live.vectors, s.vectors)
    np.testing.assert_array_equal(live.raster, s.raster)
    np.testing.assert_array_equal(live.influencer_future_m, s.influencer_future_m)


def test_an_other_agent_without_history_keeps_its_slot(related):
    """The relation heads read polyline 1 as the other agent and 2 as its plan: an other agent with no valid
    history step up to now (a WOMD agent that is about to appear) gets a fully masked polyline 1, not a
    shifted order."""
    reactor, influencer = related.relation.reactor, related.relation.influencer
    t = related.tracks
    valid = t.valid.copy()
    valid[influencer, : related.current_index + 1] = False
    appeared = dataclasses.replace(related, tracks=dataclasses.replace(t, valid=valid))
    future = np.zeros((NUM_FUTURE_STEPS, 2)) + [t.x_m[influencer, -1], t.y_m[influencer, -1]]
    s = build_sample(appeared, reactor, CPU_COND, other=influencer, influencer_future_xy_m=future)
    assert s.polyline_agent[:3].tolist() == [reactor, influencer, POLYLINE_INFLUENCER_FUTURE]
    assert not s.vector_mask[1].any() and not s.vectors[1].any() and s.vector_mask[2].any()
    full = build_sample(related, reactor, CPU_COND, other=influencer, influencer_future_xy_m=future)
    assert full.vector_mask[1].any()
    np.testing.assert_array_equal(s.vectors[2], full.vectors[2])  # the same plan polyline in the same slot
