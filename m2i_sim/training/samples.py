"""Dataset split -> in-memory training samples of one model kind, built by worker processes.

Samples are built once per training run and reused every epoch (rasters stay uint8 until
`collate`). Scenes are read in this process, cut into chunks of `CHUNK_SCENES` and sent to a
process pool ("spawn", one torch/OpenCV thread per worker); results are taken back in chunk order,
so the sample list is the same for any number of workers. `iter_sample_chunks` yields them chunk by
chunk instead, for `feature_cache.py`, which writes them to memory-mapped files once and reads them
back per batch, so that a run neither rebuilds them nor holds them all in memory.

Kinds and their samples (features/training.py, features/pair.py):
  relation:    one sample per scene with a known relation (first interacting agent as target).
  marginal:    two samples per scene, one per interacting agent.
  conditional: the reactor, teacher-forced on the influencer's ground-truth future (non-NONE scenes).
  joint:       one `PairSample` per scene (both interacting agents, `interacting` order).
  reactor:     each interacting agent in `tracks_to_predict`, conditioned on the other's true future
               (the plan-aware reactor; NONE scenes too).
"""

from __future__ import annotations

import bisect
import concurrent.futures
import functools
import itertools
import multiprocessing
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from m2i_sim.errors import SpecError
from m2i_sim.features.builder import collate
from m2i_sim.features.config import FeatureConfig
from m2i_sim.features.pair import collate_pairs, joint_samples
from m2i_sim.features.training import conditional_samples, marginal_samples, reactor_samples, relation_samples
from m2i_sim.scenario.types import Scenario
from m2i_sim.training.torch_threads import one_torch_thread_if_loaded

KINDS = ("relation", "marginal", "conditional", "joint", "reactor")
CONDITIONED_KINDS = ("conditional", "reactor")  # kinds whose samples carry the other agent's future
CHUNK_SCENES = 32  # scenes per worker task

_BUILDERS: dict[str, Callable[[Scenario, FeatureConfig], list[Any]]] = {
    "relation": relation_samples, "marginal": marginal_samples,
    "conditional": conditional_samples, "joint": joint_samples, "reactor": reactor_samples,
}


def check_kind(kind: str) -> str:
    kind = getattr(kind, "value", kind)
    if kind not in KINDS:
        raise SpecError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    return kind


def feature_config_for(kind: str, preset: str = "cpu") -> FeatureConfig:
    """The feature config a kind trains on: conditional for `conditional` and `reactor`, marginal otherwise."""
    return FeatureConfig.preset(preset, conditional=check_kind(kind) in CONDITIONED_KINDS)


def collate_fn_for(kind: str, config: FeatureConfig) -> Callable[[Sequence[Any]], Any]:
    """samples -> batch (`FeatureBatch`, or `PairBatch` for joint); picklable."""
    return functools.partial(collate_pairs if check_kind(kind) == "joint" else collate, config=config)


def _init_worker() -> None:
    """One thread per worker: the machine's cores are the pool's, not each worker's."""
    one_torch_thread_if_loaded()
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        pass


def _build_chunk(kind: str, config: FeatureConfig, scenes: list[Scenario], relation_both_orders: bool = False
                 ) -> list[Any]:
    if relation_both_orders:
        return [sample for scene in scenes for sample in relation_samples(scene, config, both_orders=True)]
    builder = _BUILDERS[kind]
    return [sample for scene in scenes for sample in builder(scene, config)]


def _chunks(scenes: Iterable[Scenario], size: int) -> Iterator[list[Scenario]]:
    chunk: list[Scenario] = []
    for scene in scenes:
        chunk.append(scene)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _check_build_args(kind: str, config: FeatureConfig, workers: int, relation_both_orders: bool) -> str:
    kind = check_kind(kind)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SpecError(f"workers: expected a positive int, got {workers!r}")
    if kind in CONDITIONED_KINDS and not config.conditional:
        raise SpecError(f"FeatureConfig.conditional: the {kind} kind needs a conditional feature config")
    if kind not in CONDITIONED_KINDS and config.conditional:
        raise SpecError(f"FeatureConfig.conditional: the {kind} kind needs a non-conditional feature config")
    if relation_both_orders and kind != "relation":
        raise SpecError(f"relation_both_orders: only for the relation kind, not {kind}")
    return kind


