"""How a sweep runs (`SweepConfig`, `Backend`) and what decides its results (`sweep_definition`).

The definition (the spec's content, the axes, the policy, the oracle flag, the learned and rollout
settings, the models' content hashes) is stored in sweep.json and compared on resume; its hash
(`definition_hash`) marks every finished variant's file as this sweep's.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from m2i_sim.errors import SpecError
from m2i_sim.policies.learned import LearnedPolicyConfig
from m2i_sim.sim.scene import REACTOR_POLICIES, PolicyKind, SimScene
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.studies.suite import LEARNED
from m2i_sim.studies.sweep.grid import GridAxis

SWEEP_FORMAT = "m2i-sim-sweep"
SWEEP_VERSION = 1


class Backend(enum.Enum):
    LOCAL = "local"  # a process pool on this machine (spawn)
    RAY = "ray"  # Ray tasks (optional: pip install 'm2i-sim[ray]')

    @staticmethod
    def parse(name: str) -> Backend:
        try:
            return Backend(name)
        except ValueError:
            raise SpecError(f"backend: unknown backend {name!r} (known: {', '.join(b.value for b in Backend)})") from None


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """How a sweep runs.

    policy: the reactor policy swept (m2i, marginal, oracle, idm or cv).
    oracle: also run the oracle reactor under every variant and score fidelity against it.
    learned: the learned policies' replanning (its seed draws sampled modes).
    rollout: the closed-loop settings.
    checkpoints: model directory (None: the shipped checkpoints).
    backend, workers: where chunks run (workers: processes, or Ray tasks at a time).
    batch_size: variants per chunk (the unit of work of a worker), replanned in lockstep (one batched
      forward per round).
    batched: False runs every variant of a chunk alone with `rollout` (the unbatched baseline).
    recording: write sweep.rrd (every variant's rollouts).
    """

    policy: PolicyKind = PolicyKind.M2I
    oracle: bool = False
    learned: LearnedPolicyConfig = dataclasses.field(default_factory=LearnedPolicyConfig)
    rollout: RolloutConfig = dataclasses.field(default_factory=RolloutConfig)
    checkpoints: Path | None = None
    backend: Backend = Backend.LOCAL
    workers: int = 1
    batch_size: int = 16
    batched: bool = True
    recording: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.policy, PolicyKind) or self.policy not in REACTOR_POLICIES:
            known = ", ".join(k.value for k in REACTOR_POLICIES)
            raise SpecError(f"policy: expected a reactor policy ({known}), got {self.policy!r}")
        if not isinstance(self.backend, Backend):
            raise SpecError(f"backend: expected a Backend, got {self.backend!r}")
        for name in ("workers", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SpecError(f"{name}: expected an integer >= 1, got {value!r}")

    @property
    def learned_policy(self) -> bool:
        return self.policy in LEARNED


def _plain(value: Any) -> Any:
    """Dataclasses, enums, paths and tuples as JSON-ready values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _models_identity(config: SweepConfig) -> dict[str, Any] | None:
    """The checkpoints' content hashes (None for policies without a model): the same models in another
    directory are the same sweep."""
    if not config.learned_policy:
        return None
    from m2i_sim.predict.checkpoints import CHECKPOINT_FILES, REACTOR_FILE, checkpoint_dir

    directory = checkpoint_dir(config.checkpoints)
    names = sorted(CHECKPOINT_FILES.values()) + ([REACTOR_FILE] if (directory / REACTOR_FILE).is_file() else [])
    return {"sha256": {name: _sha256_file(directory / name) for name in names}}


def sweep_definition(spec_path: Path, scene: SimScene, axes: Sequence[GridAxis], config: SweepConfig) -> dict[str, Any]:
    """What decides a sweep's results (stored in sweep.json and compared on resume): the spec's
    content, the axes, the policy, the oracle flag, the learned and rollout settings, the models.
    Workers, backend and batch size are left out: they do not change the results."""
    return {
        "format": SWEEP_FORMAT, "version": SWEEP_VERSION,
        "spec": {"name": scene.name, "sha256": _sha256_file(spec_path)},
        "axes": [a.as_dict() for a in axes],
        "policy": config.policy.value, "oracle": config.oracle,
        "learned": _plain(config.learned) if config.learned_policy else None,
        "rollout": _plain(config.rollout),
        "models": _models_identity(config),
    }


def definition_hash(definition: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(definition, sort_keys=True).encode()).hexdigest()[:16]
