"""Counterfactual variants: the same history, one plan changed from now, the oracle's answer; the
`generate --counterfactual` CLI and the checks `train_kind` makes on counterfactual datasets."""

from __future__ import annotations

import dataclasses
import json
import pickle

import numpy as np
import pytest

import m2i_sim
from m2i_sim.cli import main
from m2i_sim.errors import ScenarioError, SpecError
from m2i_sim.scenario.dataset import generate_dataset
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.synthetic.counterfactual import (MAX_ACCEL_MPS2, MAX_DECEL_MPS2, NOW_STEP,
                                                       CounterfactualEpisodes, CounterfactualPerturbation,
                                                       PerturbationKind, counterfactual_scene, draw_combined,
                                                       draw_perturbation,
                                                       perturbed_simulation, variant_rng)
from m2i_sim.scenario.synthetic.generator import (DEFAULT_FAMILIES, GENERATOR_VERSION, SyntheticEpisodes,
                                                  episode_rng, generate_episode, generate_scene, physics_problem,
                                                  simulate)
from m2i_sim.scenario.synthetic.routes import route_tables
from m2i_sim.scenario.types import CURRENT_INDEX, DT_S
from m2i_sim.training.config import TrainConfig
from m2i_sim.models import load_checkpoint
from m2i_sim.training.samples import feature_config_for, load_split_samples
from m2i_sim.training.train import train_kind

NUM_HISTORY = CURRENT_INDEX + 1  # 11 steps, now included
TRACK_FIELDS = ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps", "valid")
SEEDS = range(20)


@pytest.fixture(scope="module")
def pairs():
    """(base scene, variant 1) for 20 episode seeds."""
    maker = CounterfactualEpisodes(variant=1)
    return [(generate_episode(seed), maker(seed)) for seed in SEEDS]


def _base_simulation(seed):
    """The setup, route tables and oracle simulation behind `generate_episode(seed)`."""
    rng = episode_rng(seed)
    family = DEFAULT_FAMILIES[int(rng.integers(len(DEFAULT_FAMILIES)))]
    scene, setup = generate_scene(family, rng, seed)
    tables = route_tables(family)
    return scene, setup, tables, simulate(setup, tables)


# ---------------------------------------------------------------------------------------------- the variant scene

def test_a_variant_shares_the_history_road_and_sizes_of_its_base(pairs):
    for base, variant in pairs[:8]:
        assert variant.tracks.num_agents == base.tracks.num_agents
        for field in TRACK_FIELDS:
            np.testing.assert_array_equal(getattr(variant.tracks, field)[:, :NUM_HISTORY],
                                          getattr(base.tracks, field)[:, :NUM_HISTORY], err_msg=field)
        np.testing.assert_array_equal(variant.tracks.length_m, base.tracks.length_m)
        np.testing.assert_array_equal(variant.tracks.width_m, base.tracks.width_m)
        for field in dataclasses.fields(base.road):
            np.testing.assert_array_equal(getattr(variant.road, field.name), getattr(base.road, field.name))
        assert variant.current_index == base.current_index == CURRENT_INDEX
        assert variant.source.startswith(base.source + "/counterfactual-1/")
        assert variant.scenario_id == base.scenario_id + "-cf1"


def test_a_variant_names_responder_then_condition_agent_and_labels_that_pair(pairs):
    for base, variant in pairs:
        responder, condition = variant.interacting.tolist()
        assert {responder, condition} == set(base.interacting.tolist())
        assert variant.tracks_to_predict.tolist() == [responder]
        assert variant.relation == label_pair(variant.tracks, responder, condition, CURRENT_INDEX)


def test_variants_are_deterministic_and_differ_between_variant_numbers():
    again = CounterfactualEpisodes(variant=1)(3)
    first = CounterfactualEpisodes(variant=1)(3)
    assert first.source == again.source and first.relation == again.relation
    assert first.interacting.tolist() == again.interacting.tolist()
    for field in TRACK_FIELDS:
        np.testing.assert_array_equal(getattr(first.tracks, field), getattr(again.tracks, field))
    sources = [(CounterfactualEpisodes(variant=1)(seed).source.split("/")[-1],
                CounterfactualEpisodes(variant=2)(seed).source.split("/")[-1]) for seed in range(3)]
    assert any(a != b for a, b in sources), sources


