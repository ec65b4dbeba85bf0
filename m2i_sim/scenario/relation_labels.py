"""Relation labels from future tracks: the M2I closest-approach heuristic, and relation graphs.

For two agents, over their FUTURE steps only (indices > current_index) where each is valid,

    d = min over (t1, t2) of ||xy1(t1) - xy2(t2)||,

with no requirement that t1 == t2: the two agents may pass the same spot seconds apart.
If d exceeds eps_d = 0.5 * (width_1 + width_2) + LABEL_MARGIN_M the pair is NONE. Otherwise the
agent that reaches the closest point later yields: at the argmin (t1*, t2*), t1* > t2* makes agent 1
the reactor and agent 2 the influencer, t1* < t2* the reverse.

Conventions this module fixes (the paper leaves them open):
  * t1* == t2* (both there at the same step) gives NONE: there is no arrival order to learn.
  * Ties in the minimum are broken by taking the first pair in row-major (t1, t2) order, i.e. the
    earliest t1, then the earliest t2 (numpy's `argmin` on the flattened (T1, T2) matrix).
  * An agent without a valid future step gives NONE.
  * The confidence of a labelled pair is its arrival-time margin |t1* - t2*| * dt_s, seconds.

For more than two agents the pairwise edges (influencer -> reactor) may contain cycles, which
M2I's chained marginal/conditional prediction cannot use. `relation_graph` breaks every cycle by
dropping its least confident edge, repeating until the graph is acyclic, then sorts the agents
topologically.
"""

from __future__ import annotations

import dataclasses
import heapq
from collections.abc import Sequence

import numpy as np

from m2i_sim.arrays import check_array
from m2i_sim.errors import ScenarioError
from m2i_sim.scenario.types import DT_S, Relation, Tracks

LABEL_MARGIN_M = 0.5
"""Extra distance, metres, added to the half-widths sum: boxes whose centres pass within
0.5 * (w1 + w2) + 0.5 m of each other count as interacting. Absorbs small lateral offsets of
boxes that would touch at their corners, without labelling cars in adjacent lanes (3.5-4 m
apart for 2 m wide cars) as interacting."""

_PAIR_CHUNK = 256  # pairs per vectorised batch in `relation_graph`: 256 x 80 x 80 float64 = 13 MB


@dataclasses.dataclass(frozen=True)
class ClosestApproach:
    """Where two tracks come closest.

    Attributes:
      distance_m: the minimum distance, metres; +inf when no valid pair of steps exists.
      step_1:     index into agent 1's given arrays of its step at the minimum, or -1 (none).
      step_2:     the same for agent 2.
    """

    distance_m: float
    step_1: int
    step_2: int

    @staticmethod
    def none() -> ClosestApproach:
        """No valid pair of steps."""
        return ClosestApproach(float("inf"), -1, -1)

    @property
    def found(self) -> bool:
        return self.step_1 >= 0


