"""The optimised inference path gives the outputs of the straightforward one (float rounding at most).

The closed loop calls `M2IPredictor.conditionals` / `marginals` with one query per replan, so that path
was made faster (see benchmarks/bench_inference.py). Each faster piece is checked here against a plain
statement of the same computation, kept in this file (features, raster) or in the library (the model's
unfolded goal scorer `DenseTNTHead.goal_log_probs`, which training uses, and `select_goals_nms_reference`):

- features: all agents' history polylines in one set of array ops; the raster's road in one pixel
  conversion, its boxes and discs without per-group re-conversion; per-map arrays cached per map object;
- model: the raster CNN's batch norms folded into its convs, trailing padding trimmed, real vectors only in the subgraph, the goal scorer's linear maps
  folded into per-sample matrices, NMS in numpy on CPU;
- end to end: batch of three queries == each alone, and the shipped checkpoints' predictions equal the
  reference pipeline's (trajectories within 2e-5 m, identical log-prob ordering).
"""

from __future__ import annotations

import dataclasses
import gc

import cv2
import numpy as np
import pytest
import torch

from m2i_sim.features import FeatureBatch, build_sample, collate, map_cache, window_from_scenario
from m2i_sim.features import raster as raster_lib
from m2i_sim.features.config import NUM_HISTORY_STEPS, NUM_HISTORY_VECTORS
from m2i_sim.features.frame import AgentFrame
from m2i_sim.features.goals import goal_candidates, lane_points
from m2i_sim.features.training import ground_truth_future
from m2i_sim.features.vectors import (AGENT_TYPE, END_XY, HEADING, LENGTH, NUM_CHANNELS, POLYLINE_TYPE, PTYPE_AGENT,
                                      ROLE, START_XY, TIME, VELOCITY, WIDTH, agent_polylines, road_pieces)
from m2i_sim.models import ModelConfig, TrajectoryPredictor, nms_radius_m, select_goals_nms, to_tensors
from m2i_sim.models.dense_tnt import select_goals_nms_reference
from m2i_sim.models.predictors import trim_padding
from m2i_sim.predict import M2IPredictor
from m2i_sim.predict.m2i import ConditionalQuery, MarginalQuery
from m2i_sim.scenario.synthetic.generator import generate_episode
from m2i_sim.scenario.types import RoadMap, RoadType

# Float32 rounding only. The worst trajectory difference over this file's cases, measured: 7.6e-6 m for the
# shipped models against the reference pipeline and for batch against alone (one float32 ulp at 64-128 m,
# the size of the agent-frame outputs the models predict), 3.8e-6 m on the random batches. 2e-5 m (the
# README's figure) is about one ulp at 128-256 m: room for other CPUs' kernels, not for a real change.
TRAJECTORY_ATOL_M = 2e-5
LOG_PROB_ATOL = 2e-5  # measured worst: 2.4e-6 (shipped models against the reference pipeline)


@pytest.fixture(scope="module")
def predictor():
    return M2IPredictor.from_checkpoints()


@pytest.fixture(scope="module")
def scenes():
    return [generate_episode(seed) for seed in (0, 8, 4)]  # intersection, intersection (NONE), merge: quick to make


def pair_of(scene):
    """(influencer, reactor): the true relation when interactive, else the interacting order."""
    rel = scene.relation
    a, b = scene.interacting.tolist()
    return (rel.influencer, rel.reactor) if rel is not None and not rel.is_none else (a, b)


def live_queries(scenes):
    """One conditional and one marginal query per scene, on the live window (as the closed loop builds it)."""
    out = []
    for scene in scenes:
        influencer, reactor = pair_of(scene)
        future, valid = ground_truth_future(scene, influencer)
        window = window_from_scenario(scene)
        out.append((ConditionalQuery(window, reactor, influencer, future, valid),
                    MarginalQuery(window, reactor, influencer)))
    return out


def assert_same_predictions(fast, reference):
    """Trajectories within TRAJECTORY_ATOL_M, log-probs within LOG_PROB_ATOL, the same ordering of the samples."""
    assert fast.agent == reference.agent
    np.testing.assert_allclose(fast.trajectories, reference.trajectories, rtol=0, atol=TRAJECTORY_ATOL_M)
    np.testing.assert_allclose(fast.log_probs, reference.log_probs, rtol=0, atol=LOG_PROB_ATOL)
    assert np.array_equal(np.argsort(-fast.log_probs, kind="stable"), np.argsort(-reference.log_probs, kind="stable"))


