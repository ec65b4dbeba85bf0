"""m2i_sim: closed-loop, counterfactual driving simulation with learned M2I interactive predictors.

Top-level entry points are imported lazily so that `import m2i_sim` stays cheap. Importing the
package registers the gymnasium environment `"m2i_sim/Counterfactual-v0"` (`gym.env`; the entry
point is a string, so nothing heavy is imported until `gymnasium.make`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import gymnasium

from m2i_sim.errors import (CheckpointError, DatasetError, FormatError, M2ISimError, ScenarioError,
                            SpecError, ViewerError)
from m2i_sim.scenario.types import AgentType, Relation, RelationLabel, RoadMap, RoadType, Scenario, Tracks

__version__ = "0.1.0"
ENV_ID = "m2i_sim/Counterfactual-v0"

if ENV_ID not in gymnasium.registry:  # re-imports (importlib.reload) must not re-register
    gymnasium.register(id=ENV_ID, entry_point="m2i_sim.gym.env:CounterfactualEnv")


def load_dataset(path: str | Path, split: str | None = None) -> Iterator[Scenario]:
    """Yield the scenes of a dataset written by `m2i-sim generate` (optionally one split)."""
    from m2i_sim.scenario.dataset import iter_dataset

    return iter_dataset(Path(path), split=split)


def load_womd(path: str | Path) -> Iterator[Scenario]:
    """Yield the scenes of a WOMD file (Scenario protos or tf.Examples, plain or GZIP TFRecord)."""
    from m2i_sim.scenario.womd import iter_womd

    return iter_womd(Path(path))


__all__ = [
    "ENV_ID", "AgentType", "CheckpointError", "DatasetError", "FormatError", "M2ISimError", "Relation",
    "RelationLabel", "RoadMap", "RoadType", "Scenario", "ScenarioError", "SpecError", "Tracks", "ViewerError",
    "load_dataset", "load_womd",
]