def test_the_variant_stream_and_the_draws():
    a, b = variant_rng(5, 1), variant_rng(5, 1)
    assert a.integers(1 << 30) == b.integers(1 << 30)
    assert variant_rng(5, 1).integers(1 << 30) != variant_rng(5, 2).integers(1 << 30)
    rng = np.random.default_rng(0)
    kinds = {draw_perturbation(rng).kind for _ in range(200)}
    # every single kind is drawn, never NONE (and the combined one only by draw_combined)
    assert kinds == set(PerturbationKind) - {PerturbationKind.NONE, PerturbationKind.DELAY_AND_SPEED}
    assert CounterfactualPerturbation(PerturbationKind.NONE, value=3.0).name == "none"
    assert CounterfactualPerturbation(PerturbationKind.STOP, 12.5, 2.0).name == "stop(12.5,2,0)"


def test_every_variant_is_physically_clean(pairs):
    for base, variant in pairs:
        assert physics_problem(variant.tracks) is None, variant.source
        assert np.isfinite(variant.tracks.x_m).all() and variant.tracks.valid.all()


def test_counterfactual_scene_matches_the_episode_maker():
    seed = 7
    rng = episode_rng(seed)
    family = DEFAULT_FAMILIES[int(rng.integers(len(DEFAULT_FAMILIES)))]
    direct = counterfactual_scene(family, rng, seed, 1, variant_rng(seed, 1))
    made = CounterfactualEpisodes(variant=1)(seed)
    assert direct.source == made.source
    np.testing.assert_array_equal(direct.tracks.x_m, made.tracks.x_m)


# ---------------------------------------------------------------------------------------------- perturbed plans

def test_a_stop_is_rate_limited_and_stops():
    stopped_somewhere = 0
    for seed in (0, 3, 4, 6):
        _, setup, tables, base = _base_simulation(seed)
        for condition in setup.pair:
            v_now = float(base.v_mps[NOW_STEP, condition])
            stop_m = 25.0
            sim = perturbed_simulation(setup, tables, base, condition,
                                       CounterfactualPerturbation(PerturbationKind.STOP, value=stop_m, extra=1.5))
            np.testing.assert_array_equal(sim.s_m[:NOW_STEP + 1], base.s_m[:NOW_STEP + 1])  # history kept
            v = sim.v_mps[NOW_STEP:, condition]  # now first
            accel = np.diff(v) / DT_S
            assert accel.min() >= -MAX_DECEL_MPS2 - 1e-6 and accel.max() <= MAX_ACCEL_MPS2 + 1e-6, (seed, condition)
            assert (v >= 0).all()
            # arc lengths integrate the speeds (the forced plan is followed exactly)
            ds = np.diff(sim.s_m[NOW_STEP:, condition])
            np.testing.assert_allclose(ds, 0.5 * (v[1:] + v[:-1]) * DT_S, atol=1e-9)
            if v_now ** 2 / (2 * 0.9 * MAX_DECEL_MPS2) < stop_m - v_now * DT_S:  # the stop is reachable
                assert v.min() < 0.05, (seed, condition, v.min())
                first_stop = int(np.argmax(v < 0.05))
                travelled = sim.s_m[NOW_STEP + first_stop, condition] - sim.s_m[NOW_STEP, condition]
                assert travelled <= stop_m + 0.5, travelled  # it stops at (not past) the stop point
                stopped_somewhere += 1
    assert stopped_somewhere >= 3


def test_a_hard_brake_stays_within_its_deceleration():
    _, setup, tables, base = _base_simulation(0)
    condition = setup.pair[0]
    sim = perturbed_simulation(setup, tables, base, condition,
                               CounterfactualPerturbation(PerturbationKind.HARD_BRAKE, value=5.0, extra=1.0,
                                                          start_s=0.5))
    v = sim.v_mps[NOW_STEP:, condition]
    accel = np.diff(v) / DT_S
    assert accel.min() >= -5.0 - 1e-6 and accel.max() <= MAX_ACCEL_MPS2 + 1e-6
    if base.v_mps[NOW_STEP, condition] > 2.0:
        assert v.min() <= 1.0 + 0.05 + 1e-6


def test_a_delay_makes_the_condition_agent_arrive_later():
    checked = 0
    for seed in (0, 3, 4, 6):
        _, setup, tables, base = _base_simulation(seed)
        for condition in setup.pair:
            if base.v_mps[-1, condition] < 1.0:  # a delay of a car standing at the end changes nothing there
                continue
            sim = perturbed_simulation(setup, tables, base, condition,
                                       CounterfactualPerturbation(PerturbationKind.DELAY, value=2.0))
            assert sim.s_m[-1, condition] < base.s_m[-1, condition] - 1.0, (seed, condition)
            advanced = perturbed_simulation(setup, tables, base, condition,
                                            CounterfactualPerturbation(PerturbationKind.DELAY, value=-1.0))
            assert advanced.s_m[-1, condition] > base.s_m[-1, condition], (seed, condition)
            checked += 1
    assert checked >= 3