def iter_sample_chunks(scenes: Iterable[Scenario], kind: str, config: FeatureConfig, *, workers: int = 1,
                       relation_both_orders: bool = False) -> Iterator[tuple[list[Any], int]]:
    """(samples, number of scenes) of each chunk of `CHUNK_SCENES` scenes, in scene order.

    `workers` > 1 builds chunks in that many spawned processes, at most 2 chunks per worker in flight,
    so memory stays bounded however many scenes there are; closing the iterator early cancels the rest.
    """
    kind = _check_build_args(kind, config, workers, relation_both_orders)
    if workers == 1:
        for chunk in _chunks(scenes, CHUNK_SCENES):
            yield _build_chunk(kind, config, chunk, relation_both_orders), len(chunk)
        return
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker) as pool:
        pending: deque[tuple[concurrent.futures.Future, int]] = deque()
        chunks = _chunks(scenes, CHUNK_SCENES)
        try:
            while True:
                while len(pending) < 2 * workers:
                    chunk = next(chunks, None)
                    if chunk is None:
                        break
                    pending.append((pool.submit(_build_chunk, kind, config, chunk, relation_both_orders), len(chunk)))
                if not pending:
                    break
                future, count = pending.popleft()
                yield future.result(), count
        finally:
            for future, _ in pending:
                future.cancel()


def build_samples(scenes: Iterable[Scenario], kind: str, config: FeatureConfig, *, workers: int = 1,
                  max_samples: int | None = None, progress: bool = True, desc: str | None = None,
                  total: int | None = None, relation_both_orders: bool = False) -> list[Any]:
    """Feature samples of `kind` for `scenes`, in scene order; at most `max_samples` (the first ones).
    `relation_both_orders` (relation kind only): each pair in both orders (`relation_samples`).

    `workers` > 1 builds chunks of scenes in that many spawned processes (`iter_sample_chunks`);
    the result does not depend on `workers`.
    """
    kind = _check_build_args(kind, config, workers, relation_both_orders)
    samples: list[Any] = []
    bar = tqdm(total=total, desc=desc or f"{kind} samples", unit="scene", disable=not progress, leave=False)
    chunks = iter_sample_chunks(scenes, kind, config, workers=workers, relation_both_orders=relation_both_orders)
    try:
        for built, count in chunks:
            samples.extend(built)
            bar.update(count)
            bar.set_postfix(samples=len(samples))
            if max_samples is not None and len(samples) >= max_samples:
                break
    finally:
        chunks.close()
        bar.close()
    return samples[:max_samples] if max_samples is not None else samples


def load_split_samples(data_dir: str | Path, split: str, kind: str, config: FeatureConfig, *, workers: int = 1,
                       max_samples: int | None = None, progress: bool = True,
                       relation_both_orders: bool = False) -> list[Any]:
    """`build_samples` over one split of a dataset written by `m2i-sim generate`."""
    from m2i_sim.scenario.dataset import iter_dataset, read_manifest

    data_dir = Path(data_dir)
    manifest = read_manifest(data_dir)
    total = sum(r.num_scenes for r in manifest.shards if r.split == split)
    return build_samples(iter_dataset(data_dir, split), kind, config, workers=workers, max_samples=max_samples,
                         progress=progress, desc=f"{kind} {split} samples", total=total,
                         relation_both_orders=relation_both_orders)


class ChainedSamples(Sequence):
    """Several sample sequences read as one (lists or memory-mapped caches): `len` and integer indexing;
    `limit`: only the first `limit` samples of them all."""

    def __init__(self, parts: Sequence[Sequence[Any]], limit: int | None = None) -> None:
        self.parts = [part for part in parts if len(part)]
        self.ends = list(itertools.accumulate(len(part) for part in self.parts))
        if limit is not None and self.ends and self.ends[-1] > limit:
            keep = bisect.bisect_left(self.ends, limit) + 1  # parts holding the first `limit` samples
            self.parts, self.ends = self.parts[:keep], self.ends[:keep - 1] + [limit]

    def __len__(self) -> int:
        return self.ends[-1] if self.ends else 0

    def __getitem__(self, index: int) -> Any:  # type: ignore[override]
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)}")
        index %= len(self)
        part = bisect.bisect_right(self.ends, index)
        return self.parts[part][index - (self.ends[part - 1] if part else 0)]