# ---------------------------------------------------------------------------------------------- features
def reference_agent_polyline(tracks, agent, history, frame, role, config, dt_s):
    """The per-agent history polyline as first written (one agent at a time)."""
    exists = history >= 0
    steps = np.where(exists, history, 0)
    valid = exists & tracks.valid[agent, steps]
    if not valid[1:].any():
        return None
    xy = frame.points_to_local(np.stack([tracks.x_m[agent, steps], tracks.y_m[agent, steps]], -1))
    vel = frame.vectors_to_local(np.stack([tracks.vx_mps[agent, steps], tracks.vy_mps[agent, steps]], -1))
    heading = frame.headings_to_local(tracks.heading_rad[agent, steps])
    end = slice(1, NUM_HISTORY_STEPS)
    vectors = np.zeros((config.max_vectors, NUM_CHANNELS), np.float32)
    mask = np.zeros(config.max_vectors, bool)
    n = NUM_HISTORY_VECTORS
    mask[:n] = valid[1:]
    v = vectors[:n]
    v[:, START_XY] = np.where(valid[:-1, None], xy[:-1], xy[1:])
    v[:, END_XY] = xy[end]
    v[:, HEADING] = np.stack([np.sin(heading[end]), np.cos(heading[end])], -1)
    v[:, VELOCITY] = vel[end]
    v[:, LENGTH] = tracks.length_m[agent]
    v[:, WIDTH] = tracks.width_m[agent]
    v[:, AGENT_TYPE.start + int(tracks.agent_type[agent])] = 1.0
    v[:, TIME] = (np.arange(1, NUM_HISTORY_STEPS) - (NUM_HISTORY_STEPS - 1)) * dt_s
    v[:, ROLE.start + role] = 1.0
    v[:, POLYLINE_TYPE.start + PTYPE_AGENT] = 1.0
    vectors[:n][~mask[:n]] = 0.0
    last = int(np.flatnonzero(valid)[-1])
    return vectors, mask, float(np.hypot(*xy[last]))


def test_all_agents_at_once_equal_one_agent_at_a_time(scenes, predictor):
    config = predictor.conditional_features
    for scene in scenes:
        tracks, now = scene.tracks, scene.current_index
        for start in (now - NUM_HISTORY_STEPS + 1, -3):  # a full history, and one that starts before the scene
            history = np.arange(start, start + NUM_HISTORY_STEPS)
            history = np.where(history >= 0, history, -1)
            agent = pair_of(scene)[1]
            frame = AgentFrame.of(tracks.x_m[agent, now], tracks.y_m[agent, now], tracks.heading_rad[agent, now])
            agents = np.arange(tracks.num_agents)
            roles = agents % 4
            vectors, mask, distance, has_line = agent_polylines(tracks, agents, history, frame, roles, config, 0.1)
            for a in agents:
                expected = reference_agent_polyline(tracks, a, history, frame, int(roles[a]), config, 0.1)
                assert has_line[a] == (expected is not None)
                if expected is not None:
                    assert np.array_equal(vectors[a], expected[0]) and np.array_equal(mask[a], expected[1])
                    assert distance[a] == expected[2]
                else:
                    assert not vectors[a].any() and not mask[a].any()


def reference_rasterize(config, road_points, road_types, agents, future, future_valid, width_m):
    """The raster as first written: pixel conversion per road polyline, per box group, per disc group."""
    xy, heading, valid, sizes, groups = agents.xy_m, agents.heading_rad, agents.valid, agents.size_m, agents.groups
    planes = raster_lib.empty_planes(config)
    group_of = {int(t): g for g, (_, types) in enumerate(raster_lib.ROAD_GROUPS) for t in types}
    lines = {}
    one, shift = 1 << 3, 3
    for points, road_type in zip(road_points, road_types):
        g = group_of[int(road_type)]
        pix = np.round(np.clip(raster_lib.to_pixels(points, config), -1e4, 1e4) * one).astype(np.int32)
        if len(points) == 1 or road_type == RoadType.STOP_SIGN:
            for p in pix:
                cv2.circle(planes[g], (int(p[0]), int(p[1])), 2 * one, 1, -1, cv2.LINE_8, shift)
        elif int(road_type) in {int(RoadType.CROSSWALK), int(RoadType.SPEED_BUMP), int(RoadType.DRIVEWAY)} \
                and len(points) >= 3:
            cv2.fillPoly(planes[g], [pix], 1, cv2.LINE_8, shift)
        else:
            lines.setdefault(g, []).append(pix)
    for g, pts in lines.items():
        cv2.polylines(planes[g], pts, False, 1, 1, cv2.LINE_8, shift)
    corners = raster_lib.box_corners(xy[..., 0], xy[..., 1], heading, sizes[:, None, 0], sizes[:, None, 1])
    pixels = np.round(np.clip(raster_lib.to_pixels(corners, config), -1e4, 1e4) * one).astype(np.int32)
    for g, slots in enumerate(raster_lib.history_step_groups(config)):
        for who in np.unique(groups):
            mine = groups == who
            for box in pixels[mine][:, slots][valid[mine][:, slots]]:
                cv2.fillConvexPoly(planes[raster_lib.history_channel(g, int(who))], box, 1, cv2.LINE_8, shift)
    for g, steps in enumerate(raster_lib.influencer_step_groups(config)):
        steps = steps[future_valid[steps]]
        raster_lib.draw_discs(planes[raster_lib.influencer_channel(config, g)], future[steps], width_m / 2.0, config)
    return planes


