"""The relation ceiling's results (`benchmarks/relation_ceiling.py`): one scene's posterior estimate
(`SceneResult`) and the summaries over groups of scenes (ceilings, plug-in accuracy, chain moves),
as JSON-ready dicts and a text table.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence

import numpy as np

from m2i_sim.scenario.types import RelationLabel

CLASSES = tuple(RelationLabel)  # FIRST_INFLUENCES, SECOND_INFLUENCES, NONE: the order of every count vector
SWEEP_TOLERANCES_M = (0.0, 0.01, 0.05, 0.2)  # fresh-draw-only ceilings are also reported at these


@dataclasses.dataclass(frozen=True)
class SceneResult:
    """The posterior estimate of one scene; count vectors are (3,) in `CLASSES` order."""

    seed: int
    family: str
    behaviour: str  # the scene's own behaviour kind, "<now" / ">now" appended for the timed kinds
    actual: RelationLabel
    chain_counts: np.ndarray  # labels of the K + 1 chain states (the first is the scene itself)
    chain_without_first: np.ndarray  # the same without the scene's own state
    fresh_counts: dict[float, np.ndarray]  # tolerance_m -> labels of the accepted fresh-behaviour proposals
    proposed: dict[str, int]  # move -> proposals simulated
    accepted: dict[str, int]  # move -> proposals accepted by the chain
    rejections: dict[str, int]  # rejected proposals by reason ("history", "route end", "overlap", ...)
    # With --redraw-routes: labels of the chain states whose pair routes are the scene's own (the
    # routes-granted posterior, read off the same chain), whether the scene's routes are frozen (an s0
    # at a clip bound of `sample_setup`), and route-move counts: "proposed", "accepted", "approach
    # changed" / "approach changed accepted" (proposals moving an approach lane), "rejected: REASON".
    own_route_counts: np.ndarray | None = None
    routes_frozen: bool = False
    route_moves: dict[str, int] = dataclasses.field(default_factory=dict)


def counts_of(labels: Sequence[RelationLabel]) -> np.ndarray:
    """(3,) number of each class, in `CLASSES` order."""
    return np.array([sum(1 for label in labels if label is c) for c in CLASSES], np.int64)


# --- summaries ------------------------------------------------------------------------------------


def max_share(counts: np.ndarray) -> float:
    """The largest class share of a (3,) count vector (the Bayes predictor's chance of being right)."""
    return float(counts.max() / counts.sum())


def interaction_share(counts: np.ndarray) -> float:
    """The largest share once FIRST_ and SECOND_INFLUENCES are merged into one "interacting" class."""
    none = counts[CLASSES.index(RelationLabel.NONE)]
    return float(max(none, counts.sum() - none) / counts.sum())


def with_own(counts: np.ndarray, actual: RelationLabel) -> np.ndarray:
    """(3,) counts with the scene's own label added (it is a posterior draw too)."""
    return counts + (np.array(CLASSES) == actual).astype(np.int64)


def plug_in_prediction(result: SceneResult, tolerance_m: float) -> tuple[RelationLabel, bool]:
    """The argmax (ties: `CLASSES` order) of the accepted fresh draws, and whether there was any;
    without any, the argmax of the chain without its first state."""
    counts = result.fresh_counts[tolerance_m]
    if counts.sum() > 0:
        return CLASSES[int(np.argmax(counts))], True
    return CLASSES[int(np.argmax(result.chain_without_first))], False


def _mean_or_none(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def summarise(results: Sequence[SceneResult], tolerance_m: float) -> dict[str, object]:
    """Ceilings and side numbers of a group of scenes (see the module docstring)."""
    if not results:
        return {"scenes": 0}
    predictions = [plug_in_prediction(r, tolerance_m) for r in results]
    right = [p is r.actual for (p, _), r in zip(predictions, results)]
    had_fresh = [had for _, had in predictions]
    actual = counts_of([r.actual for r in results])
    moves = list(results[0].accepted)
    proposals = {m: sum(r.proposed[m] for r in results) for m in moves}
    summary = {
        "scenes": len(results),
        "ceiling": float(np.mean([max_share(r.chain_counts) for r in results])),
        "ceiling_none_vs_interaction": float(np.mean([interaction_share(r.chain_counts) for r in results])),
        "determined_share": float(np.mean([max_share(r.chain_counts) == 1.0 for r in results])),
        "plug_in_accuracy": float(np.mean(right)),
        "plug_in_accuracy_with_fresh": _mean_or_none([ok for ok, had in zip(right, had_fresh) if had]),
        "scenes_with_fresh": int(sum(had_fresh)),
        "plug_in_accuracy_without_fresh": _mean_or_none([ok for ok, had in zip(right, had_fresh) if not had]),
        "proposed_per_scene": {m: float(np.mean([r.proposed[m] for r in results])) for m in moves},
        "accepted_per_scene": {m: float(np.mean([r.accepted[m] for r in results])) for m in moves},
        "accepted_states_per_scene": float(np.mean([sum(r.accepted.values()) for r in results])),
        "acceptance_rate": {m: sum(r.accepted[m] for r in results) / n if n else None for m, n in proposals.items()},
        "fresh_ceiling_by_tolerance_m": {
            str(tol): float(np.mean([max_share(with_own(r.fresh_counts[tol], r.actual)) for r in results]))
            for tol in sorted(results[0].fresh_counts)},
        "majority_class_accuracy": max_share(actual),
        "actual_labels": {c.name: int(n) for c, n in zip(CLASSES, actual)},
    }
    if results[0].own_route_counts is not None:  # --redraw-routes
        route_moves: collections.Counter[str] = collections.Counter()
        for r in results:
            route_moves.update(r.route_moves)
        summary.update({
            "ceiling_routes_granted": float(np.mean([max_share(r.own_route_counts) for r in results])),
            "other_route_state_share": float(np.mean([1 - r.own_route_counts.sum() / r.chain_counts.sum()
                                                      for r in results])),
            "scenes_visiting_other_routes": float(np.mean([r.own_route_counts.sum() < r.chain_counts.sum()
                                                           for r in results])),
            "routes_frozen_share": float(np.mean([r.routes_frozen for r in results])),
            "route_moves": dict(sorted(route_moves.items())),
        })
    return summary


def grouped(results: Sequence[SceneResult], key: str) -> dict[str, list[SceneResult]]:
    groups: dict[str, list[SceneResult]] = collections.defaultdict(list)
    for r in results:
        groups[getattr(r, key)].append(r)
    return dict(sorted(groups.items()))


def report(results: Sequence[SceneResult], tolerance_m: float) -> dict[str, object]:
    return {
        "all": summarise(results, tolerance_m),
        "by_family": {k: summarise(v, tolerance_m) for k, v in grouped(results, "family").items()},
        "by_behaviour": {k: summarise(v, tolerance_m) for k, v in grouped(results, "behaviour").items()},
    }


def format_table(summary: dict[str, object]) -> str:
    """The summary as a text table (one row per group)."""
    moves = list(summary["all"]["accepted_per_scene"])
    lines = [f"{'group':14s} {'scenes':>6s} {'ceiling':>7s} {'none/int':>8s} {'determ.':>7s} {'plug-in':>7s} "
             f"{'(fresh)':>7s} {'major.':>6s} " + " ".join(f"{'acc ' + m:>10s}" for m in moves)]

    def row(name: str, s: dict) -> str:
        fresh = s["plug_in_accuracy_with_fresh"]
        accepted = " ".join(f"{s['accepted_per_scene'][m]:10.2f}" for m in moves)
        return (f"{name:14s} {s['scenes']:6d} {s['ceiling']:7.3f} {s['ceiling_none_vs_interaction']:8.3f} "
                f"{s['determined_share']:7.3f} {s['plug_in_accuracy']:7.3f} "
                f"{'-' if fresh is None else f'{fresh:.3f}':>7s} {s['majority_class_accuracy']:6.3f} {accepted}")

    lines.append(row("all", summary["all"]))
    lines.append("-- by family")
    lines += [row(name, s) for name, s in summary["by_family"].items()]
    lines.append("-- by the scene's (hidden) behaviour: only plug-in columns are accuracies, ceiling = posterior sharpness")
    lines += [row(name, s) for name, s in summary["by_behaviour"].items()]
    overall = summary["all"]
    if "ceiling_routes_granted" in overall:
        lines.append("-- routes hidden (--redraw-routes) vs granted (the same chain's states on the scene's own pair "
                     "routes); route proposals: per scene, acceptance rate, rejections")
        lines.append(f"{'group':14s} {'scenes':>6s} {'hidden':>7s} {'granted':>7s} {'other-rt':>8s} {'visited':>7s} "
                     f"{'frozen':>6s} {'prop/sc':>7s} {'acc/sc':>6s} {'rate':>6s}  rejections")
        for name, s in [("all", overall), *summary["by_family"].items()]:
            moves_ = s["route_moves"]
            rate = s["acceptance_rate"]["route"]
            rejected = ", ".join(f"{k.split(': ')[1]} {v}" for k, v in moves_.items() if k.startswith("rejected"))
            lines.append(f"{name:14s} {s['scenes']:6d} {s['ceiling']:7.3f} {s['ceiling_routes_granted']:7.3f} "
                         f"{s['other_route_state_share']:8.3f} {s['scenes_visiting_other_routes']:7.3f} "
                         f"{s['routes_frozen_share']:6.3f} {s['proposed_per_scene']['route']:7.2f} "
                         f"{s['accepted_per_scene']['route']:6.2f} {'-' if rate is None else f'{rate:.3f}':>6s}  "
                         f"{rejected}; approach changed {moves_.get('approach changed', 0)} "
                         f"(accepted {moves_.get('approach changed accepted', 0)})")
    lines.append(f"plug-in: {overall['scenes_with_fresh']} scenes had an accepted fresh draw; the others "
                 f"(chain fallback) scored {overall['plug_in_accuracy_without_fresh']}")
    lines.append("fresh-draw-only ceiling (own state + accepted fresh draws) by history tolerance: "
                 + ", ".join(f"{tol} m: {value:.3f}" for tol, value in overall["fresh_ceiling_by_tolerance_m"].items()))
    return "\n".join(lines)


def scene_record(r: SceneResult) -> dict[str, object]:
    return {"seed": r.seed, "family": r.family, "behaviour": r.behaviour, "actual": r.actual.name,
            "chain_counts": r.chain_counts.tolist(),
            "fresh_counts": {str(t): c.tolist() for t, c in r.fresh_counts.items()},
            "proposed": r.proposed, "accepted": r.accepted, "rejections": r.rejections,
            **({} if r.own_route_counts is None else {"own_route_counts": r.own_route_counts.tolist(),
                                                      "routes_frozen": r.routes_frozen, "route_moves": r.route_moves})}
