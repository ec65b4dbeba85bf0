"""Prediction types: frozen dataclasses of numpy arrays in the SCENE frame, validated on construction.

Shapes: N = samples of one agent, K = joint samples, T_f = future steps (80 at 10 Hz; step 0 is one
`dt_s` after the scene's current step). Positions are metres. Log-probabilities are natural logs,
normalised over the samples of the prediction (logsumexp = 0); -inf marks an impossible sample.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.arrays import check_array
from m2i_sim.errors import ScenarioError, fail
from m2i_sim.scenario.types import Relation

_NORMALISED_ATOL = 1e-4  # |logsumexp(log_probs)| allowed: float32 model outputs summed in float64


def logsumexp(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """log(sum(exp(values))) along `axis`, stable, -inf when every entry is -inf."""
    values = np.asarray(values, np.float64)
    peak = np.max(values, axis=axis, keepdims=True)
    safe = np.where(np.isfinite(peak), peak, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(values - safe), axis=axis, keepdims=True)) + safe
    return np.squeeze(out, axis=axis)


def _trajectories(field: str, value: object, leading: tuple[int | None, ...]) -> np.ndarray:
    """Finite float64 positions of shape (*leading, T_f, 2) (None: any size), at least one sample and step."""
    arr = check_array(field, value, (*leading, "T_f", 2), kinds="fiu", dtype=np.float64, error=ScenarioError)
    if arr.shape[0] < 1 or arr.shape[-2] < 1:
        fail(field, f"expected at least one sample and one step, got shape {arr.shape}", error=ScenarioError)
    return arr


def _log_probs(field: str, value: object, size: int) -> np.ndarray:
    """(size,) float64 log-probabilities, finite or -inf, normalised."""
    arr = check_array(field, value, (size,), kinds="fiu", dtype=np.float64, finite=False, error=ScenarioError)
    if np.isnan(arr).any() or (arr == np.inf).any():
        fail(field, "log-probabilities must be finite or -inf", error=ScenarioError)
    total = float(logsumexp(arr))
    if not abs(total) <= _NORMALISED_ATOL:
        fail(field, f"log-probabilities must be normalised (logsumexp 0), got logsumexp {total:.6g}",
             error=ScenarioError)
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class AgentPrediction:
    """N future samples of one agent (a marginal prediction, or a reactor's conditional one).

    Attributes:
      agent:        index of the agent in its scene.
      trajectories: (N, T_f, 2) float64 positions in the scene frame, metres.
      log_probs:    (N,) float64 log-probabilities, normalised over the N samples.
    """

    agent: int
    trajectories: np.ndarray
    log_probs: np.ndarray

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if isinstance(self.agent, bool) or not isinstance(self.agent, int | np.integer) or self.agent < 0:
            fail("AgentPrediction.agent", f"expected an agent index >= 0, got {self.agent!r}", error=ScenarioError)
        object.__setattr__(self, "agent", int(self.agent))
        traj = _trajectories("AgentPrediction.trajectories", self.trajectories, (None,))
        object.__setattr__(self, "trajectories", traj)
        object.__setattr__(self, "log_probs", _log_probs("AgentPrediction.log_probs", self.log_probs, traj.shape[0]))

    @property
    def num_samples(self) -> int:
        return int(self.trajectories.shape[0])

    @property
    def best(self) -> int:
        """Index of the most likely sample (the first on ties)."""
        return int(np.argmax(self.log_probs))


@dataclasses.dataclass(frozen=True, eq=False)
class JointPrediction:
    """K joint future samples of an ordered pair of agents.

    Attributes:
      agents:       (2,) int, the pair's agent indices; axis 1 of `trajectories` follows this order
                    (whatever the relation: use `relation` to know who is the influencer).
      trajectories: (K, 2, T_f, 2) float64 positions in the scene frame, metres; joint sample k is
                    trajectories[k].
      log_probs:    (K,) float64 log-probabilities, normalised over the K samples.
      relation:     the `Relation` the prediction was made under (NONE for independent marginals).
      relation_log_probs: (3,) float64 log-probabilities over `RelationLabel` of the ordered pair
                    (agents[0], agents[1]) as the relation model predicted them, or None when no relation
                    model was run (a baseline, or a relation given from outside).
    """

    agents: np.ndarray
    trajectories: np.ndarray
    log_probs: np.ndarray
    relation: Relation
    relation_log_probs: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        agents = np.asarray(self.agents)
        if agents.shape != (2,) or agents.dtype.kind not in "iu" or agents.min() < 0 or agents[0] == agents[1]:
            fail("JointPrediction.agents", f"expected two distinct agent indices >= 0, got {agents.tolist()}",
                 error=ScenarioError)
        object.__setattr__(self, "agents", agents.astype(np.int64))
        traj = _trajectories("JointPrediction.trajectories", self.trajectories, (None, 2))
        object.__setattr__(self, "trajectories", traj)
        object.__setattr__(self, "log_probs", _log_probs("JointPrediction.log_probs", self.log_probs, traj.shape[0]))
        if not isinstance(self.relation, Relation):
            fail("JointPrediction.relation", f"expected a Relation, got {type(self.relation).__name__}",
                 error=ScenarioError)
        if not self.relation.is_none and {self.relation.influencer, self.relation.reactor} != set(agents.tolist()):
            fail("JointPrediction.relation", f"{self.relation} does not concern the agents {agents.tolist()}",
                 error=ScenarioError)
        if self.relation_log_probs is not None:
            object.__setattr__(self, "relation_log_probs",
                               _log_probs("JointPrediction.relation_log_probs", self.relation_log_probs, 3))

    @property
    def num_samples(self) -> int:
        return int(self.trajectories.shape[0])

    @property
    def best(self) -> int:
        """Index of the most likely joint sample (the first on ties)."""
        return int(np.argmax(self.log_probs))

    def of_agent(self, agent: int) -> np.ndarray:
        """(K, T_f, 2) the samples of one of the two agents (by scene index)."""
        hits = np.flatnonzero(self.agents == agent)
        if not hits.size:
            raise ScenarioError(f"agent: {agent} is not one of the pair {self.agents.tolist()}")
        return self.trajectories[:, int(hits[0])]