def test_raster_equals_the_per_group_reference(scenes, predictor):
    config = predictor.conditional_features
    rng = np.random.default_rng(0)
    for scene in scenes:
        influencer, reactor = pair_of(scene)
        tracks, now = scene.tracks, scene.current_index
        frame = AgentFrame.of(tracks.x_m[reactor, now], tracks.y_m[reactor, now], tracks.heading_rad[reactor, now])
        road = scene.road
        road_points = [frame.points_to_local(road.polyline(i)) for i in range(road.num_polylines)]
        road_points += [rng.normal(scale=5.0, size=(1, 2)), rng.normal(scale=5.0, size=(4, 2))]  # a point, an area
        road_types = [int(t) for t in road.polyline_type] + [int(RoadType.STOP_SIGN), int(RoadType.CROSSWALK)]
        steps = np.arange(now - NUM_HISTORY_STEPS + 1, now + 1)
        xy = frame.points_to_local(np.stack([tracks.x_m[:, steps], tracks.y_m[:, steps]], -1))
        heading = frame.headings_to_local(tracks.heading_rad[:, steps])
        valid = tracks.valid[:, steps] & (rng.uniform(size=(tracks.num_agents, len(steps))) < 0.8)
        sizes = np.stack([tracks.length_m, tracks.width_m], -1)
        groups = raster_lib.agent_group_indices(tracks.agent_type, reactor, influencer)
        future, future_valid = ground_truth_future(scene, influencer)
        future = frame.points_to_local(future)
        future_valid = future_valid & (rng.uniform(size=len(future_valid)) < 0.7)
        agents = raster_lib.RasterAgents(xy_m=xy, heading_rad=heading, valid=valid, size_m=sizes, groups=groups)
        args = (config, road_points, road_types, agents, future, future_valid, 2.0)
        assert np.array_equal(raster_lib.rasterize(*args), reference_rasterize(*args))
        expected_groups = [raster_lib.agent_group(int(tracks.agent_type[a]), a == reactor, a == influencer)
                           for a in range(tracks.num_agents)]
        assert groups.tolist() == expected_groups


def test_map_cache_is_per_map_object_read_only_and_dies_with_the_map(scenes):
    road = scenes[0].road
    twin = RoadMap(points_m=road.points_m.copy(), polyline_start=road.polyline_start.copy(),
                   polyline_type=road.polyline_type.copy(), polyline_id=road.polyline_id.copy())
    points, pieces = lane_points(road, 1.0), road_pieces(road, 5.0)
    assert lane_points(road, 1.0) is points and road_pieces(road, 5.0) is pieces  # computed once per map
    assert lane_points(twin, 1.0) is not points  # equal contents, another map: its own entry
    np.testing.assert_array_equal(lane_points(twin, 1.0), points)
    assert sorted(map_cache.cached_keys(twin)) == [("lane_points", 1.0)]
    assert lane_points(road, 0.5).shape[0] > points.shape[0]  # another spacing: another entry
    for array in (points, pieces.start_m, pieces.end_m, pieces.polyline, pieces.road_type):
        assert not array.flags.writeable
        with pytest.raises(ValueError):
            array[...] = 0
    before = map_cache.num_cached_maps()
    del twin
    gc.collect()
    assert map_cache.num_cached_maps() == before - 1