def test_a_delay_and_speed_scale_together_slow_more_than_either_alone():
    checked = 0
    for seed in (0, 3, 4, 6):
        _, setup, tables, base = _base_simulation(seed)
        for condition in setup.pair:
            if base.v_mps[-1, condition] < 1.0:
                continue
            runs = {name: perturbed_simulation(setup, tables, base, condition, CounterfactualPerturbation(kind, **kw))
                    for name, kind, kw in (("delay", PerturbationKind.DELAY, dict(value=2.0)),
                                           ("speed", PerturbationKind.SPEED_SCALE, dict(value=0.7)),
                                           ("both", PerturbationKind.DELAY_AND_SPEED, dict(value=2.0, extra=0.7)))}
            travelled = {name: sim.s_m[-1, condition] - sim.s_m[NOW_STEP, condition] for name, sim in runs.items()}
            assert travelled["both"] < min(travelled["delay"], travelled["speed"]) - 1.0, (seed, condition, travelled)
            np.testing.assert_array_equal(runs["both"].s_m[:NOW_STEP + 1], base.s_m[:NOW_STEP + 1])
            assert np.diff(runs["both"].v_mps[NOW_STEP:, condition]).min() >= -MAX_DECEL_MPS2 * DT_S - 1e-6
            checked += 1
    assert checked >= 3


def test_a_combined_maker_draws_only_combined_perturbations():
    rng = np.random.default_rng(0)
    draws = [draw_combined(rng) for _ in range(200)]
    assert {d.kind for d in draws} == {PerturbationKind.DELAY_AND_SPEED}
    delays, factors = np.array([d.value for d in draws]), np.array([d.extra for d in draws])
    assert -1.5 <= delays.min() and delays.max() <= 3.0 and 0.5 <= factors.min() and factors.max() <= 1.4
    maker = CounterfactualEpisodes(variant=3, combined=True)
    assert maker.config()["counterfactual_combined"] is True
    assert "counterfactual_combined" not in CounterfactualEpisodes(variant=3).config()
    scenes = [maker(seed) for seed in range(6)]
    kinds = {scene.source.rsplit("/", 1)[-1].split("(")[0] for scene in scenes}
    assert kinds <= {"delay_and_speed", "none"} and "delay_and_speed" in kinds, kinds
    base = generate_episode(0)
    np.testing.assert_array_equal(scenes[0].tracks.x_m[:, :NUM_HISTORY], base.tracks.x_m[:, :NUM_HISTORY])
    with pytest.raises(ScenarioError, match="combined"):
        CounterfactualEpisodes(variant=1, combined=1)


def test_none_is_the_base_simulation():
    _, setup, tables, base = _base_simulation(0)
    assert perturbed_simulation(setup, tables, base, setup.pair[0],
                                CounterfactualPerturbation(PerturbationKind.NONE)) is base


def test_the_responder_answers_the_changed_plan(pairs):
    moved = []
    for base, variant in pairs[:8]:
        responder = int(variant.interacting[0])
        moved.append(float(np.linalg.norm(variant.tracks.xy_m[responder] - base.tracks.xy_m[responder], axis=-1).max()))
    assert max(moved) > 1.0, moved
    # and directly: stopping one agent of a pair changes the other's future
    changed = []
    for seed in (0, 3, 4):
        _, setup, tables, base = _base_simulation(seed)
        for condition, responder in (setup.pair, setup.pair[::-1]):
            sim = perturbed_simulation(setup, tables, base, condition,
                                       CounterfactualPerturbation(PerturbationKind.STOP, value=8.0, extra=4.0))
            changed.append(float(np.abs(sim.s_m[:, responder] - base.s_m[:, responder]).max()))
    assert max(changed) > 1.0, changed


# ---------------------------------------------------------------------------------------------- the maker

def test_the_episode_maker_validates_and_pickles():
    for bad in (0, -1, True, 1.0):
        with pytest.raises(ScenarioError, match="variant"):
            CounterfactualEpisodes(variant=bad)
    with pytest.raises(ScenarioError, match="families"):
        CounterfactualEpisodes(families=(), variant=1)
    maker = CounterfactualEpisodes(variant=3)
    loaded = pickle.loads(pickle.dumps(maker))
    assert loaded == maker and loaded.config()["counterfactual_variant"] == 3
    np.testing.assert_array_equal(loaded(2).tracks.x_m, maker(2).tracks.x_m)


