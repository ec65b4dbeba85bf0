"""The Scenario data model rejects malformed input with a ScenarioError naming the field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError
from m2i_sim.scenario.types import (AGENT_FIELDS, STATE_FIELDS, AgentType, Relation, RelationLabel, RoadMap,
                                    RoadType, Scenario, Tracks)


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


def test_the_state_fields_are_named_once():
    assert tuple(f.name for f in dataclasses.fields(Tracks)) == STATE_FIELDS + AGENT_FIELDS


def _assert_view_of(view: Tracks, parent: Tracks, cut: slice) -> None:
    """`view` holds parent's steps `cut` of every state field as views (no copy), and its agent fields."""
    assert type(view) is Tracks
    for name in STATE_FIELDS:
        mine, theirs = getattr(view, name), getattr(parent, name)
        assert np.shares_memory(mine, theirs), name
        np.testing.assert_array_equal(mine, theirs[:, cut], err_msg=name)
    for name in AGENT_FIELDS:
        assert getattr(view, name) is getattr(parent, name), name


def test_upto_window_and_since_are_views_of_the_same_buffers():
    tracks = make_tracks(num_agents=3, num_steps=20)
    _assert_view_of(tracks.upto(7), tracks, slice(0, 8))
    _assert_view_of(tracks.upto(19), tracks, slice(0, 20))
    _assert_view_of(tracks.window(5), tracks, slice(15, 20))
    _assert_view_of(tracks.window(50), tracks, slice(0, 20))  # fewer steps than asked: all of them
    _assert_view_of(tracks.since(12), tracks, slice(12, 20))
    assert tracks.upto(7).num_steps == 8 and tracks.window(5).num_agents == 3


def test_a_view_of_a_view_is_a_view_of_the_parent():
    tracks = make_tracks(num_agents=2, num_steps=30)
    window = tracks.upto(14).window(11)  # what the closed loop hands the feature builder at step 14
    _assert_view_of(window, tracks, slice(4, 15))
    _assert_view_of(tracks.since(10).upto(5), tracks, slice(10, 16))
    # live: a write into the parent's buffers shows in every view of them
    tracks.x_m[1, 14] = 123.0
    assert window.x_m[1, -1] == 123.0


def test_views_skip_validation_and_bad_cuts_are_named():
    tracks = make_tracks(num_agents=2, num_steps=10)
    tracks.x_m[0, 3] = np.nan  # a buffer written after validation: views do not check it again
    assert np.isnan(tracks.upto(5).x_m[0, 3])
    with pytest.raises(ScenarioError, match="Tracks.upto: step"):
        tracks.upto(-1)
    with pytest.raises(ScenarioError, match="Tracks.window: num_steps"):
        tracks.window(0)
    with pytest.raises(ScenarioError, match="Tracks.since: step"):
        tracks.since(-2)


def test_xy_velocity_and_speed():
    tracks = make_tracks(num_agents=2, num_steps=4)
    assert tracks.xy_m.shape == (2, 4, 2) and tracks.velocity_mps.shape == (2, 4, 2)
    np.testing.assert_array_equal(tracks.xy_m[..., 1], tracks.y_m)
    np.testing.assert_array_equal(tracks.speed_mps, np.ones((2, 4)))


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
