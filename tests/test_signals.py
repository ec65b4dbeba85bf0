"""The signalised junction family: fixed-time signals that the oracle obeys, carried in the scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from m2i_sim.errors import SpecError
from m2i_sim.scenario.synthetic.counterfactual import CounterfactualEpisodes
from m2i_sim.scenario.synthetic.generator import (WARMUP_STEPS, episode_rng, generate_scene, runs_a_red,
                                                  simulate)
from m2i_sim.scenario.synthetic.layouts import Family, layout_for
from m2i_sim.scenario.synthetic.routes import route_tables
from m2i_sim.scenario.synthetic.signals import SignalPlan, SignalState, stop_arc_lengths_m
from m2i_sim.scenario.types import DT_S, NUM_STEPS

SPEC = Path(__file__).resolve().parents[1] / "scenarios" / "signalised" / "left_on_green.toml"
GO, CAUTION, STOP = int(SignalState.GO), int(SignalState.CAUTION), int(SignalState.STOP)


def test_the_two_phases_cycle_green_amber_all_red():
    plan = SignalPlan(green_s=10.0, amber_s=3.0, all_red_s=1.0)
    states = plan.states(int(plan.cycle_s / DT_S) + 1, DT_S)  # (T, 4)
    at = lambda t_s: states[round(t_s / DT_S)].tolist()  # noqa: E731
    assert at(0.0) == [GO, STOP, GO, STOP] and at(9.9) == [GO, STOP, GO, STOP]
    assert at(10.0) == [CAUTION, STOP, CAUTION, STOP] and at(12.9) == [CAUTION, STOP, CAUTION, STOP]
    assert at(13.5) == [STOP] * 4  # all red
    assert at(14.0) == [STOP, GO, STOP, GO] and at(24.5) == [STOP, CAUTION, STOP, CAUTION]
    assert at(28.0) == [GO, STOP, GO, STOP]  # the next cycle
    shifted = SignalPlan(green_s=10.0, offset_s=14.0).states(10, DT_S)
    assert shifted[0].tolist() == [STOP, GO, STOP, GO]
    assert (plan.must_stop(len(states), DT_S) == (states != GO)).all()
    for field, value in (("green_s", 0.0), ("amber_s", -1.0), ("offset_s", -2.0), ("green_s", float("nan"))):
        with pytest.raises(SpecError, match=f"signals.{field}"):
            SignalPlan(**{"green_s": 10.0, field: value})


@pytest.fixture(scope="module")
def signalised():
    return [generate_scene(Family.SIGNALISED, episode_rng(seed), seed) for seed in range(40)]


def test_signalised_scenes_carry_their_signals_and_nobody_runs_a_red(signalised):
    tables, layout = route_tables(Family.SIGNALISED), layout_for(Family.SIGNALISED)
    stood_at_red = 0
    for scene, setup in signalised:
        lights = scene.traffic_lights
        assert lights is not None and lights.state.shape == (NUM_STEPS, 4)
        np.testing.assert_array_equal(lights.state, setup.signals.states(WARMUP_STEPS + NUM_STEPS, DT_S)[WARMUP_STEPS:])
        for lane_id, stop in zip(lights.lane_id, lights.stop_point_m):  # each on an approach lane, stop at its end
            lane = scene.road.polyline(int(np.flatnonzero(scene.road.polyline_id == lane_id)[0]))
            assert np.hypot(*(lane[-1] - stop)) < 1e-3
        sim = simulate(setup, tables)
        assert not runs_a_red(setup, tables, sim)
        arms, stop_s = stop_arc_lengths_m(layout, tables, setup.route_index)
        red = setup.signals.states(sim.s_m.shape[0], DT_S)[:, arms] == STOP  # (T, A)
        stood_at_red += int(((sim.v_mps < 0.1) & red & (sim.s_m < stop_s)).any(axis=0).sum())
    assert stood_at_red >= 10  # drivers do wait at red lights
    assert {scene.relation.is_none for scene, _ in signalised} == {True, False}  # pairs interact, or do not


def test_red_running_is_detected():
    """A vehicle pushed through its stop line during a red is what the generator redraws."""
    import dataclasses

    from m2i_sim.scenario.synthetic.signals import PHASE_OF_ARM

    tables = route_tables(Family.SIGNALISED)
    _, setup = generate_scene(Family.SIGNALISED, episode_rng(3), 3)
    arms, stop_s = stop_arc_lengths_m(layout_for(Family.SIGNALISED), tables, setup.route_index)
    # red for agent 0's arm over the whole 10.1 s simulated (a 24 s cycle, its red the first or second 12 s)
    setup = dataclasses.replace(setup, signals=SignalPlan(green_s=8.0, offset_s=12.0 * (1 - PHASE_OF_ARM[arms[0]])))
    sim = simulate(setup, tables)
    assert not runs_a_red(setup, tables, sim)
    red = setup.signals.states(sim.s_m.shape[0], DT_S)[:, arms[0]] == STOP
    assert red.all()
    step = 40
    forced = sim.s_m[:, 0].copy()
    forced[step:] = np.maximum(forced[step:], stop_s[0] - 0.5 * setup.length_m[0] - 0.1)
    forced[step + 1:] = np.maximum(forced[step + 1:], stop_s[0] + 1.0)  # its front passes the line now
    pushed = simulate(setup, tables, forced_s_m={0: forced})
    assert runs_a_red(setup, tables, pushed)


def test_counterfactual_variants_keep_the_signals():
    variant = CounterfactualEpisodes((Family.SIGNALISED,), variant=1)(5)
    base, _ = generate_scene(Family.SIGNALISED, episode_rng(5), 5)
    np.testing.assert_array_equal(variant.traffic_lights.state, base.traffic_lights.state)


def test_the_signalised_spec_stops_the_crossing_car_at_its_red():
    from m2i_sim.sim.rollout import rollout
    from m2i_sim.sim.scene import PolicyKind
    from m2i_sim.sim.scene_policies import make_policies
    from m2i_sim.sim.spec import load_spec

    scene = load_spec(SPEC)
    result = rollout(scene, make_policies(scene, PolicyKind.ORACLE))
    crossing = scene.names.index("crossing")
    y = result.tracks.xy_m[crossing, :, 1]  # arm 1 comes down the y axis; its stop line is at y = 12 m
    speed_end = np.hypot(result.tracks.vx_mps[crossing, -1], result.tracks.vy_mps[crossing, -1])
    assert y.min() > 12.0 + 0.5 * 4.2 and speed_end < 0.5
    turner = scene.names.index("left-turner")
    assert result.tracks.xy_m[turner, -1, 0] < result.tracks.xy_m[turner, 0, 0] - 15.0  # it moves on its green


def test_signals_belong_to_the_signalised_family_only():
    import tomllib

    from m2i_sim.sim.spec import scene_from_spec

    data = tomllib.loads(SPEC.read_text())
    without = {k: v for k, v in data.items() if k != "signals"}
    with pytest.raises(SpecError, match="signals: missing"):
        scene_from_spec(without, "x.toml")
    with pytest.raises(SpecError, match="only the signalised family"):
        scene_from_spec({**data, "family": "intersection"}, "x.toml")
    with pytest.raises(SpecError, match="signals.green_s"):
        scene_from_spec({**data, "signals": {"green_s": -3.0}}, "x.toml")
    with pytest.raises(SpecError, match=r"^x\.toml: signals\.offset_s"):
        scene_from_spec({**data, "signals": {"green_s": 10.0, "offset_s": -1.0}}, "x.toml")


def test_the_signal_channel_marks_the_red_and_amber_stop_points(signalised):
    """`FeatureConfig.signal_raster`: one more raster channel, last, with a disc at each stop point whose signal
    is red or amber now; the windows carry the states, so a live window's sample is the recorded scene's."""
    import dataclasses

    from m2i_sim.features import FeatureConfig, build_sample, window_from_scenario
    from m2i_sim.features.raster import raster_channel_names, signal_channel

    plain = FeatureConfig.cpu(conditional=True)
    config = dataclasses.replace(plain, signal_raster=True)
    assert config.raster_channels == plain.raster_channels + 1
    assert raster_channel_names(config)[-1] == "signals/stop" and len(raster_channel_names(config)) == 24
    for scene, _ in signalised[:8]:
        agent = int(scene.interacting[0])
        with_signals, without = build_sample(scene, agent, config), build_sample(scene, agent, plain)
        np.testing.assert_array_equal(with_signals.raster[:-1], without.raster)  # the other channels as they were
        plane = with_signals.raster[signal_channel(config)]
        red = np.isin(scene.traffic_lights.state[scene.current_index], (CAUTION, STOP))
        assert (plane.sum() > 0) == bool(red.any())
        np.testing.assert_array_equal(build_sample(window_from_scenario(scene), agent, config).raster,
                                      with_signals.raster)
    green_only = dataclasses.replace(signalised[0][0], traffic_lights=dataclasses.replace(
        signalised[0][0].traffic_lights, state=np.full_like(signalised[0][0].traffic_lights.state, GO)))
    sample = build_sample(green_only, int(green_only.interacting[0]), config)
    assert sample.raster[signal_channel(config)].sum() == 0


def test_a_window_refuses_signal_states_of_other_steps(signalised):
    import dataclasses

    from m2i_sim.errors import ScenarioError
    from m2i_sim.features import window_from_states

    scene = signalised[0][0]
    lights = dataclasses.replace(scene.traffic_lights, state=scene.traffic_lights.state[:5])
    with pytest.raises(ScenarioError, match="traffic_lights"):
        window_from_states(scene.tracks.upto(10), scene.road, traffic_lights=lights)


def test_fine_tuning_with_the_signal_channel_starts_from_the_checkpoint(tmp_path):
    """A model with the signal channel initialised from a checkpoint without it: the first raster convolution is
    widened with zero weights for the new channel, every other weight is the checkpoint's."""
    import dataclasses

    import torch

    from m2i_sim.errors import CheckpointError
    from m2i_sim.models import load_checkpoint
    from m2i_sim.models.checkpoint import build_model, initialise_from
    from m2i_sim.predict.checkpoints import DEFAULT_CHECKPOINT_DIR

    shipped = DEFAULT_CHECKPOINT_DIR / "reactor.pt"
    source, meta = load_checkpoint(shipped)
    wider = dataclasses.replace(meta["config"], raster_channels=meta["config"].raster_channels + 1)
    model = build_model("reactor", wider)
    initialise_from(model, shipped, added_raster_channels=1)
    theirs, ours = source.state_dict(), model.state_dict()
    widened = [name for name in ours if ours[name].shape != theirs[name].shape]
    assert len(widened) == 1
    (name,) = widened
    assert torch.equal(ours[name][:, :-1], theirs[name]) and not ours[name][:, -1].any()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours if k != name)
    with pytest.raises(CheckpointError, match="raster_channels"):
        initialise_from(build_model("reactor", wider), shipped)
    with pytest.raises(CheckpointError, match="not 2 more"):
        initialise_from(build_model("reactor", wider), shipped, added_raster_channels=2)


