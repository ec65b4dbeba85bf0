"""Hand-computed checks of the M2I relation heuristic and of relation graphs."""

from __future__ import annotations

import numpy as np
import pytest

from m2i_sim.errors import ScenarioError
from m2i_sim.scenario.relation_labels import (LABEL_MARGIN_M, ClosestApproach, closest_approach,
                                              label_pair, label_threshold_m, relation_graph)
from m2i_sim.scenario.types import CURRENT_INDEX, NUM_STEPS, Relation, Tracks

STEPS = np.arange(NUM_STEPS)
FAR = 1000.0  # metres: "out of the way" position


def make_tracks(xy: np.ndarray, valid: np.ndarray | None = None, width_m: float = 2.0) -> Tracks:
    """Tracks from (A, T, 2) positions; everything else filler."""
    num_agents, num_steps = xy.shape[:2]
    zeros = np.zeros((num_agents, num_steps))
    return Tracks(
        x_m=xy[..., 0].astype(np.float64), y_m=xy[..., 1].astype(np.float64), heading_rad=zeros,
        vx_mps=zeros, vy_mps=zeros,
        valid=np.ones((num_agents, num_steps), bool) if valid is None else valid,
        length_m=np.full(num_agents, 4.5), width_m=np.full(num_agents, width_m),
        agent_type=np.ones(num_agents, np.int64), track_id=np.arange(num_agents),
    )


def along_x(arrive_step: int, y_m: float = 0.0) -> np.ndarray:
    """(T, 2) track at 10 m/s (1 m per step) along +x, at x = 0 at `arrive_step`."""
    return np.stack([(STEPS - arrive_step).astype(float), np.full(NUM_STEPS, y_m)], axis=-1)


def along_y(arrive_step: int) -> np.ndarray:
    """(T, 2) track at 1 m per step along +y, at the origin at `arrive_step`."""
    return np.stack([np.zeros(NUM_STEPS), (STEPS - arrive_step).astype(float)], axis=-1)


def test_threshold_is_half_widths_plus_margin() -> None:
    assert LABEL_MARGIN_M == 0.5
    assert label_threshold_m(2.0, 2.0) == pytest.approx(2.5)
    assert label_threshold_m(1.0, 0.6) == pytest.approx(1.3)


@pytest.mark.parametrize(
    ("arrive_0", "arrive_1", "expected"),
    [
        (30, 40, Relation(0, 1)),  # agent 0 reaches the crossing 1 s earlier: it influences
        (45, 25, Relation(1, 0)),  # agent 1 is there 2 s earlier: agent 0 yields
        (30, 30, Relation.none()),  # same step: no order
    ],
)
def test_crossing_tracks(arrive_0: int, arrive_1: int, expected: Relation) -> None:
    tracks = make_tracks(np.stack([along_x(arrive_0), along_y(arrive_1)]))
    assert label_pair(tracks, 0, 1, CURRENT_INDEX) == expected
    # The ordered pair seen the other way round gives the same relation.
    assert label_pair(tracks, 1, 0, CURRENT_INDEX) == expected


def test_crossing_closest_approach_steps() -> None:
    approach = closest_approach(along_x(30), np.ones(NUM_STEPS, bool), along_y(40), np.ones(NUM_STEPS, bool))
    assert approach == ClosestApproach(0.0, 30, 40)
    assert approach.found


