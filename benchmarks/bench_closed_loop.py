"""Closed-loop speed on one CPU thread: each shipped spec, 8 s horizon, by reactor policy.

    python benchmarks/bench_closed_loop.py [--repeats 3] [--scenarios scenarios]

For every spec and policy it times whole `rollout` calls (median of `--repeats`, after one warm-up)
and prints the real-time factor (8 s simulated / wall seconds). Policies:
  m2i          the M2I reactor, replanning at 2 Hz (relation gate + conditional, shipped checkpoints);
               the other agents as the spec says (the oracle)
  m2i+idm      the M2I reactor, every other agent highway-env IDM
  idm only     every agent but the scripted influencer highway-env IDM (the issue's comparison)
  oracle, cv   the other reactors, others as the spec says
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

from m2i_sim.predict.m2i import M2IPredictor  # noqa: E402
from m2i_sim.sim.rollout import rollout  # noqa: E402
from m2i_sim.sim.scene import PolicyKind  # noqa: E402
from m2i_sim.sim.scene_policies import make_policies  # noqa: E402
from m2i_sim.sim.spec import load_spec  # noqa: E402
from timing import timed  # noqa: E402  (benchmarks/timing.py)


def all_idm(scene, reactor: PolicyKind):
    """The scene with every non-influencer agent on IDM, the reactor on `reactor`."""
    kinds = [PolicyKind.IDM] * scene.num_agents
    kinds[scene.reactor] = reactor
    return scene.__class__(**{**scene.__dict__, "policies": tuple(kinds)})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenarios", type=Path, default=Path(__file__).resolve().parents[1] / "scenarios")
    args = parser.parse_args()
    torch.set_num_threads(1)
    predictor = M2IPredictor.from_checkpoints()
    rows = []
    for path in sorted(args.scenarios.glob("*.toml")):
        scene = load_spec(path)
        horizon_s = scene.horizon_steps * scene.dt_s
        runs = {
            "m2i": (scene, PolicyKind.M2I),
            "m2i+idm": (all_idm(scene, PolicyKind.M2I), PolicyKind.M2I),
            "idm only": (all_idm(scene, PolicyKind.IDM), PolicyKind.IDM),
            "oracle": (scene, PolicyKind.ORACLE),
            "cv": (scene, PolicyKind.CV),
        }
        row = {"spec": scene.name, "agents": scene.num_agents}
        for label, (variant, kind) in runs.items():
            seconds = timed(lambda v=variant, k=kind: rollout(v, make_policies(v, k, predictor=predictor)),
                            args.repeats)
            row[label] = statistics.median(seconds)
        oracle = rollout(scene, make_policies(scene, PolicyKind.ORACLE))
        errors = oracle.tracking_error_m[scene.reactor, scene.current_index + 1:]
        row["track_mean"], row["track_max"] = float(np.mean(errors)), float(np.max(errors))
        row["horizon_s"] = horizon_s
        rows.append(row)

    labels = ["m2i", "m2i+idm", "idm only", "oracle", "cv"]
    print(f"{'spec':20s} {'A':>2s} " + " ".join(f"{label:>16s}" for label in labels)
          + f" {'m2i/idm':>8s} {'track m':>12s}")
    for row in rows:
        cells = " ".join(f"{row[label] * 1e3:7.0f} ms {row['horizon_s'] / row[label]:4.0f}x" for label in labels)
        print(f"{row['spec']:20s} {row['agents']:2d} {cells} {row['m2i+idm'] / row['idm only']:8.2f} "
              f"{row['track_mean']:5.2f}/{row['track_max']:5.2f}")
    med = {label: statistics.median(r[label] for r in rows) for label in labels}
    horizon = rows[0]["horizon_s"]
    print("median: " + ", ".join(f"{label} {med[label] * 1e3:.0f} ms ({horizon / med[label]:.0f}x real time)"
                                 for label in labels))
    print(f"median cost of the M2I reactor against the same scene with IDM only: "
          f"{statistics.median(r['m2i+idm'] / r['idm only'] for r in rows):.2f}x")


if __name__ == "__main__":
    main()
