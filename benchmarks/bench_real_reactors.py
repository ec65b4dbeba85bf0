"""Reactors on real maps: every moving vehicle of the WOMD files given, in turn, as the closed loop's reactor.

A real file holds few interacting pairs, but every vehicle that drives through the scene is a test of
whether a policy can drive there. For each scene of the files (default: the shared test files) and
each vehicle or cyclist that is valid now and over the whole horizon and moves at least `MOVES_M` in it,
the scene is rolled out with that vehicle as the reactor (the influencer: the scene's interacting-pair
influencer, or its partner when the vehicle is that influencer; every other agent replays its log) under
each policy, and scored against the reactor's log (`m2i-sim rollout`'s scores): collided, off-road,
kinematically feasible, ADE / FDE vs the log, and the logged order where the pair has a conflict; and
for each collision who the reactor first touched (`first_contact`: a car ahead, a follower behind).

    python benchmarks/bench_real_reactors.py [FILES...] [--policies oracle,idm,cv,m2i] [--horizon-s 8]
                                             [--traffic log|idm|oracle] [--reactor paper|plan_aware]
                                             [--mode clear_of_plans|most_likely] [--replan-hz 2]
                                             [--route-choice by_modes|given] [--no-leader-guard] [--json OUT]
                                             [--checkpoints DIR]
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np

from m2i_sim.policies.learned import LearnedPolicyConfig, ModeChoice, Reactor, RouteChoice
from m2i_sim.scenario.types import AgentType
from m2i_sim.scenario.womd import iter_womd
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.sim.womd_scene import scene_from_womd
from m2i_sim.studies.single_rollout import rollout_with_reference

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
MOVES_M = 5.0
KEYS = ("reactor_collided", "reactor_offroad", "reactor_feasible", "fidelity_ade_m", "fidelity_fde_m", "order_agrees")


def reactors(scenario, horizon_steps: int) -> list[tuple[int, int]]:
    """(influencer track id, reactor track id) for every vehicle that can be the reactor (module docstring)."""
    tracks, ci = scenario.tracks, scenario.current_index
    base = scene_from_womd(scenario, reactor_policy=PolicyKind.CV, horizon_s=horizon_steps * scenario.dt_s)
    influencer = int(base.log.track_id[base.influencer])
    partner = int(base.log.track_id[base.reactor])
    pairs = []
    for agent in range(tracks.num_agents):
        window = slice(ci, ci + horizon_steps + 1)
        routed = tracks.agent_type[agent] in (AgentType.VEHICLE, AgentType.CYCLIST)
        if not routed or not tracks.valid[agent, window].all():
            continue
        xy = np.stack([tracks.x_m[agent, window], tracks.y_m[agent, window]], axis=1)
        if np.linalg.norm(xy - xy[0], axis=1).max() < MOVES_M:
            continue
        track = int(tracks.track_id[agent])
        pairs.append((partner if track == influencer else influencer, track))
    return pairs


def first_contact(result, reactor: int) -> dict | None:
    """The reactor's first collision: with whom (name, what drives it), where the other was (ahead,
    behind or beside, along the reactor's heading then) and when (s after now); None without one."""
    hits = [e for e in result.events if e.kind.value == "collision" and reactor in e.agents]
    if not hits:
        return None
    step = hits[0].step
    other = next(a for a in hits[0].agents if a != reactor)
    t = result.tracks
    heading = t.heading_rad[reactor, step]
    along_m = ((t.x_m[other, step] - t.x_m[reactor, step]) * np.cos(heading)
               + (t.y_m[other, step] - t.y_m[reactor, step]) * np.sin(heading))
    where = "ahead" if along_m > 1.0 else "behind" if along_m < -1.0 else "beside"
    who = "influencer" if other == result.influencer else result.policies[other]
    return {"with": result.names[other], "driven_by": who, "where": where,
            "t_s": round((step - result.current_index) * result.dt_s, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="*", type=Path)
    parser.add_argument("--policies", default="oracle,idm,cv,m2i")
    parser.add_argument("--horizon-s", type=float, default=8.0)
    parser.add_argument("--traffic", default="log", choices=["log", "idm", "oracle"])
    parser.add_argument("--reactor", default=Reactor.PLAN_AWARE.value, choices=[r.value for r in Reactor])
    parser.add_argument("--mode", default=ModeChoice.CLEAR_OF_PLANS.value,
                        choices=[ModeChoice.CLEAR_OF_PLANS.value, ModeChoice.MOST_LIKELY.value])
    parser.add_argument("--replan-hz", type=float, default=LearnedPolicyConfig.replan_hz)
    parser.add_argument("--no-leader-guard", action="store_true")
    parser.add_argument("--route-choice", default=LearnedPolicyConfig.route_choice.value,
                        choices=[c.value for c in RouteChoice])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--checkpoints", type=Path, help="model directory (default: the shipped checkpoints)")
    args = parser.parse_args()
    files = args.files or sorted(SHARED.glob("*.tfrecord"))
    kinds = [PolicyKind(name) for name in args.policies.split(",")]
    predictor = None
    if any(k in (PolicyKind.M2I, PolicyKind.MARGINAL) for k in kinds):
        from m2i_sim.predict.m2i import M2IPredictor

        predictor = M2IPredictor.from_checkpoints(args.checkpoints)
    config = RolloutConfig()
    learned = LearnedPolicyConfig(replan_hz=args.replan_hz, mode=ModeChoice(args.mode), reactor=Reactor(args.reactor),
                                  route_choice=RouteChoice(args.route_choice),
                                  clear_of_leaders=not args.no_leader_guard)
    rows = []
    for path in files:
        for scenario in iter_womd(path):
            left_steps = scenario.tracks.num_steps - 1 - scenario.current_index
            horizon_steps = min(round(args.horizon_s / scenario.dt_s), left_steps)
            for influencer, reactor in reactors(scenario, horizon_steps):
                scene = scene_from_womd(scenario, influencer=influencer, reactor=reactor,
                                        horizon_s=horizon_steps * scenario.dt_s, traffic=PolicyKind(args.traffic))
                for kind in kinds:
                    started = time.perf_counter()
                    run = rollout_with_reference(scene, kind, config, predictor=predictor, learned=learned)
                    scores = run.score.as_dict()
                    rows.append({"file": path.name, "scenario_id": scenario.scenario_id, "influencer": influencer,
                                 "reactor": reactor, "policy": kind.value, "seconds": time.perf_counter() - started,
                                 **{key: scores.get(key) for key in KEYS},
                                 "first_contact": first_contact(run.result, scene.reactor)})
                    print(json.dumps(rows[-1]), flush=True)
    summary = {}
    for kind in kinds:
        mine = [r for r in rows if r["policy"] == kind.value]
        ordered = [r["order_agrees"] for r in mine if r["order_agrees"] is not None]
        summary[kind.value] = {
            "reactors": len(mine),
            "collides": float(np.mean([bool(r["reactor_collided"]) for r in mine])) if mine else None,
            "off_road": float(np.mean([bool(r["reactor_offroad"]) for r in mine])) if mine else None,
            "feasible": float(np.mean([bool(r["reactor_feasible"]) for r in mine])) if mine else None,
            "ade_vs_log_m": float(np.mean([r["fidelity_ade_m"] for r in mine])) if mine else None,
            "fde_vs_log_m": float(np.mean([r["fidelity_fde_m"] for r in mine])) if mine else None,
            "logged_order": float(np.mean(ordered)) if ordered else None, "with_order": len(ordered),
            "median_seconds": float(np.median([r["seconds"] for r in mine])) if mine else None,
            "first_contacts": dict(collections.Counter(f"{c['driven_by']} {c['where']}" for c in
                                                       (r["first_contact"] for r in mine) if c))}
    print(f"{'policy':8} {'reactors':>8} {'collides':>8} {'off-road':>8} {'feasible':>8} {'ADE m':>7} {'FDE m':>7} "
          f"{'order':>6} {'n':>3} {'s/run':>6}")
    for name, s in summary.items():
        cells = [s["collides"], s["off_road"], s["feasible"], s["ade_vs_log_m"], s["fde_vs_log_m"], s["logged_order"]]
        text = " ".join(f"{c:8.3f}" if c is not None else f"{'-':>8}" for c in cells)
        print(f"{name:8} {s['reactors']:8d} {text} {s['with_order']:3d} {s['median_seconds']:6.2f}")
    for name, s in summary.items():
        print(f"{name}: first contacts (what drives the other agent, where it was) {s['first_contacts']}")
    if args.json:
        args.json.write_text(json.dumps({"traffic": args.traffic, "horizon_s": args.horizon_s, "reactor": args.reactor,
                                         "mode": args.mode, "replan_hz": args.replan_hz,
                                         "route_choice": args.route_choice,
                                         "leader_guard": not args.no_leader_guard,
                                         "checkpoints": str(args.checkpoints) if args.checkpoints else "shipped",
                                         "summary": summary,
                                         "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