def _closest_batch(xy1: np.ndarray, valid1: np.ndarray, xy2: np.ndarray,
                   valid2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest approach of B pairs of tracks at once.

    Args:
      xy1: (B, T1, 2) positions, metres; valid1: (B, T1) bool.
      xy2: (B, T2, 2) positions, metres; valid2: (B, T2) bool.
    Returns:
      distance_m (B,) float (inf where no valid pair), step_1 (B,) int, step_2 (B,) int (-1 there).
    """
    diff = xy1[:, :, None, :] - xy2[:, None, :, :]  # (B, T1, T2, 2)
    dist = np.hypot(diff[..., 0], diff[..., 1])  # (B, T1, T2)
    dist = np.where(valid1[:, :, None] & valid2[:, None, :], dist, np.inf)
    num_steps_2 = dist.shape[2]
    if dist.shape[1] == 0 or num_steps_2 == 0:
        batch = dist.shape[0]
        return np.full(batch, np.inf), np.full(batch, -1, np.int64), np.full(batch, -1, np.int64)
    flat = dist.reshape(dist.shape[0], -1)  # (B, T1 * T2), row-major in (t1, t2)
    best = np.argmin(flat, axis=1)  # first minimum in row-major order
    distance = flat[np.arange(flat.shape[0]), best]
    found = np.isfinite(distance)
    step_1 = np.where(found, best // num_steps_2, -1).astype(np.int64)
    step_2 = np.where(found, best % num_steps_2, -1).astype(np.int64)
    return distance, step_1, step_2


def closest_approach(xy1: np.ndarray, valid1: np.ndarray, xy2: np.ndarray,
                     valid2: np.ndarray) -> ClosestApproach:
    """Minimum distance between any valid step of track 1 and any valid step of track 2.

    Args:
      xy1: (T1, 2) positions of agent 1, metres; valid1: (T1,) bool mask.
      xy2: (T2, 2) positions of agent 2, metres; valid2: (T2,) bool mask.
    Returns:
      `ClosestApproach` with steps as indices into the given arrays (first minimum in row-major
      (t1, t2) order), or `ClosestApproach.none()` when either track has no valid step.
    """
    dims: dict[str, int] = {}
    xy1 = check_array("xy1", xy1, ("T1", 2), dtype=np.float64, dims=dims, finite=False, error=ScenarioError)
    valid1 = check_array("valid1", valid1, ("T1",), dtype=bool, dims=dims, error=ScenarioError)  # (T1,)
    xy2 = check_array("xy2", xy2, ("T2", 2), dtype=np.float64, dims=dims, finite=False, error=ScenarioError)
    valid2 = check_array("valid2", valid2, ("T2",), dtype=bool, dims=dims, error=ScenarioError)  # (T2,)
    distance, step_1, step_2 = _closest_batch(xy1[None], valid1[None], xy2[None], valid2[None])
    if step_1[0] < 0:
        return ClosestApproach.none()
    return ClosestApproach(float(distance[0]), int(step_1[0]), int(step_2[0]))


def label_threshold_m(width1_m: float, width2_m: float) -> float:
    """eps_d, metres: half the sum of the two box widths plus `LABEL_MARGIN_M`."""
    return 0.5 * (float(width1_m) + float(width2_m)) + LABEL_MARGIN_M


def _check_current_index(tracks: Tracks, current_index: int) -> None:
    if not 0 <= current_index < tracks.num_steps:
        raise ScenarioError(f"current_index: must be an index into the {tracks.num_steps} steps, got {current_index}")


def _check_agent(tracks: Tracks, field: str, index: int) -> None:
    if not 0 <= index < tracks.num_agents:
        raise ScenarioError(f"{field}: agent index {index} out of range for {tracks.num_agents} agents")


def _pair_relations(tracks: Tracks, current_index: int, pairs: np.ndarray,
                    dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Label many pairs at once.

    Args:
      pairs: (E, 2) int agent indices (first, second).
    Returns:
      edges (E, 2) int (influencer, reactor), both -1 for NONE; margin_s (E,) float,
      |t1* - t2*| * dt_s (0 for NONE).
    """
    future = slice(current_index + 1, None)
    xy = tracks.xy_m[:, future].astype(np.float64)  # (A, T_f, 2)
    valid = tracks.valid[:, future]  # (A, T_f)
    width = tracks.width_m.astype(np.float64)
    edges = np.full((len(pairs), 2), -1, np.int64)
    margin_s = np.zeros(len(pairs))
    for start in range(0, len(pairs), _PAIR_CHUNK):
        chunk = pairs[start : start + _PAIR_CHUNK]
        first, second = chunk[:, 0], chunk[:, 1]
        distance, step_1, step_2 = _closest_batch(xy[first], valid[first], xy[second], valid[second])
        threshold = 0.5 * (width[first] + width[second]) + LABEL_MARGIN_M
        labelled = (step_1 >= 0) & (distance <= threshold) & (step_1 != step_2)
        first_later = step_1 > step_2  # agent 1 arrives later: agent 1 yields
        influencer = np.where(first_later, second, first)
        reactor = np.where(first_later, first, second)
        rows = slice(start, start + len(chunk))
        edges[rows, 0] = np.where(labelled, influencer, -1)
        edges[rows, 1] = np.where(labelled, reactor, -1)
        margin_s[rows] = np.where(labelled, np.abs(step_1 - step_2) * dt_s, 0.0)
    return edges, margin_s


def label_pair(tracks: Tracks, first: int, second: int, current_index: int) -> Relation:
    """The heuristic relation of agents `first` and `second` over the future (> current_index).

    Returns:
      `Relation(influencer, reactor)` with indices into the scene's agents, or `Relation.none()`
      when the agents never come within `label_threshold_m`, arrive at the same step, or one of
      them has no valid future step.
    """
    _check_current_index(tracks, current_index)
    _check_agent(tracks, "first", first)
    _check_agent(tracks, "second", second)
    if first == second:
        raise ScenarioError(f"label_pair: first and second must differ, both are {first}")
    edges, _ = _pair_relations(tracks, current_index, np.array([[first, second]], np.int64), DT_S)
    influencer, reactor = edges[0].tolist()
    return Relation(influencer, reactor) if influencer >= 0 else Relation.none()


@dataclasses.dataclass(frozen=True, eq=False)
class RelationGraph:
    """An acyclic influence graph over some of a scene's agents.

    Attributes:
      agents:     (N,) int, the agents considered, ascending.
      edges:      (E, 2) int, (influencer, reactor) agent indices, sorted ascending; no cycles.
      confidence: (E,) float, arrival-time margin of each edge, seconds (> 0).
      order:      (N,) int, `agents` in a topological order: every influencer comes before its
                  reactors; among agents free to go next, the lowest index goes first.
      dropped:    (D, 2) int, edges removed to break cycles, in the order they were removed.
    """

    agents: np.ndarray
    edges: np.ndarray
    confidence: np.ndarray
    order: np.ndarray
    dropped: np.ndarray

    def __post_init__(self) -> None:
        if self.edges.ndim != 2 or self.edges.shape[1] != 2:
            raise ScenarioError(f"RelationGraph.edges: expected shape (E, 2), got {self.edges.shape}")
        if self.confidence.shape != self.edges.shape[:1]:
            raise ScenarioError(f"RelationGraph.confidence: expected shape {self.edges.shape[:1]}, got {self.confidence.shape}")
        if sorted(self.order.tolist()) != self.agents.tolist():
            raise ScenarioError("RelationGraph.order: must be a permutation of agents")
        position = {int(a): i for i, a in enumerate(self.order)}
        for influencer, reactor in self.edges.tolist():
            if position.get(influencer, -1) < 0 or position.get(reactor, -1) < 0:
                raise ScenarioError(f"RelationGraph.edges: edge ({influencer}, {reactor}) uses an agent outside agents")
            if position[influencer] > position[reactor]:
                raise ScenarioError(f"RelationGraph.order: {influencer} must come before its reactor {reactor}")

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    def reactors_of(self, agent: int) -> list[int]:
        """Agents that `agent` influences, ascending."""
        return sorted(int(r) for i, r in self.edges.tolist() if i == agent)

    def influencers_of(self, agent: int) -> list[int]:
        """Agents that influence `agent`, ascending."""
        return sorted(int(i) for i, r in self.edges.tolist() if r == agent)


def _find_cycle(nodes: Sequence[int], successors: dict[int, list[int]]) -> list[tuple[int, int]] | None:
    """The first cycle met by a depth-first search in ascending node order, as its edges; None if acyclic."""
    state: dict[int, int] = {}  # 1 = on the current path, 2 = finished
    for root in nodes:
        if state.get(root):
            continue
        path: list[int] = [root]
        stack = [iter(successors.get(root, []))]
        state[root] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                loop = path[path.index(nxt):] + [nxt]
                return list(zip(loop[:-1], loop[1:]))
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(successors.get(nxt, [])))
    return None