def test_train_reactor_with_the_signal_channel_from_the_shipped_reactor(tmp_path):
    """`train reactor --signal-features --init-from reactor.pt` on a few signalised scenes: the checkpoint reads the
    signal channel, records it in its features, and loads back into a predictor that drives a signalised scene."""
    import shutil

    from m2i_sim.predict.checkpoints import DEFAULT_CHECKPOINT_DIR
    from m2i_sim.predict.m2i import M2IPredictor
    from m2i_sim.scenario.dataset import generate_dataset
    from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes
    from m2i_sim.training.config import TrainConfig
    from m2i_sim.training.train import train_kind

    maker = SyntheticEpisodes((Family.SIGNALISED,))
    generate_dataset(tmp_path / "data", 12, 0, maker, workers=1, config=maker.config(),
                     generator_version=GENERATOR_VERSION, progress=False)
    config = TrainConfig.cpu(epochs=1, num_workers=1, max_samples=8, goal_plan_features=True,
                             speed_anchored_completion=True, signal_features=True)
    result = train_kind("reactor", tmp_path / "data", tmp_path / "run", train_config=config, progress=False,
                        init_from=DEFAULT_CHECKPOINT_DIR / "reactor.pt")
    checkpoints = tmp_path / "checkpoints"
    shutil.copytree(DEFAULT_CHECKPOINT_DIR, checkpoints)
    shutil.copyfile(result.checkpoint, checkpoints / "reactor.pt")
    predictor = M2IPredictor.from_checkpoints(checkpoints)
    assert predictor.reactor_features.signal_raster
    from m2i_sim.sim.rollout import rollout
    from m2i_sim.sim.scene import PolicyKind
    from m2i_sim.sim.scene_policies import make_policies
    from m2i_sim.sim.spec import load_spec

    scene = load_spec(SPEC)
    outcome = rollout(scene, make_policies(scene, PolicyKind.M2I, predictor=predictor))
    assert np.isfinite(outcome.tracks.xy_m[scene.reactor]).all()


def test_recordings_show_the_signals_in_their_states_colours(tmp_path):
    from m2i_sim.sim.rollout import rollout
    from m2i_sim.sim.scene import PolicyKind
    from m2i_sim.sim.scene_policies import make_policies
    from m2i_sim.sim.spec import load_spec
    from m2i_sim.viz.recording import SIGNAL_COLOURS, recording_content, write_recording

    scene = load_spec(SPEC)
    result = rollout(scene, make_policies(scene, PolicyKind.ORACLE))
    path = write_recording(tmp_path / "x.rrd", scene.context.road, {"base": result},
                           traffic_lights=scene.context.traffic_lights)
    rows = next(v for k, v in recording_content(path).items() if k.strip("/") == "world/map/signals")
    assert [row["step"] for row in rows] == list(range(result.tracks.num_steps))
    packed = {code: int.from_bytes(bytes((*rgb, 255)), "big") for code, rgb in SIGNAL_COLOURS.items()}
    states = scene.context.traffic_lights.state
    for row in rows[::10]:
        assert row["Points2D:colors"] == [packed[int(code)] for code in states[row["step"]]]
