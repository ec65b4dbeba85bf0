"""Evaluate M2I and its baselines on a dataset split: the paper's Table 1 (joint) and Table 3 (reactor).

Result keys (a nested dict that json-dumps as is; undefined numbers are None):
  relation.{accuracy, num_scenes, confusion, labels, by_label}: the relation model on every scene with a
      known relation; confusion[true][predicted] in `RelationLabel` order; by_label.<LABEL>.{num_scenes,
      recall}; relation.by_family.<family>: the same (but labels) for the scenes of one family.
  reactor.{marginal, conditional_gt, conditional_p1}: the ground-truth reactor of scenes with a
      non-NONE true relation, predicted by the marginal model, by the conditional model given the TRUE
      influencer future, and given the influencer's most likely marginal sample (the true relation);
      reactor.plan_aware_gt (with a plan-aware reactor model): that model given the TRUE influencer future.
  relation_given_future.{accuracy, num_samples, confusion} (with a plan-aware reactor model): its relation
      head for both agents of every scene with a known relation, each given the other's TRUE future.
  joint.{cv, marginal, joint, m2i, m2i_gt_relation, m2i_paper}: both agents of every scene as K joint samples:
      constant velocity, Baseline Marginal, Baseline Joint (None when unavailable, see `missing`), M2I
      with its predicted relation and the predictor's `selector` (default: the relation mixture, colliding
      samples last), and M2I with the true relation (an oracle upper bound of the relation step; colliding
      samples last as the selector says); joint.m2i_paper: M2I with the paper's selector (the argmax
      relation's samples only, collisions allowed).
  Each method: {minADE, minFDE, MR, OR, mAP} at the 8 s headline horizon, `num_scenes` (scenes fed), and
      `by_horizon` {"3s", "5s", "8s"} -> the same five plus `num_scenes` (scenes valid at that horizon).
  Also: num_scenes, num_skipped, num_interactive_scenes, split, dataset, checkpoint_dir, horizons_s,
      headline_horizon_s, num_joint_samples, missing, seconds.
Metrics are those of `m2i_sim.metrics.motion` (the official WOMD op's definitions); the scores it ranks are
each method's sample probabilities (exp of its normalised log-probabilities); overlap is tested against the
ground-truth box of every agent valid at the current step.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from m2i_sim.atomic_write import write_json_atomically
from m2i_sim.errors import SpecError
from m2i_sim.features.training import ground_truth_future
from m2i_sim.metrics.motion import (
    MotionMetricsAccumulator,
    MotionMetricsConfig,
    MotionScene,
)
from m2i_sim.predict.baselines import (
    ConstantVelocityPredictor,
    JointBaselinePairPredictor,
)
from m2i_sim.predict.checkpoints import JOINT_FILE
from m2i_sim.predict.m2i import (
    ConditionalQuery,
    M2IPredictor,
    MarginalQuery,
    combine_independent,
    combine_joint,
)
from m2i_sim.predict.selector import PAPER_SELECTOR, JointSelector
from m2i_sim.predict.types import AgentPrediction, JointPrediction
from m2i_sim.scenario.dataset import read_manifest
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, Relation, RelationLabel, Scenario

HEADLINE_HORIZON_S = 8.0
METRICS = ("minADE", "minFDE", "MR", "OR", "mAP")
REACTOR_METHODS = ("marginal", "conditional_gt", "conditional_p1")
JOINT_METHODS = ("cv", "marginal", "joint", "m2i", "m2i_gt_relation", "m2i_paper")


def _future_slice(scene: Scenario) -> np.ndarray:
    now = int(scene.current_index)
    return np.arange(now + 1, now + 1 + NUM_FUTURE_STEPS)


def motion_scene(scene: Scenario, agents: Sequence[int], pred_xy_m: np.ndarray, log_probs: np.ndarray) -> MotionScene:
    """The metrics' view of a prediction of `agents` ((K, M, T_f, 2), (K,)) against the scene's ground truth.

    Every agent outside `agents` is an "other" object for the overlap rate. The scores are the samples'
    probabilities (the op normalises confidences by their sum, which log-probabilities would turn upside down).
    """
    t = scene.tracks
    steps = _future_slice(scene)
    now = int(scene.current_index)
    rows = np.asarray(agents, np.int64)
    others = np.setdiff1d(np.arange(t.num_agents), rows)
    speed = t.speed_mps
    return MotionScene(
        pred_xy_m=pred_xy_m, scores=np.exp(np.asarray(log_probs, np.float64)),
        gt_xy_m=t.xy_m[rows][:, steps], gt_heading_rad=t.heading_rad[rows][:, steps],
        gt_speed_mps=speed[rows][:, steps], gt_valid=t.valid[rows][:, steps],
        current_xy_m=t.xy_m[rows, now], current_heading_rad=t.heading_rad[rows, now],
        current_speed_mps=speed[rows, now], length_m=t.length_m[rows], width_m=t.width_m[rows],
        current_valid=t.valid[rows, now], others_current_valid=t.valid[others, now],
        others_xy_m=t.xy_m[others][:, steps], others_heading_rad=t.heading_rad[others][:, steps],
        others_length_m=t.length_m[others], others_width_m=t.width_m[others], others_valid=t.valid[others][:, steps])


def _eligible(scene: Scenario, dt_s: float) -> bool:
    """Both interacting agents valid now, a full 8 s future stored, the metrics' step length."""
    now = int(scene.current_index)
    pair = scene.interacting
    return (bool(scene.tracks.valid[pair, now].all()) and scene.tracks.num_steps >= now + 1 + NUM_FUTURE_STEPS
            and abs(float(scene.dt_s) - dt_s) < 1e-9)