def _break_cycles(nodes: Sequence[int], edges: dict[tuple[int, int], float]) -> list[tuple[int, int]]:
    """Remove edges from `edges` (in place) until acyclic; returns the removed edges in order.

    Each round finds one cycle and drops its least confident edge; ties go to the smallest
    (influencer, reactor) pair.
    """
    dropped: list[tuple[int, int]] = []
    while True:
        successors: dict[int, list[int]] = {}
        for influencer, reactor in sorted(edges):
            successors.setdefault(influencer, []).append(reactor)
        cycle = _find_cycle(nodes, successors)
        if cycle is None:
            return dropped
        weakest = min(cycle, key=lambda edge: (edges[edge], edge))
        del edges[weakest]
        dropped.append(weakest)


def _topological_order(nodes: Sequence[int], edges: Sequence[tuple[int, int]]) -> list[int]:
    """Kahn's algorithm; among nodes whose influencers are all placed, the lowest index goes first."""
    indegree = {n: 0 for n in nodes}
    successors: dict[int, list[int]] = {n: [] for n in nodes}
    for influencer, reactor in edges:
        successors[influencer].append(reactor)
        indegree[reactor] += 1
    ready = [n for n in nodes if indegree[n] == 0]
    heapq.heapify(ready)
    order: list[int] = []
    while ready:
        node = heapq.heappop(ready)
        order.append(node)
        for reactor in successors[node]:
            indegree[reactor] -= 1
            if indegree[reactor] == 0:
                heapq.heappush(ready, reactor)
    return order