# ---------------------------------------------------------------------------------------------- model
def reference_predict(model: TrajectoryPredictor, batch):
    """`TrajectoryPredictor.predict` the straightforward way: padded tensors, the padded subgraph (autograd on),
    the unfolded goal scorer, the step-by-step NMS (every sample must have goal candidates)."""
    t = to_tensors(batch)
    assert bool(t["goal_mask"].any(dim=1).all())
    with torch.enable_grad():
        context, polylines, mask = model.encoder(t)
        log_probs = model.head.goal_log_probs(context, polylines, mask, t["goals_m"], t["goal_mask"])
    context, polylines, log_probs = context.detach(), polylines.detach(), log_probs.detach()
    radius = nms_radius_m(t["speed_mps"], model.config)
    index, scores = select_goals_nms_reference(t["goals_m"], log_probs, t["goal_mask"], radius, model.config.num_modes)
    goals = t["goals_m"][torch.arange(index.shape[0])[:, None], index]
    with torch.no_grad():
        return model.head.complete(context, goals), scores.log_softmax(dim=1)


def test_nms_fast_path_equals_the_reference_step_by_step():
    rng = torch.Generator().manual_seed(0)
    for trial in range(200):
        B, G = int(torch.randint(1, 4, (), generator=rng)), int(torch.randint(1, 60, (), generator=rng))
        goals = torch.randn(B, G, 2, generator=rng) * 10
        if trial % 3 == 0:
            goals = goals.round()  # exact distances: ties with the radius
        scores = torch.randn(B, G, generator=rng)
        if trial % 4 == 0:
            scores = scores.round()  # tied scores: the lower index wins
        mask = torch.rand(B, G, generator=rng) < float(torch.rand((), generator=rng))  # few candidates: fills
        radius = torch.rand(B, generator=rng) * 8
        if trial % 10 == 0:
            radius[0] = 0.0  # (reference path)
        if trial % 10 == 1:
            scores[0, 0] = float("nan")  # (reference path)
        num_modes = int(torch.randint(1, 9, (), generator=rng))
        fast = select_goals_nms(goals, scores, mask, radius, num_modes)
        slow = select_goals_nms_reference(goals, scores, mask, radius, num_modes)
        assert torch.equal(fast[0], slow[0]), trial
        torch.testing.assert_close(fast[1], slow[1], rtol=0, atol=0, equal_nan=True, msg=f"trial {trial}")