def _number(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _summary(acc: MotionMetricsAccumulator) -> dict[str, Any]:
    by_horizon = {}
    for horizon_s, metrics in acc.summary().items():
        row = {name: _number(metrics[name]) for name in METRICS}
        row["num_scenes"] = int(metrics["num_scenes"])
        by_horizon[f"{horizon_s:g}s"] = row
    headline = by_horizon[f"{HEADLINE_HORIZON_S:g}s"]
    return {**{name: headline[name] for name in METRICS}, "num_scenes": len(acc), "by_horizon": by_horizon}


def _relation_summary(confusion: np.ndarray) -> dict[str, Any]:
    """Accuracy, scene count and confusion ([true][predicted]) of a (3, 3) confusion matrix, and
    `by_label`: per true label, its scene count and the share predicted right (recall)."""
    known = int(confusion.sum())
    by_label = {label.name: {"num_scenes": int(confusion[label].sum()),
                             "recall": _number(confusion[label, label] / confusion[label].sum())
                             if confusion[label].sum() else None}
                for label in RelationLabel}
    return {"accuracy": _number(np.trace(confusion) / known) if known else None, "num_scenes": known,
            "confusion": confusion.tolist(), "by_label": by_label}


class _Evaluator:
    """Holds the accumulators; `add_chunk` runs every model once per chunk of scenes."""

    def __init__(self, predictor: M2IPredictor, joint_baseline: Any, metrics_config: MotionMetricsConfig) -> None:
        self.predictor = predictor
        self.joint_baseline = joint_baseline
        self.cv = ConstantVelocityPredictor()
        new = lambda: MotionMetricsAccumulator(metrics_config)
        self.plan_aware = bool(getattr(predictor, "has_reactor", False))  # a stand-in predictor may have none
        self.selector = getattr(predictor, "selector", JointSelector())  # ... or no selector of its own
        methods = REACTOR_METHODS + (("plan_aware_gt",) if self.plan_aware else ())
        self.reactor = {name: new() for name in methods}
        self.plan_confusion = np.zeros((3, 3), np.int64)  # the plan-aware relation head, [true, predicted]
        self.joint = {name: new() for name in JOINT_METHODS if name != "joint" or joint_baseline is not None}
        self.confusion = np.zeros((3, 3), np.int64)  # [true, predicted]
        self.family_confusion: dict[str, np.ndarray] = {}  # family -> (3, 3) [true, predicted]
        self.num_scenes = 0
        self.num_interactive = 0

    def _add_joint(self, name: str, scene: Scenario, prediction: JointPrediction) -> None:
        self.joint[name].add(motion_scene(scene, prediction.agents, prediction.trajectories, prediction.log_probs))

    def _add_reactor(self, name: str, scene: Scenario, prediction: AgentPrediction) -> None:
        self.reactor[name].add(motion_scene(scene, [prediction.agent], prediction.trajectories[:, None],
                                            prediction.log_probs))

    def add_chunk(self, scenes: Sequence[Scenario]) -> None:
        p, k = self.predictor, self.predictor.num_joint_samples
        pairs = [(int(s.interacting[0]), int(s.interacting[1])) for s in scenes]
        rel_lp = p.relation_log_probs(list(zip(scenes, pairs)))  # (B, 3)
        predicted = [Relation.from_label(RelationLabel(int(np.argmax(lp))), *pair) for lp, pair in zip(rel_lp, pairs)]
        truth = [s.relation for s in scenes]

        # one marginal forward: both agents of every scene
        marginal_list = p.marginals([q for s, (a, b) in zip(scenes, pairs)
                                     for q in (MarginalQuery(s, a, b), MarginalQuery(s, b, a))])
        marginals = [{a: marginal_list[2 * i], b: marginal_list[2 * i + 1]} for i, (a, b) in enumerate(pairs)]

        # one conditional forward: both (influencer -> reactor) directions of every pair given the influencer's
        # N samples (the relation mixture needs both), plus the reactor given the TRUE future
        directions = [(i, inf, rea) for i, (a, b) in enumerate(pairs) for inf, rea in ((a, b), (b, a))]
        queries, keys = [], []
        for i, inf, rea in directions:
            for n, future in enumerate(marginals[i][inf].trajectories):
                queries.append(ConditionalQuery(scenes[i], rea, inf, future))
                keys.append((i, inf, rea, n))
        for i, rel in enumerate(truth):
            if rel is not None and not rel.is_none:
                future, valid = ground_truth_future(scenes[i], rel.influencer)
                queries.append(ConditionalQuery(scenes[i], rel.reactor, rel.influencer, future, valid))
                keys.append((i, rel.influencer, rel.reactor, "gt"))
        conditional = dict(zip(keys, p.conditionals(queries)))

        # one plan-aware reactor forward: both agents of every labelled scene given the other's true future
        plan_keys, plan_queries = [], []
        for i, rel in enumerate(truth if self.plan_aware else []):
            if rel is None:
                continue
            for target, other in (pairs[i], pairs[i][::-1]):
                future, valid = ground_truth_future(scenes[i], other)
                plan_queries.append(ConditionalQuery(scenes[i], target, other, future, valid))
                plan_keys.append((i, target))
        responses = p.responses(plan_queries) if plan_queries else []  # a stand-in predictor has no responses
        plan_aware = dict(zip(plan_keys, responses))
        for (i, target), query, response in zip(plan_keys, plan_queries, responses):
            self.plan_confusion[int(truth[i].label_for(target, query.influencer)),
                                int(np.argmax(response.relation_log_probs))] += 1

        joint_baseline = (self.joint_baseline.predict_pairs([(s, pair) for s, pair in zip(scenes, pairs)])
                          if self.joint_baseline is not None else None)
        for i, scene in enumerate(scenes):
            a, b = pairs[i]
            self.num_scenes += 1
            gt = truth[i]
            if gt is not None:
                cell = (int(gt.label_for(a, b)), int(predicted[i].label_for(a, b)))
                self.confusion[cell] += 1
                self.family_confusion.setdefault(scene.family, np.zeros((3, 3), np.int64))[cell] += 1
            self._add_joint("cv", scene, self.cv.predict_pair(scene, pairs[i]))
            self._add_joint("marginal", scene, combine_independent(pairs[i], marginals[i][a], marginals[i][b], k))
            given = {inf: [conditional[(i, inf, rea, n)] for n in range(marginals[i][inf].num_samples)]
                     for inf, rea in (pairs[i], pairs[i][::-1])}  # the other's samples given each of inf's
            for name, selector in (("m2i", self.selector), ("m2i_paper", PAPER_SELECTOR)):
                self._add_joint(name, scene, combine_joint(selector, scene, pairs[i], predicted[i], rel_lp[i],
                                                           marginals[i], given, k))
            if gt is not None:  # no log-probs: the true relation's samples, colliding ones as the selector says
                self._add_joint("m2i_gt_relation", scene, combine_joint(self.selector, scene, pairs[i], gt, None,
                                                                        marginals[i], given, k))
            if joint_baseline is not None:
                self._add_joint("joint", scene, joint_baseline[i])
            if gt is not None and not gt.is_none:
                self.num_interactive += 1
                influencer = marginals[i][gt.influencer]
                self._add_reactor("marginal", scene, marginals[i][gt.reactor])
                self._add_reactor("conditional_gt", scene, conditional[(i, gt.influencer, gt.reactor, "gt")])
                self._add_reactor("conditional_p1", scene,
                                  conditional[(i, gt.influencer, gt.reactor, influencer.best)])
                if (i, gt.reactor) in plan_aware:
                    self._add_reactor("plan_aware_gt", scene, plan_aware[(i, gt.reactor)].prediction)

    def result(self) -> dict[str, Any]:
        relation = {**_relation_summary(self.confusion), "labels": [label.name for label in RelationLabel],
                    "by_family": {family: _relation_summary(confusion)
                                  for family, confusion in sorted(self.family_confusion.items())}}
        joint: dict[str, Any] = {name: _summary(acc) for name, acc in self.joint.items()}
        joint.setdefault("joint", None)
        out: dict[str, Any] = {}
        if self.plan_aware:
            total = int(self.plan_confusion.sum())
            out["relation_given_future"] = {
                "accuracy": _number(np.trace(self.plan_confusion) / total) if total else None,
                "num_samples": total, "confusion": self.plan_confusion.tolist()}
        return {**out, "relation": relation, "reactor": {name: _summary(acc) for name, acc in self.reactor.items()},
                "joint": {name: joint[name] for name in JOINT_METHODS},
                "num_scenes": self.num_scenes, "num_interactive_scenes": self.num_interactive}


def _chunks(items: Iterable[Scenario], size: int) -> Iterable[list[Scenario]]:
    iterator = iter(items)
    while chunk := list(itertools.islice(iterator, size)):
        yield chunk


def joint_baseline_from_checkpoints(directory: Path) -> tuple[Any, str | None]:
    """(Baseline Joint predictor from `directory/joint.pt` or None, why it is missing)."""
    path = directory / JOINT_FILE
    if not path.is_file():
        return None, f"joint.joint: no Baseline Joint checkpoint {path}"
    return JointBaselinePairPredictor.from_checkpoint(path), None


def evaluate(dataset_path: str | Path, split: str | None = "test", predictor: M2IPredictor | None = None, *,
             checkpoints: str | Path | None = None, joint_baseline: Any = None, limit: int | None = None,
             progress: bool = True, chunk_scenes: int = 8,
             metrics_config: MotionMetricsConfig | None = None) -> dict[str, Any]:
    """Evaluate on the scenes of `split` (None: all) of a dataset written by `m2i-sim generate`.

    Args:
      predictor: the M2I models; default `M2IPredictor.from_checkpoints(checkpoints)` (None: shipped ones).
      joint_baseline: an object with `predict_pairs([(scene, pair)]) -> [JointPrediction]`; default: the
        Baseline Joint of `checkpoints` when available (else `joint.joint` is None and `missing` says why).
      limit: evaluate at most this many (eligible) scenes.
      chunk_scenes: scenes per model call (every model runs once per chunk).
    Scenes whose interacting agents are not valid now, or that lack an 8 s future, are skipped (`num_skipped`).
    """
    from m2i_sim import load_dataset

    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise SpecError(f"limit: expected a positive int or None, got {limit!r}")
    if isinstance(chunk_scenes, bool) or not isinstance(chunk_scenes, int) or chunk_scenes < 1:
        raise SpecError(f"chunk_scenes: expected a positive int, got {chunk_scenes!r}")
    config = metrics_config or MotionMetricsConfig()
    if HEADLINE_HORIZON_S not in config.horizons_s:
        raise SpecError(f"metrics_config.horizons_s: must include the {HEADLINE_HORIZON_S} s headline horizon")
    started = time.perf_counter()
    manifest = read_manifest(dataset_path)
    names = [r.name for r in manifest.split_ranges]
    if split is not None and split not in names:
        raise SpecError(f"split: {split!r} is not one of {', '.join(names)} (or all)")
    scenes = load_dataset(dataset_path, split)  # checks the rest of the manifest and the shards now
    counts = manifest.split_counts()
    in_split = sum(counts.values()) if split is None else counts.get(split, 0)
    to_evaluate = in_split if limit is None else min(limit, in_split)
    if progress:
        print(f"evaluate: split {split or 'all'} of {dataset_path}, {in_split} scenes"
              + ("" if limit is None or limit >= in_split else f", the first {limit} eligible (--limit)"))
    if predictor is None:
        predictor = M2IPredictor.from_checkpoints(checkpoints)
    missing = []
    if joint_baseline is None:
        if predictor.checkpoint_dir is not None:
            joint_baseline, why = joint_baseline_from_checkpoints(predictor.checkpoint_dir)
        else:
            why = "joint.joint: no Baseline Joint given and no checkpoint directory to load one from"
        if why:
            missing.append(why)
    evaluator = _Evaluator(predictor, joint_baseline, config)
    skipped = 0

    def eligible() -> Iterable[Scenario]:
        nonlocal skipped
        for scene in scenes:
            if _eligible(scene, config.dt_s):
                yield scene
            else:
                skipped += 1

    stream = eligible() if limit is None else itertools.islice(eligible(), limit)
    with tqdm(total=to_evaluate, unit="scene", disable=not progress, desc=f"evaluate {split or 'all'}") as bar:
        for chunk in _chunks(stream, chunk_scenes):
            evaluator.add_chunk(chunk)
            bar.update(len(chunk))
    result = evaluator.result()
    return {**result, "num_skipped": skipped, "split": split, "dataset": str(dataset_path),
            "checkpoint_dir": None if predictor.checkpoint_dir is None else str(predictor.checkpoint_dir),
            "horizons_s": list(config.horizons_s), "headline_horizon_s": HEADLINE_HORIZON_S,
            "num_joint_samples": predictor.num_joint_samples, "missing": missing,
            "seconds": round(time.perf_counter() - started, 3)}


def _cell(value: float | None, percent: bool = False) -> str:
    if value is None:
        return "-"
    return f"{100 * value:.1f}%" if percent else f"{value:.3f}"


def _table(title: str, methods: dict[str, Any], metrics: Sequence[str]) -> list[str]:
    lines = [title, f"  {'method':<18}{'horizon':>8}" + "".join(f"{m:>10}" for m in metrics) + f"{'scenes':>8}"]
    for name, entry in methods.items():
        if entry is None:
            lines.append(f"  {name:<18}{'':>8}  (not available)")
            continue
        for horizon, row in entry["by_horizon"].items():
            cells = "".join(f"{_cell(row[m], m in ('MR', 'OR')):>10}" for m in metrics)
            lines.append(f"  {name:<18}{horizon:>8}{cells}{row['num_scenes']:>8}")
    return lines


def format_tables(result: dict[str, Any]) -> str:
    """The evaluation result as readable text tables (relation, Table 3 reactor, Table 1 joint)."""
    rel = result["relation"]
    lines = [f"split {result.get('split') or 'all'}: {result['num_scenes']} scenes "
             f"({result['num_interactive_scenes']} with an interactive true relation, "
             f"{result.get('num_skipped', 0)} skipped); checkpoints {result.get('checkpoint_dir')}",
             f"relation accuracy: {_cell(rel['accuracy'], True)} on {rel['num_scenes']} scenes "
             f"(confusion rows = true {'/'.join(rel['labels'])}: {rel['confusion']})",
             "  by family: " + (", ".join(f"{family} {_cell(f['accuracy'], True)} of {f['num_scenes']}"
                                          for family, f in rel.get("by_family", {}).items()) or "-"),
             "  by true label (recall): " + ", ".join(f"{label} {_cell(v['recall'], True)} of {v['num_scenes']}"
                                                      for label, v in rel.get("by_label", {}).items()), ""]
    given = result.get("relation_given_future")
    if given is not None:
        lines.insert(-1, f"plan-aware reactor's relation given the other's true future: {_cell(given['accuracy'], True)} "
                         f"on {given['num_samples']} agents (confusion rows = true: {given['confusion']})")
    lines += _table("reactor (scenes with a true influencer; paper Table 3)", result["reactor"],
                    ("minADE", "minFDE", "MR", "OR", "mAP"))
    lines.append("")
    lines += _table(f"joint (both agents, K={result.get('num_joint_samples')}; paper Table 1)", result["joint"],
                    ("minADE", "minFDE", "MR", "OR", "mAP"))
    for note in result.get("missing", []):
        lines.append(f"missing: {note}")
    return "\n".join(lines)


write_json_atomic = write_json_atomically  # the evaluate command's writer