# ---------------------------------------------------------------------------------------------- CLI and training checks

@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("counterfactual")
    plain = SyntheticEpisodes()
    generate_dataset(root / "base", 6, 11, plain, config=plain.config(), generator_version=GENERATOR_VERSION,
                     progress=False)
    assert main(["generate", "--episodes", "6", "--seed", "11", "--counterfactual", "1", "--out", str(root / "cf"),
                 "--quiet"]) == 0
    for name, episodes, seed in (("cf_seed", 6, 12), ("cf_episodes", 3, 11)):
        maker = CounterfactualEpisodes(variant=1)
        generate_dataset(root / name, episodes, seed, maker, config=maker.config(),
                         generator_version=GENERATOR_VERSION, progress=False)
    return root


def test_cli_generate_counterfactual_writes_variants(datasets):
    manifest = json.loads((datasets / "cf" / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["config"]["counterfactual_variant"] == 1
    assert manifest["seed"] == 11 and manifest["episodes"] == 6
    scenes = list(m2i_sim.load_dataset(datasets / "cf"))
    assert len(scenes) == 6
    for seed, scene in zip(range(11, 17), scenes):
        assert f"/{seed}/counterfactual-1/" in scene.source and len(scene.tracks_to_predict) == 1
        base = generate_episode(seed)
        np.testing.assert_array_equal(scene.tracks.x_m[:, :NUM_HISTORY], base.tracks.x_m[:, :NUM_HISTORY])


def test_cli_generate_combined_needs_counterfactual(tmp_path, capsys):
    assert main(["generate", "--episodes", "2", "--seed", "0", "--combined", "--out", str(tmp_path / "x"),
                 "--quiet"]) == 2
    assert "--combined: only with --counterfactual" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_cli_generate_rejects_variant_zero(tmp_path, capsys):
    assert main(["generate", "--episodes", "2", "--seed", "0", "--counterfactual", "0", "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2
    assert "variant" in capsys.readouterr().err


@pytest.mark.parametrize("name, match", [("cf_seed", "outside .* train seeds"),
                                         ("base", "no counterfactual variants")])
def test_train_rejects_counterfactual_data_that_does_not_pair(datasets, tmp_path, name, match):
    config = TrainConfig.cpu(epochs=1, batch_size=4, num_workers=1, max_samples=4)
    with pytest.raises(SpecError, match=match):
        train_kind("reactor", datasets / "base", tmp_path / "run", train_config=config, progress=False,
                   counterfactual_data=[datasets / name])
    assert not (tmp_path / "run" / "reactor.pt").exists()


def test_train_takes_variants_of_the_first_scenes_of_a_larger_base(datasets, tmp_path):
    """cf_episodes: variants of seeds 11-13 of the 6-scene base (seeds 11-16): its train seeds are the base's."""
    config = TrainConfig.cpu(epochs=1, batch_size=4, num_workers=1, max_samples=64)
    result = train_kind("reactor", datasets / "base", tmp_path / "run", train_config=config, progress=False,
                        counterfactual_data=[datasets / "cf_episodes"])
    _, meta = load_checkpoint(result.checkpoint)
    listed = meta["extra"]["counterfactual_data"]
    assert [(d["seed"], d["episodes"]) for d in listed] == [(11, 3)]
    only_base = len(load_split_samples(datasets / "base", "train", "reactor", feature_config_for("reactor", "cpu"),
                                       workers=1))
    assert meta["extra"]["num_train_samples"] > only_base


def test_train_rejects_counterfactual_data_for_other_kinds_and_missing_dirs(datasets, tmp_path):
    config = TrainConfig.cpu(epochs=1, batch_size=4, num_workers=1, max_samples=4)
    with pytest.raises(SpecError, match="only for the reactor kind"):
        train_kind("marginal", datasets / "base", tmp_path / "run", train_config=config, progress=False,
                   counterfactual_data=[datasets / "cf"])
    with pytest.raises(SpecError, match="not a dataset directory"):
        train_kind("reactor", datasets / "base", tmp_path / "run", train_config=config, progress=False,
                   counterfactual_data=[datasets / "nope"])
    assert not (tmp_path / "run" / "marginal.pt").exists()