def random_batch(seed: int, B: int = 3, P: int = 9, V: int = 6, G: int = 40, C: int = 8, R: int = 3, S: int = 16):
    """A ragged padded batch: real vectors anywhere in a polyline (not only a prefix), padded polylines
    between real ones and at the end, junk (NaN included) in the padding, padded goals at the end."""
    rng = np.random.default_rng(seed)
    vector_mask = rng.uniform(size=(B, P, V)) < 0.6
    vector_mask[:, -2:] = False  # trailing padded polylines in every sample
    vector_mask[:, :, -1] = False  # a trailing padded vector slot
    vector_mask[:, 2] = False  # a padded polyline between real ones
    vector_mask[:, 0, 0] = True
    polyline_mask = vector_mask.any(-1)
    goal_mask = np.zeros((B, G), bool)
    for b in range(B):
        goal_mask[b, : rng.integers(G // 3, G - 5)] = True
    vectors = rng.normal(size=(B, P, V, C)).astype(np.float32)
    vectors[~vector_mask] = np.nan
    goals = np.where(goal_mask[..., None], rng.uniform(-5, 40, size=(B, G, 2)), 1e3).astype(np.float32)
    return FeatureBatch(
        vectors=vectors, vector_mask=vector_mask, polyline_mask=polyline_mask,
        raster=rng.uniform(0, 1, size=(B, R, S, S)).astype(np.float32), goals_m=goals, goal_mask=goal_mask,
        speed_mps=rng.uniform(0, 15, B).astype(np.float32), future_m=np.zeros((B, 80, 2), np.float32),
        future_valid=np.zeros((B, 80), bool), goal_target=np.full(B, -1, np.int64),
        relation_label=np.full(B, -1, np.int64), influencer_future_m=np.zeros((B, 80, 2), np.float32),
        has_influencer=np.zeros(B, bool))


def test_trimmed_folded_model_equals_the_reference_on_random_batches():
    config = ModelConfig.cpu(vector_channels=8, raster_channels=3, hidden=32, raster_size_px=16, raster_widths=(8, 16))
    for seed in range(3):
        torch.manual_seed(seed)
        model = TrajectoryPredictor(config).eval()
        batch = random_batch(seed)
        fast, slow = model.predict(batch), reference_predict(model, batch)
        torch.testing.assert_close(fast[0], slow[0], rtol=0, atol=TRAJECTORY_ATOL_M)
        torch.testing.assert_close(fast[1], slow[1], rtol=0, atol=LOG_PROB_ATOL)
        t = trim_padding(to_tensors(batch))
        assert t["vectors"].shape[1] < batch.vectors.shape[1] and t["goals_m"].shape[1] < batch.goals_m.shape[1]
        with torch.inference_mode():
            context, polylines, mask = model.encoder(t)
            folded = model.head.goal_log_probs_inference(context, polylines, mask, t["goals_m"], t["goal_mask"])
            unfolded = model.head.goal_log_probs(context, polylines, mask, t["goals_m"], t["goal_mask"])
        torch.testing.assert_close(folded, unfolded, rtol=0, atol=LOG_PROB_ATOL)
        with torch.inference_mode():
            packed = model.encoder.vectornet.subgraph(t["vectors"], t["vector_mask"])
        padded = model.encoder.vectornet.subgraph(t["vectors"], t["vector_mask"]).detach()  # autograd: padded path
        torch.testing.assert_close(packed, padded, rtol=0, atol=1e-5)


def test_folded_raster_cnn_equals_the_modules_and_follows_their_weights():
    config = ModelConfig.cpu(vector_channels=8, raster_channels=3, hidden=32, raster_size_px=16, raster_widths=(8, 16))
    torch.manual_seed(0)
    cnn = TrajectoryPredictor(config).encoder.raster
    raster = (torch.rand(4, 3, 16, 16) < 0.2).float()
    cnn.train()(raster)  # one training pass: running statistics that are not the identity
    cnn.eval()

    def folded_and_modules() -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            return cnn(raster), cnn.head(cnn.backbone(raster).mean(dim=(2, 3)))

    fast, slow = folded_and_modules()
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-5)
    optimiser = torch.optim.SGD(cnn.parameters(), lr=0.5)  # changes every weight in place
    cnn(raster).square().sum().backward()  # eval mode with autograd: the modules' path
    optimiser.step()
    with torch.no_grad():
        cnn.backbone[1].running_var.mul_(3.0)  # and a buffer
    fast_after, slow_after = folded_and_modules()
    torch.testing.assert_close(fast_after, slow_after, rtol=0, atol=1e-5)
    assert not torch.allclose(fast_after, fast, atol=1e-3)  # the folded weights did follow


def test_shipped_models_equal_the_reference_pipeline(scenes, predictor):
    for conditional_query, marginal_query in live_queries(scenes):
        for query, model, features in ((conditional_query, predictor.conditional_model, predictor.conditional_features),
                                       (marginal_query, predictor.marginal_model, predictor.marginal_features)):
            if isinstance(query, ConditionalQuery):
                sample = build_sample(query.scene, query.reactor, features, influencer_future_xy_m=query[3],
                                      influencer_future_valid=query[4], other=query.influencer)
                fast = predictor.conditionals([query])[0]
            else:
                sample = build_sample(query.scene, query.agent, features, other=query.other)
                fast = predictor.marginals([query])[0]
            trajectories, log_probs = reference_predict(model, collate([sample], features))
            scene_trajectories = sample.frame.points_to_scene(trajectories[0].numpy().astype(np.float64))
            reference = dataclasses.replace(fast, trajectories=scene_trajectories,
                                            log_probs=log_probs[0].numpy().astype(np.float64))
            assert_same_predictions(fast, reference)
            assert len(sample.goals_m) == len(goal_candidates(query.scene.road, sample.frame, features))


def test_batch_of_three_equals_each_alone(scenes, predictor):
    queries = live_queries(scenes)
    conditional = [c for c, _ in queries]
    marginal = [m for _, m in queries]
    for together, alone in ((predictor.conditionals(conditional),
                             [predictor.conditionals([q])[0] for q in conditional]),
                            (predictor.marginals(marginal), [predictor.marginals([q])[0] for q in marginal])):
        for fast, reference in zip(together, alone):
            assert_same_predictions(fast, reference)


def test_model_config_shapes_still_match_the_features(predictor):
    """The shipped checkpoints' sizes (a guard: the speed-ups assume the cpu preset's C and R)."""
    config: ModelConfig = predictor.conditional_model.config
    assert config.vector_channels == NUM_CHANNELS
    assert config.raster_channels == predictor.conditional_features.raster_channels