def relation_graph(tracks: Tracks, current_index: int, agents: Sequence[int] | None = None,
                   *, dt_s: float = DT_S) -> RelationGraph:
    """Label every pair among `agents` and make the result a DAG.

    Args:
      tracks: the scene's tracks.
      current_index: index of "now"; only later steps are used.
      agents: agent indices to consider; default: every agent valid at `current_index`.
      dt_s: step length, seconds, for the edge confidences (arrival-time margins).
    Returns:
      `RelationGraph`: cycles broken by repeatedly dropping a cycle's least confident edge, then
      the considered agents in topological order (ties by agent index).
    """
    _check_current_index(tracks, current_index)
    if agents is None:
        chosen = np.flatnonzero(tracks.valid[:, current_index]).astype(np.int64)
    else:
        chosen = np.unique(np.asarray(list(agents), np.int64))
        for agent in chosen.tolist():
            _check_agent(tracks, "agents", agent)
    first, second = np.triu_indices(len(chosen), k=1)
    pairs = np.stack([chosen[first], chosen[second]], axis=1).astype(np.int64)  # (E_all, 2)
    labelled, margin_s = _pair_relations(tracks, current_index, pairs, float(dt_s))
    keep = labelled[:, 0] >= 0
    edges = {(int(i), int(r)): float(c) for (i, r), c in zip(labelled[keep].tolist(), margin_s[keep].tolist())}
    return graph_from_edges(chosen.tolist(), edges)


def graph_from_edges(agents: Sequence[int], edges: dict[tuple[int, int], float]) -> RelationGraph:
    """A DAG from (influencer, reactor) -> confidence edges over `agents` (a labeler's, or a relation
    predictor's at run time): cycles broken by dropping each cycle's least confident edge, then the
    agents in topological order (ties by agent index)."""
    chosen = np.unique(np.asarray(list(agents), np.int64))
    nodes = chosen.tolist()
    for influencer, reactor in edges:
        if influencer not in nodes or reactor not in nodes or influencer == reactor:
            raise ScenarioError(f"edges: ({influencer}, {reactor}) is not an edge between two distinct agents of {nodes}")
    edges = dict(edges)
    dropped = _break_cycles(nodes, edges)
    kept = sorted(edges)
    return RelationGraph(
        agents=chosen,
        edges=np.asarray(kept, np.int64).reshape(-1, 2),
        confidence=np.asarray([edges[e] for e in kept], np.float64),
        order=np.asarray(_topological_order(nodes, kept), np.int64),
        dropped=np.asarray(dropped, np.int64).reshape(-1, 2),
    )