def test_closest_approach_ties_take_first_row_major() -> None:
    xy1 = np.array([[5.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    xy2 = np.array([[9.0, 9.0], [1.0, 0.0], [1.0, 0.0]])
    approach = closest_approach(xy1, np.ones(3, bool), xy2, np.ones(3, bool))
    assert (approach.step_1, approach.step_2) == (1, 1)
    assert approach.distance_m == pytest.approx(1.0)


def test_closest_approach_without_valid_pair() -> None:
    xy = np.zeros((4, 2))
    approach = closest_approach(xy, np.zeros(4, bool), xy, np.ones(4, bool))
    assert approach == ClosestApproach.none()
    assert not approach.found and approach.distance_m == np.inf


def test_closest_approach_checks_shapes() -> None:
    with pytest.raises(ScenarioError, match="valid2"):
        closest_approach(np.zeros((4, 2)), np.ones(4, bool), np.zeros((4, 2)), np.ones(3, bool))


@pytest.mark.parametrize(
    ("gap_m", "expected"),
    [
        (2.4, Relation(0, 1)),  # within 2.5 m: the leader (agent 0, 5 m ahead) influences
        (2.5, Relation(0, 1)),  # exactly at the threshold still counts
        (4.0, Relation.none()),  # adjacent lanes 4 m apart, 2 m wide cars
    ],
)
def test_parallel_lanes(gap_m: float, expected: Relation) -> None:
    leader = along_x(30)
    follower = along_x(35, y_m=gap_m)  # 5 m (5 steps) behind on a lane `gap_m` to the left
    tracks = make_tracks(np.stack([leader, follower]), width_m=2.0)
    assert label_pair(tracks, 0, 1, CURRENT_INDEX) == expected


def test_agent_without_valid_future_is_none() -> None:
    valid = np.ones((2, NUM_STEPS), bool)
    valid[1, CURRENT_INDEX + 1 :] = False
    tracks = make_tracks(np.stack([along_x(30), along_y(40)]), valid)
    assert label_pair(tracks, 0, 1, CURRENT_INDEX) == Relation.none()


def test_history_is_ignored() -> None:
    # Agent 1 sits on agent 0's path during the history only, then leaves far away.
    xy1 = np.full((NUM_STEPS, 2), FAR)
    xy1[: CURRENT_INDEX + 1] = along_x(30)[40]
    tracks = make_tracks(np.stack([along_x(30), xy1]))
    assert label_pair(tracks, 0, 1, CURRENT_INDEX) == Relation.none()


@pytest.mark.parametrize("masked", [True, False])
def test_invalid_steps_are_masked(masked: bool) -> None:
    # Agent 1 crosses at step 40, after agent 0 (step 30): agent 0 influences. Agent 1's step 15
    # holds filler at the crossing point, which would make agent 1 arrive first if it counted.
    xy = np.stack([along_x(30), along_y(40)])
    xy[1, 15] = 0.0
    valid = np.ones((2, NUM_STEPS), bool)
    valid[1, 15] = not masked
    tracks = make_tracks(xy, valid)
    expected = Relation(0, 1) if masked else Relation(1, 0)
    assert label_pair(tracks, 0, 1, CURRENT_INDEX) == expected


def visits(home: tuple[float, float], stops: dict[int, tuple[float, float]]) -> np.ndarray:
    """(T, 2) track parked at `home` except at the given steps, where it is at the given point."""
    xy = np.tile(np.asarray(home, float), (NUM_STEPS, 1))
    for step, point in stops.items():
        xy[step] = point
    return xy


def test_three_cycle_is_broken_at_the_weakest_edge() -> None:
    # a = 2, b = 0, c = 1. Meeting points far from every parking spot.
    m_ab, m_bc, m_ca = (0.0, 0.0), (100.0, 100.0), (-100.0, 100.0)
    a = visits((FAR, 0.0), {20: m_ab, 52: m_ca})  # a before b at m_ab: a -> b, 0.5 s
    b = visits((0.0, FAR), {25: m_ab, 30: m_bc})  # b before c at m_bc: b -> c, 1.0 s
    c = visits((-FAR, -FAR), {40: m_bc, 50: m_ca})  # c before a at m_ca: c -> a, 0.2 s
    tracks = make_tracks(np.stack([b, c, a]))
    assert label_pair(tracks, 2, 0, CURRENT_INDEX) == Relation(2, 0)
    assert label_pair(tracks, 0, 1, CURRENT_INDEX) == Relation(0, 1)
    assert label_pair(tracks, 1, 2, CURRENT_INDEX) == Relation(1, 2)

    graph = relation_graph(tracks, CURRENT_INDEX)
    assert graph.dropped.tolist() == [[1, 2]]
    assert graph.edges.tolist() == [[0, 1], [2, 0]]
    np.testing.assert_allclose(graph.confidence, [1.0, 0.5])
    assert graph.order.tolist() == [2, 0, 1]
    assert graph.reactors_of(2) == [0] and graph.influencers_of(1) == [0]


def test_chain_is_sorted_topologically() -> None:
    # 1 -> 2 -> 0; agent 3 unrelated; agent 4 not valid at the current step.
    chain_a = visits((FAR, 0.0), {20: (0.0, 0.0)})
    chain_b = visits((0.0, FAR), {25: (0.0, 0.0), 30: (50.0, 50.0)})
    chain_c = visits((-FAR, -FAR), {35: (50.0, 50.0)})
    loner = visits((-FAR, FAR), {})
    absent = along_x(30)
    valid = np.ones((5, NUM_STEPS), bool)
    valid[4, : CURRENT_INDEX + 1] = False
    tracks = make_tracks(np.stack([chain_c, chain_a, chain_b, loner, absent]), valid)

    graph = relation_graph(tracks, CURRENT_INDEX)
    assert graph.agents.tolist() == [0, 1, 2, 3]
    assert graph.edges.tolist() == [[1, 2], [2, 0]]
    assert graph.dropped.shape == (0, 2)
    assert graph.order.tolist() == [1, 2, 0, 3]

    # Asked for explicitly, agent 4 counts: it passes the origin at step 30, after 1 (20) and 2 (25).
    with_absent = relation_graph(tracks, CURRENT_INDEX, agents=[4, 1, 2])
    assert with_absent.agents.tolist() == [1, 2, 4]
    assert with_absent.edges.tolist() == [[1, 2], [1, 4], [2, 4]]
    np.testing.assert_allclose(with_absent.confidence, [0.5, 1.0, 0.5])
    assert with_absent.order.tolist() == [1, 2, 4]


def test_empty_and_single_agent_graphs() -> None:
    tracks = make_tracks(np.stack([along_x(30), along_y(40)]))
    single = relation_graph(tracks, CURRENT_INDEX, agents=[1])
    assert single.edges.shape == (0, 2) and single.order.tolist() == [1]
    empty = relation_graph(tracks, CURRENT_INDEX, agents=[])
    assert empty.edges.shape == (0, 2) and empty.order.tolist() == []


def test_bad_indices_raise() -> None:
    tracks = make_tracks(np.stack([along_x(30), along_y(40)]))
    with pytest.raises(ScenarioError, match="second"):
        label_pair(tracks, 0, 5, CURRENT_INDEX)
    with pytest.raises(ScenarioError, match="current_index"):
        label_pair(tracks, 0, 1, NUM_STEPS)
    with pytest.raises(ScenarioError, match="agents"):
        relation_graph(tracks, CURRENT_INDEX, agents=[0, 7])
