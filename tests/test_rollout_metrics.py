"""A rollout's metrics, each computed once: the adapters read the closed loop's COLLISION events instead of
searching again and give what the pure functions give on the rollout's arrays; a scene's conflict paths
are found once and a reference's PET is handed on, with the same numbers as computing everything anew;
`m2i-sim rollout`'s reference and timeline come from `studies.single_rollout`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance import Boxes, compliance_summary, post_encroachment
from m2i_sim.metrics.rollout_metrics import (closed_loop_tracks, collision_onsets, rollout_compliance,
                                             rollout_pet)
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import EventKind, RolloutConfig
from m2i_sim.studies.drivable_area import scene_drivable_area
from m2i_sim.studies.scoring import SceneScoring, path_ahead, score_rollout
from m2i_sim.studies.single_rollout import reference_kind, rollout_with_reference

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


@pytest.fixture(scope="module")
def crossing():
    """The four-way crossing: a constant-velocity reactor (it hits the influencer) and the oracle's."""
    scene = load_spec(SCENARIOS / "four_way_crossing.toml")
    config = RolloutConfig(horizon_steps=60)
    return (scene, rollout(scene, make_policies(scene, PolicyKind.CV), config),
            rollout(scene, make_policies(scene, PolicyKind.ORACLE), config))


def _searched(result, paths=None, area=None):
    """The compliance summary the pure function gives on the rollout's arrays, searching collisions itself."""
    t = closed_loop_tracks(result)
    return compliance_summary(Boxes(t.xy_m, t.heading_rad, t.length_m, t.width_m), t.velocity_mps, t.valid,
                              result.dt_s, (result.influencer, result.reactor), area, paths_xy_m=paths)


def test_collisions_are_read_off_the_events_with_the_numbers_a_search_gives(crossing):
    scene, cv, oracle = crossing
    onsets = collision_onsets(cv)
    assert onsets.shape == (1, 3) and onsets[0].tolist()[:2] == [0, 1]
    assert onsets[0, 2] == next(e.step for e in cv.events if e.kind is EventKind.COLLISION) - cv.current_index
    area = scene_drivable_area(scene)
    paths = (path_ahead(scene, scene.influencer), path_ahead(scene, scene.reactor))
    for result in (cv, oracle):
        read = rollout_compliance(result, paths, area)
        assert read.as_dict() == _searched(result, paths, area).as_dict()
        assert read.pet.as_dict() == rollout_pet(result, paths).as_dict()
    assert rollout_compliance(cv).collided and rollout_compliance(cv).pair_collision
    assert not rollout_compliance(oracle).collided


def test_bad_collision_onsets_name_the_row(crossing):
    _, cv, _ = crossing
    t = closed_loop_tracks(cv)
    args = (Boxes(t.xy_m, t.heading_rad, t.length_m, t.width_m), t.velocity_mps, t.valid, cv.dt_s, (0, 1))
    with pytest.raises(ScenarioError, match=r"collision_onsets: row 1 is \[1, 0, 2\]"):
        compliance_summary(*args, collision_onsets=np.array([[0, 1, 3], [1, 0, 2]]))
    with pytest.raises(ScenarioError, match="collision_onsets: expected shape"):
        compliance_summary(*args, collision_onsets=np.zeros((2, 2), np.int64))


def test_paths_come_from_the_scene_once_and_a_handed_on_pet_changes_nothing(crossing):
    scene, cv, oracle = crossing
    area = scene_drivable_area(scene)
    scoring = SceneScoring.of(scene, area)
    ci = scene.current_index
    for agent, path in zip((scene.influencer, scene.reactor), scoring.paths_xy_m):
        assert np.hypot(*(path[0] - scene.history.xy_m[agent, ci])) < 10.0  # starts about where the agent is now
    fresh = score_rollout(scene, cv, oracle, area).as_dict()
    handed_on = scoring.score(cv, oracle, compliance=scoring.compliance(cv),
                              reference_pet=scoring.compliance(oracle).pet).as_dict()
    assert handed_on == fresh
    # the fidelity's reference PET is the reference's own
    t = closed_loop_tracks(oracle)
    i, r = oracle.influencer, oracle.reactor
    pet = post_encroachment(Boxes(t.xy_m[i], t.heading_rad[i], float(t.length_m[i]), float(t.width_m[i])), t.valid[i],
                            Boxes(t.xy_m[r], t.heading_rad[r], float(t.length_m[r]), float(t.width_m[r])), t.valid[r],
                            oracle.dt_s, path_a_xy_m=scoring.paths_xy_m[0], path_b_xy_m=scoring.paths_xy_m[1])
    assert scoring.pet(oracle).as_dict() == pet.as_dict()
    assert score_rollout(scene, oracle, oracle, area).fidelity.ade_m == 0.0


def test_the_rollout_command_scores_against_the_oracle_and_merges_its_events(crossing):
    scene, cv, _ = crossing
    assert reference_kind(scene) is PolicyKind.ORACLE
    run = rollout_with_reference(scene, PolicyKind.CV, RolloutConfig(horizon_steps=60))
    np.testing.assert_array_equal(run.result.tracks.x_m, cv.tracks.x_m)
    assert set(run.runs) == {"cv", "oracle"} and run.reference_kind is PolicyKind.ORACLE
    assert run.score.reactor_collided and run.score.fidelity is not None
    timeline = run.timeline()
    assert [step for step, _, _ in timeline] == sorted(step for step, _, _ in timeline)
    assert ("collision" in {kind for _, kind, _ in timeline}) and run.shown_events == list(cv.events)
    alone = rollout_with_reference(scene, PolicyKind.ORACLE, RolloutConfig(horizon_steps=20))
    assert alone.reference is alone.result and set(alone.runs) == {"oracle"}
