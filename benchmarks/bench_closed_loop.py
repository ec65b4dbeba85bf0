"""Closed-loop speed on one CPU thread: each shipped spec, 8 s horizon, by reactor policy.

    python benchmarks/bench_closed_loop.py [--repeats 3] [--scenarios scenarios] [--checkpoints DIR]

For every spec and policy it times whole `rollout` calls (median of `--repeats`, after one warm-up)
and prints the wall time per rollout and the real-time factor (8 s simulated / wall seconds). Policies
(the m2i ones replan at 2 Hz, with the models of `--checkpoints`, default the shipped ones):
  m2i          the plan-aware reactor (`Reactor.PLAN_AWARE`, `--reactor plan_aware`): one `ReactorPredictor.respond`
               forward per replan; the other agents as the spec says (the oracle)
  m2i paper    the paper's reactor (`Reactor.PAPER`): the relation gate, then the conditional (or
               marginal) predictor, two forwards per replan; others as the spec says
  m2i+idm      the plan-aware reactor, every other agent highway-env IDM
  idm only     every agent but the scripted influencer highway-env IDM (the issue's comparison)
  oracle, cv   the other reactors, others as the spec says
Then, per reactor (median over the specs), the two figures the issue asks for: the m2i scene's cost
against the same spec with IDM only (m2i / idm only, target <= 3x) and its real-time factor (target
>= 50x); for the plan-aware reactor also m2i+idm / idm only (the same agents on IDM, the reactor alone
differing). Without a plan-aware reactor in the directory (no reactor.pt) its rows are left out.
Also the tracking controller's error on the oracle reactor (metres; mean and max over steps).
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from m2i_sim.policies.learned import LearnedPolicyConfig, Reactor  # noqa: E402
from m2i_sim.predict.m2i import M2IPredictor  # noqa: E402
from m2i_sim.sim.rollout import rollout  # noqa: E402
from m2i_sim.sim.scene import PolicyKind  # noqa: E402
from m2i_sim.sim.scene_policies import make_policies  # noqa: E402
from m2i_sim.sim.spec import load_spec  # noqa: E402
from m2i_sim.training.torch_threads import one_torch_thread  # noqa: E402
from timing import timed  # noqa: E402  (benchmarks/timing.py)

# column label -> (what it is, the reactor's policy, the m2i reactor model (None: not learned), others on IDM)
POLICIES = {
    "m2i": ("m2i (plan-aware, one forward per replan)", PolicyKind.M2I, Reactor.PLAN_AWARE, False),
    "m2i paper": ("m2i paper (relation gate + conditional)", PolicyKind.M2I, Reactor.PAPER, False),
    "m2i+idm": ("m2i+idm (plan-aware, every other agent IDM)", PolicyKind.M2I, Reactor.PLAN_AWARE, True),
    "idm only": ("idm only (every agent but the influencer IDM)", PolicyKind.IDM, None, True),
    "oracle": ("oracle", PolicyKind.ORACLE, None, False),
    "cv": ("cv", PolicyKind.CV, None, False),
}
RATIO_TARGET, REAL_TIME_TARGET = 3.0, 50.0


def all_idm(scene, reactor: PolicyKind):
    """The scene with every non-influencer agent on IDM, the reactor on `reactor`."""
    kinds = [PolicyKind.IDM] * scene.num_agents
    kinds[scene.reactor] = reactor
    return scene.__class__(**{**scene.__dict__, "policies": tuple(kinds)})


def verdict(value: float, target: float, at_most: bool) -> str:
    return "met" if (value <= target if at_most else value >= target) else "missed"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenarios", type=Path, default=Path(__file__).resolve().parents[1] / "scenarios")
    parser.add_argument("--checkpoints", type=Path, default=None,
                        help="checkpoint directory (default: the shipped ones); its reactor.pt for the plan-aware rows")
    args = parser.parse_args()
    one_torch_thread()
    predictor = M2IPredictor.from_checkpoints(args.checkpoints)
    labels = [label for label, (_, _, reactor, _) in POLICIES.items()
              if reactor is not Reactor.PLAN_AWARE or predictor.has_reactor]
    print(f"checkpoints: {predictor.checkpoint_dir}; torch threads {torch.get_num_threads()}; "
          f"median of {args.repeats} rollouts after one warm-up")
    if not predictor.has_reactor:
        print("(no reactor.pt there: the plan-aware rows are left out)")
    for label in labels:
        print(f"  {label:10s} {POLICIES[label][0]}")
    rows = []
    for path in sorted(args.scenarios.glob("*.toml")):
        scene = load_spec(path)
        row = {"spec": scene.name, "agents": scene.num_agents, "horizon_s": scene.horizon_steps * scene.dt_s}
        for label in labels:
            _, kind, reactor, idm = POLICIES[label]
            variant = all_idm(scene, kind) if idm else scene
            learned = LearnedPolicyConfig(reactor=reactor) if reactor is not None else None
            seconds = timed(lambda v=variant, k=kind, c=learned: rollout(v, make_policies(v, k, predictor=predictor,
                                                                                          learned=c)),
                            args.repeats)
            row[label] = statistics.median(seconds)
        oracle = rollout(scene, make_policies(scene, PolicyKind.ORACLE))
        errors = oracle.tracking_error_m[scene.reactor, scene.current_index + 1:]
        row["track_mean"], row["track_max"] = float(np.mean(errors)), float(np.max(errors))
        rows.append(row)

    ratios = [label for label in ("m2i", "m2i paper") if label in labels]
    print(f"{'spec':20s} {'A':>2s} " + " ".join(f"{label:>16s}" for label in labels)
          + "".join(f" {label + '/idm':>13s}" for label in ratios) + f" {'track m':>12s}")
    for row in rows:
        cells = " ".join(f"{row[label] * 1e3:7.0f} ms {row['horizon_s'] / row[label]:4.0f}x" for label in labels)
        ratio_cells = "".join(f" {row[label] / row['idm only']:13.2f}" for label in ratios)
        print(f"{row['spec']:20s} {row['agents']:2d} {cells}{ratio_cells} "
              f"{row['track_mean']:5.2f}/{row['track_max']:5.2f}")
    med = {label: statistics.median(r[label] for r in rows) for label in labels}
    horizon = rows[0]["horizon_s"]
    print("median: " + ", ".join(f"{label} {med[label] * 1e3:.0f} ms ({horizon / med[label]:.0f}x real time)"
                                 for label in labels))
    for label in ratios:
        ratio = statistics.median(r[label] / r["idm only"] for r in rows)
        real_time = statistics.median(r["horizon_s"] / r[label] for r in rows)
        line = (f"{POLICIES[label][0]}: {label} / idm only {ratio:.2f}x (target <= {RATIO_TARGET:.0f}x: "
                f"{verdict(ratio, RATIO_TARGET, True)}), real-time factor {real_time:.0f}x (target >= "
                f"{REAL_TIME_TARGET:.0f}x: {verdict(real_time, REAL_TIME_TARGET, False)})")
        if label == "m2i":
            line += f"; m2i+idm / idm only {statistics.median(r['m2i+idm'] / r['idm only'] for r in rows):.2f}x"
        print(line)


if __name__ == "__main__":
    main()
