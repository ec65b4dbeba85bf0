"""The Scenario data model rejects malformed input with a ScenarioError naming the field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError
from m2i_sim.scenario.types import (AgentType, Relation, RelationLabel, RoadMap, RoadType, Scenario,
                                    Tracks)


def make_tracks(num_agents: int = 3, num_steps: int = 91, **overrides) -> Tracks:
    rng = np.random.default_rng(0)
    fields = dict(
        x_m=rng.normal(size=(num_agents, num_steps)), y_m=rng.normal(size=(num_agents, num_steps)),
        heading_rad=np.zeros((num_agents, num_steps)), vx_mps=np.ones((num_agents, num_steps)),
        vy_mps=np.zeros((num_agents, num_steps)), valid=np.ones((num_agents, num_steps), bool),
        length_m=np.full(num_agents, 4.5), width_m=np.full(num_agents, 2.0),
        agent_type=np.full(num_agents, int(AgentType.VEHICLE)), track_id=np.arange(num_agents),
    )
    fields.update(overrides)
    return Tracks(**fields)


def make_scene(**overrides) -> Scenario:
    fields = dict(scenario_id="s", source="synthetic/intersection/1", tracks=make_tracks(),
                  road=RoadMap.from_polylines([np.zeros((3, 2)), np.ones((2, 2))], [RoadType.LANE_CENTER, RoadType.ROAD_EDGE]),
                  interacting=np.array([0, 2]), relation=Relation(2, 0))
    fields.update(overrides)
    return Scenario(**fields)


def test_valid_scene_and_as_dict_keys():
    scene = make_scene()
    d = scene.as_dict()
    for key in ("x", "y", "heading", "vx", "vy", "valid", "length", "width", "agent_type", "track_id",
                "dt_s", "current_index", "interacting", "influencer", "reactor"):
        assert key in d
    assert d["x"].shape == (3, 91) and d["valid"].dtype == bool
    assert (d["influencer"], d["reactor"]) == (2, 0)
    assert scene.relation_label is RelationLabel.SECOND_INFLUENCES
    assert scene.family == "intersection"
    none = make_scene(relation=Relation.none()).as_dict()
    assert (none["influencer"], none["reactor"]) == (-1, -1)


@pytest.mark.parametrize("field", ["x_m", "y_m", "heading_rad", "vx_mps", "vy_mps"])
def test_nan_in_tracks_names_the_field(field):
    value = np.zeros((3, 91))
    value[1, 5] = np.nan
    with pytest.raises(ScenarioError, match=f"Tracks.{field}.*non-finite.*\\(1, 5\\)"):
        make_tracks(**{field: value})


@pytest.mark.parametrize("field, value, message", [
    ("y_m", np.zeros((3, 90)), "Tracks.y_m: expected shape \\(3, 91\\)"),
    ("valid", np.ones((3, 91)), "Tracks.valid: expected dtype kind"),
    ("length_m", np.full(2, 4.5), "Tracks.length_m: expected shape \\(3,\\)"),
    ("width_m", np.array([2.0, 0.0, 2.0]), "Tracks.width_m: sizes must be positive"),
    ("track_id", np.array([1, 1, 2]), "Tracks.track_id: identifiers must be unique"),
    ("agent_type", np.array([1, 9, 1]), "Tracks.agent_type"),
    ("x_m", [[0.0]], "Tracks.x_m"),
])
def test_bad_track_fields(field, value, message):
    with pytest.raises(ScenarioError, match=message):
        make_tracks(**{field: value})


@pytest.mark.parametrize("overrides, message", [
    (dict(interacting=np.array([0, 0])), "Scenario.interacting"),
    (dict(interacting=np.array([0, 3])), "Scenario.interacting"),
    (dict(interacting=np.array([0, 1, 2])), "Scenario.interacting"),
    (dict(relation=Relation(1, 0)), "Scenario.relation"),
    (dict(current_index=91), "Scenario.current_index"),
    (dict(dt_s=float("nan")), "Scenario.dt_s"),
    (dict(tracks_to_predict=np.array([5])), "Scenario.tracks_to_predict"),
])
def test_bad_scene_fields(overrides, message):
    with pytest.raises(ScenarioError, match=message):
        make_scene(**overrides)


def test_bad_road_map():
    with pytest.raises(ScenarioError, match="RoadMap.points_m.*non-finite"):
        RoadMap.from_polylines([np.array([[0.0, np.inf], [1.0, 1.0]])], [RoadType.LANE_CENTER])
    with pytest.raises(ScenarioError, match="RoadMap.polyline_type"):
        RoadMap.from_polylines([np.zeros((2, 2))], [RoadType.LANE_CENTER, RoadType.ROAD_EDGE])
    road = RoadMap.from_polylines([np.zeros((2, 2))], [RoadType.LANE_CENTER])
    with pytest.raises(ScenarioError, match="RoadMap.polyline_start"):
        dataclasses.replace(road, polyline_start=np.array([0, 3]))


def test_relation_invariants():
    with pytest.raises(ScenarioError):
        Relation(1, -1)
    with pytest.raises(ScenarioError):
        Relation(2, 2)
    assert Relation.from_label(RelationLabel.FIRST_INFLUENCES, 4, 7) == Relation(4, 7)
    assert Relation(7, 4).label_for(4, 7) is RelationLabel.SECOND_INFLUENCES
    assert Relation.from_label(RelationLabel.NONE, 4, 7).is_none
