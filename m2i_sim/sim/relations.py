"""The influence DAG at run time: the relation predictor over every nearby pair, made acyclic.

Each unordered pair of valid agents closer than a radius is asked once (ordered by index); a
predicted influence becomes an edge whose confidence is the predicted label's probability, NONE
adds nothing, and cycles are broken by dropping each cycle's least confident edge (the
Foundation labeler's cycle breaking, `graph_from_edges`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.features import window_from_states
from m2i_sim.policies.types import Observation, SceneContext
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.scenario.relation_labels import RelationGraph, graph_from_edges
from m2i_sim.scenario.types import RelationLabel


def predicted_graph(predictor: M2IPredictor, obs: Observation, context: SceneContext,
                    radius_m: float) -> RelationGraph:
    """The relation predictor's DAG over the agents valid now (one batched relation forward)."""
    now_valid = obs.tracks.valid[:, -1]
    agents = np.flatnonzero(now_valid)
    x, y = obs.tracks.x_m[:, -1], obs.tracks.y_m[:, -1]
    pairs = [(int(a), int(b)) for i, a in enumerate(agents) for b in agents[i + 1:]
             if np.hypot(x[a] - x[b], y[a] - y[b]) <= radius_m]
    if not pairs:
        return graph_from_edges(agents.tolist(), {})
    base = window_from_states(obs.tracks, context.road, interacting=pairs[0], dt_s=context.dt_s)
    items = [(dataclasses.replace(base, interacting=np.array(pair, np.int64)), pair) for pair in pairs]
    log_probs = predictor.relation_log_probs(items)  # (P, 3)
    edges: dict[tuple[int, int], float] = {}
    for (a, b), lp in zip(pairs, log_probs):
        label = RelationLabel(int(np.argmax(lp)))
        if label is RelationLabel.FIRST_INFLUENCES:
            edges[(a, b)] = float(np.exp(lp.max()))
        elif label is RelationLabel.SECOND_INFLUENCES:
            edges[(b, a)] = float(np.exp(lp.max()))
    return graph_from_edges(agents.tolist(), edges)
