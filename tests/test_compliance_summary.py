"""The scene-compliance metrics (m2i_sim.metrics.compliance) on bad and partly invalid input, and the
one-rollout summary (`compliance_summary`), on the scenes of test_compliance_metrics.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError
from m2i_sim.metrics.compliance import (
    Boxes,
    ComplianceSummary,
    compliance_summary,
    drivable_area,
    kinematics,
    min_gap_m,
    off_road,
    overlaps,
    post_encroachment,
    progress_m,
    time_to_collision_s,
)

from test_compliance_metrics import (ALL, EAST, HEADING_EAST, HEADING_NORTH, SQRT2, north,  # noqa: E402
                                     pet_east_north, random_rollout)
from test_compliance_road_dynamics import LANE  # noqa: E402


# ------------------------------------------------------------------------------------------------
# Invalid entries never reach a result


def test_invalid_entries_do_not_change_results() -> None:
    xy, heading, velocity, length, width, valid = random_rollout(2)
    length[3] = np.nan  # agent 3 is never valid: its size is not needed
    valid[3] = False
    dirty = [a.copy() for a in (xy, heading, velocity)]
    for arr in dirty:
        arr[~valid] = np.nan
    garbage = [a.copy() for a in (xy, heading, velocity)]
    for arr in garbage:
        arr[~valid] = 1e6 * np.random.default_rng(0).random(arr[~valid].shape)
    dxy, dheading, dvelocity = dirty
    gxy, gheading, gvelocity = garbage
    np.testing.assert_array_equal(overlaps(dxy, dheading, length, width, valid),
                                  overlaps(gxy, gheading, length, width, valid))
    np.testing.assert_array_equal(min_gap_m(dxy, dheading, length, width, valid),
                                  min_gap_m(gxy, gheading, length, width, valid))
    np.testing.assert_array_equal(time_to_collision_s(dxy, dheading, dvelocity, length, width, valid),
                                  time_to_collision_s(gxy, gheading, gvelocity, length, width, valid))
    np.testing.assert_array_equal(off_road(dxy, dheading, length, width, valid, LANE),
                                  off_road(gxy, gheading, length, width, valid, LANE))
    assert (compliance_summary(Boxes(dxy, dheading, length, width), dvelocity, valid, 0.1, (0, 1), LANE).as_dict()
            == compliance_summary(Boxes(gxy, gheading, length, width), gvelocity, valid, 0.1, (0, 1), LANE).as_dict())
    assert np.isinf(min_gap_m(dxy, dheading, length, width, valid)[3]).all()


# ------------------------------------------------------------------------------------------------
# Bad input names the argument


def good_tracks() -> dict[str, np.ndarray]:
    xy, heading, velocity, length, width, valid = random_rollout(3, n_agents=3, n_steps=5)
    return {"xy_m": xy, "heading_rad": heading, "velocity_mps": velocity, "length_m": length, "width_m": width,
            "valid": valid}


def broken(name: str, how: str) -> dict[str, np.ndarray]:
    tracks = good_tracks()
    value = tracks[name]
    if how == "shape":
        tracks[name] = value[..., :-1] if value.ndim > 1 else value[:-1]
    elif how == "nan":
        value = value.astype(float).copy()
        index = np.argwhere(tracks["valid"])[0]
        value[tuple(index)[: value.ndim]] = np.nan
        tracks[name] = value
    elif how == "dtype":
        tracks[name] = value.astype(int)
    elif how == "ndim":
        tracks[name] = value[0]
    elif how == "negative":
        tracks[name] = -value
    return tracks


@pytest.mark.parametrize(("name", "how"), [
    ("xy_m", "shape"), ("xy_m", "nan"), ("heading_rad", "shape"), ("heading_rad", "nan"),
    ("velocity_mps", "shape"), ("velocity_mps", "nan"), ("length_m", "shape"), ("length_m", "nan"),
    ("width_m", "negative"), ("valid", "dtype"), ("valid", "ndim"),
])
def test_bad_tracks_raise_naming_the_argument(name: str, how: str) -> None:
    tracks = broken(name, how)
    with pytest.raises(ScenarioError, match=f"^{name}"):
        time_to_collision_s(**tracks)
    if name != "velocity_mps":
        tracks.pop("velocity_mps")
        with pytest.raises(ScenarioError, match=f"^{name}"):
            overlaps(**tracks)


def test_other_bad_arguments_raise_naming_them() -> None:
    t = good_tracks()
    boxes = Boxes(t["xy_m"], t["heading_rad"], t["length_m"], t["width_m"])
    with pytest.raises(ScenarioError, match="^horizon_s"):
        time_to_collision_s(**t, horizon_s=0.0)
    with pytest.raises(ScenarioError, match="^dt_s"):
        kinematics(t["xy_m"], t["valid"], -0.1)
    with pytest.raises(ScenarioError, match="^pair"):
        compliance_summary(boxes, t["velocity_mps"], t["valid"], dt_s=0.1, pair=(0, 0))
    with pytest.raises(ScenarioError, match=r"^pair\[1\]"):
        compliance_summary(boxes, t["velocity_mps"], t["valid"], dt_s=0.1, pair=(0, 7))
    with pytest.raises(ScenarioError, match="^area"):
        off_road(t["xy_m"], t["heading_rad"], t["length_m"], t["width_m"], t["valid"], area=[1, 2])
    with pytest.raises(ScenarioError, match="^route_xy_m"):
        progress_m(np.zeros((3, 2)), np.ones(3, bool), np.zeros((1, 2)))
    with pytest.raises(ScenarioError, match=r"^lane_centres_m\[1\]"):
        drivable_area([np.zeros((2, 2)), np.zeros((2, 3))], 1.0)
    with pytest.raises(ScenarioError, match="^half_width_m"):
        drivable_area([np.zeros((2, 2))], [1.0, 2.0])
    with pytest.raises(ScenarioError, match="^xy_b_m"):
        post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, Boxes(EAST[:-1], HEADING_EAST, 4.0, 2.0), ALL, 0.1)
    with pytest.raises(ScenarioError, match="^width_a_m"):
        post_encroachment(Boxes(EAST, HEADING_EAST, 4.0, 0.0), ALL, Boxes(EAST, HEADING_EAST, 4.0, 2.0), ALL, 0.1)
    with pytest.raises(ScenarioError, match="^path_b_xy_m"):
        pet_east_north(north(-30.0), path_b_xy_m=np.zeros((1, 2)))


# ------------------------------------------------------------------------------------------------
# Summary


def crossing_scene(reactor_y0: float) -> tuple[np.ndarray, ...]:
    """Influencer 0 east, reactor 1 north from reactor_y0, agent 2 parked 1 m beside agent 3 (far away)."""
    xy = np.zeros((4, 41, 2))
    xy[0], xy[1] = EAST, north(reactor_y0)
    xy[2] = [50.0, 50.0]
    xy[3] = [50.0, 51.5]  # overlaps agent 2 (widths 2): one colliding pair that is not the reactor's
    heading = np.stack([HEADING_EAST, HEADING_NORTH, np.zeros(41), np.zeros(41)])
    velocity = np.zeros((4, 41, 2))
    velocity[0, :, 0] = 10.0
    velocity[1, :, 1] = 10.0
    return xy, heading, velocity, np.full(4, 4.0), np.full(4, 2.0), np.ones((4, 41), bool)


def test_summary_of_a_reactor_that_passes_behind() -> None:
    xy, heading, velocity, length, width, valid = crossing_scene(-30.0)
    summary = compliance_summary(Boxes(xy, heading, length, width), velocity, valid, 0.1, (0, 1))
    assert isinstance(summary, ComplianceSummary)
    assert (summary.influencer, summary.reactor) == (0, 1)
    assert not summary.collided and not summary.pair_collision and math.isnan(summary.first_collision_s)
    assert summary.num_colliding_pairs == 1  # agents 2 and 3
    assert summary.passed_first == 0 and summary.pet_s == pytest.approx(0.6)
    # At step k, a spans x in (-22 + k, -18 + k), |y| < 1 and b |x| < 1, y in (-32 + k, -28 + k): the
    # gap is hypot(max(0, k - 23, 17 - k), max(0, 27 - k, k - 33)), smallest at k = 25: hypot(2, 2).
    assert summary.min_gap_m == pytest.approx(2 * SQRT2)
    # Projected from step k, the x-gap closes during ((17 - k) / 10, (23 - k) / 10) s and the y-gap
    # during ((27 - k) / 10, (33 - k) / 10) s: never together.
    assert summary.min_ttc_s == math.inf
    assert summary.reactor_off_road_steps is None
    assert summary.reactor_max_accel_mps2 == pytest.approx(0.0, abs=1e-9)
    assert summary.reactor_accel_ok and summary.reactor_curvature_ok
    as_dict = summary.as_dict()
    assert as_dict["first_collision_s"] is None and as_dict["min_ttc_s"] is None
    json.dumps(as_dict, allow_nan=False)


def test_summary_of_a_collision() -> None:
    xy, heading, velocity, length, width, valid = crossing_scene(-22.0)  # b enters at 2.0 s, a there until 2.2 s
    area = drivable_area([np.array([[-30.0, 0.0], [30.0, 0.0]]), np.array([[0.0, -40.0], [0.0, 30.0]])], 2.0)
    summary = compliance_summary(Boxes(xy, heading, length, width), velocity, valid, 0.1, (0, 1), area)
    assert summary.collided and summary.pair_collision
    # a's x-extent (-22 + k, -18 + k) meets |x| < 1 for k in 18..22, b's y-extent (-24 + k, -20 + k)
    # meets |y| < 1 for k in 20..24: overlapping at steps 20..22.
    hits = overlaps(xy, heading, length, width, valid)[0, 1]
    np.testing.assert_array_equal(np.flatnonzero(hits), [20, 21, 22])
    assert summary.first_collision_s == pytest.approx(2.0)
    assert summary.min_gap_m == 0.0
    assert summary.min_ttc_s == 0.0
    # From step 0: x-gap |20 - 10 t| < 3 for t in (1.7, 2.3), y-gap |-22 + 10 t| < 3 for (1.9, 2.5).
    assert time_to_collision_s(xy, heading, velocity, length, width, valid)[0, 1, 0] == pytest.approx(1.9)
    assert summary.passed_first == 0 and summary.pet_s == pytest.approx(-0.2)
    assert summary.num_colliding_pairs == 2
    assert summary.reactor_off_road_steps == 0
