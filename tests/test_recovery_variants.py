"""Recovery variants: the responder's own last 0.5-2 s changed, the oracle driving it again from now on
(`CounterfactualEpisodes(recovery=True)`, `generate --counterfactual K --recovery`)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

import m2i_sim
from m2i_sim.cli import main
from m2i_sim.errors import ScenarioError
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.synthetic.counterfactual import (NOW_STEP, RECOVERY_ACCEL_MPS2, RECOVERY_START_STEPS,
                                                       CounterfactualEpisodes, RecoveryPerturbation,
                                                       draw_recovery, recovered_simulation, variant_rng)
from m2i_sim.scenario.synthetic.generator import generate_episode, physics_problem, simulate
from m2i_sim.scenario.types import CURRENT_INDEX, DT_S

from test_counterfactual_variants import _base_simulation  # noqa: E402

NUM_HISTORY = CURRENT_INDEX + 1
SEEDS = range(16)


@pytest.fixture(scope="module")
def variants():
    """(base scene, recovery variant 1) for 16 episode seeds."""
    maker = CounterfactualEpisodes(variant=1, recovery=True)
    return [(generate_episode(seed), maker(seed)) for seed in SEEDS]


def _speed(tracks, agent):
    return np.hypot(tracks.vx_mps[agent], tracks.vy_mps[agent])


def test_the_draws_stay_in_their_ranges_and_name_themselves():
    rng = np.random.default_rng(0)
    draws = [draw_recovery(rng) for _ in range(300)]
    starts = {d.start_step for d in draws}
    assert starts == set(range(RECOVERY_START_STEPS[0], RECOVERY_START_STEPS[1] + 1))
    offsets = np.array([d.offset_mps2 for d in draws])
    assert RECOVERY_ACCEL_MPS2[0] <= offsets.min() < -3.0 and 1.5 < offsets.max() <= RECOVERY_ACCEL_MPS2[1]
    assert RecoveryPerturbation(NOW_STEP - 8, -1.5).name == "recovery(-1.50,-8)"
    assert variant_rng(4, 1, True).integers(1 << 30) != variant_rng(4, 1).integers(1 << 30)  # its own stream


def test_the_responder_drives_the_offset_speeds_until_now_then_the_oracle_drives_it():
    _, setup, tables, base = _base_simulation(3)
    responder = setup.pair[1]
    change = RecoveryPerturbation(NOW_STEP - 10, -2.0)
    sim = recovered_simulation(setup, tables, base, responder, change)
    assert sim.s_m.shape == base.s_m.shape
    start = change.start_step
    np.testing.assert_array_equal(sim.s_m[:start + 1], base.s_m[:start + 1])  # nothing before the start changed
    t_s = DT_S * np.arange(1, NOW_STEP - start + 1)
    expected_v = np.maximum(base.v_mps[start + 1:NOW_STEP + 1, responder] - 2.0 * t_s, 0.0)
    np.testing.assert_allclose(sim.v_mps[start + 1:NOW_STEP + 1, responder], expected_v, atol=1e-9)
    assert sim.s_m[NOW_STEP, responder] < base.s_m[NOW_STEP, responder] - 0.5  # it fell behind its oracle self
    # From now on nobody is forced: the oracle's own step, continued from the changed state, reproduces it.
    again = simulate(setup, tables, num_steps=base.s_m.shape[0],
                     history=type(base)(sim.s_m[:NOW_STEP + 1].copy(), sim.v_mps[:NOW_STEP + 1].copy()))
    np.testing.assert_allclose(again.s_m, sim.s_m, atol=1e-9)


def test_a_recovery_variant_changes_the_responders_own_history(variants):
    changed_now = []
    for base, variant in variants:
        assert variant.source.startswith(base.source + "/recovery-1/recovery(")
        responder, condition = variant.interacting.tolist()
        assert {responder, condition} == set(base.interacting.tolist())
        assert variant.tracks_to_predict.tolist() == [responder]
        assert variant.relation == label_pair(variant.tracks, responder, condition, CURRENT_INDEX)
        assert physics_problem(variant.tracks) is None, variant.source
        changed_now.append(abs(_speed(variant.tracks, responder)[CURRENT_INDEX]
                               - _speed(base.tracks, responder)[CURRENT_INDEX]))
        np.testing.assert_array_equal(variant.tracks.length_m, base.tracks.length_m)
    assert sum(d > 0.5 for d in changed_now) >= len(variants) // 2, changed_now  # most start from another speed
    sources = [v.source.split("/")[-1] for _, v in variants]
    assert any("+" in s for s in sources) and any("+" not in s for s in sources), sources  # both halves drawn


def test_recovery_variants_are_deterministic_and_apart_from_plain_ones():
    maker = CounterfactualEpisodes(variant=2, recovery=True)
    first, again = maker(5), CounterfactualEpisodes(variant=2, recovery=True)(5)
    assert first.source == again.source
    np.testing.assert_array_equal(first.tracks.x_m, again.tracks.x_m)
    plain = CounterfactualEpisodes(variant=2)(5)
    assert "/counterfactual-2/" in plain.source and "recovery" not in plain.source
    np.testing.assert_array_equal(plain.tracks.x_m[:, :NUM_HISTORY], generate_episode(5).tracks.x_m[:, :NUM_HISTORY])


def test_the_maker_validates_pickles_and_says_so_in_its_config():
    with pytest.raises(ScenarioError, match="recovery"):
        CounterfactualEpisodes(variant=1, recovery=1)
    maker = CounterfactualEpisodes(variant=1, recovery=True)
    assert pickle.loads(pickle.dumps(maker)) == maker
    assert maker.config()["counterfactual_recovery"] is True
    assert "counterfactual_recovery" not in CounterfactualEpisodes(variant=1).config()  # plain configs as before


def test_cli_generate_recovery(tmp_path, capsys):
    out = tmp_path / "rc"
    assert main(["generate", "--episodes", "3", "--seed", "21", "--counterfactual", "1", "--recovery",
                 "--out", str(out), "--quiet"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["counterfactual_recovery"] is True and manifest["config"]["counterfactual_variant"] == 1
    scenes = list(m2i_sim.load_dataset(out))
    assert [f"/{seed}/recovery-1/" in s.source for seed, s in zip(range(21, 24), scenes)] == [True] * 3
    assert main(["generate", "--episodes", "2", "--seed", "0", "--recovery", "--out", str(tmp_path / "x"),
                 "--quiet"]) == 2
    assert "--recovery" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
