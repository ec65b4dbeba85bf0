"""Open loop on real scenes: does the shipped marginal model, trained on synthetic scenes, predict how
far a real vehicle drives?

The closed loop's learned reactor keeps the model's progress along its route (the path comes from the
route), so the progress the model predicts from a logged history is the first thing that has to
transfer. For every vehicle of the WOMD files given (default: the shared test files) that is valid now
and over the next 8 s and moves at least `MOVES_M` in them, the marginal model predicts its six modes
from the logged history (the other interacting agent: the nearest one valid now), and this prints:
the logged 8 s path length, constant velocity's (speed now x 8 s), the most likely mode's, their ratios
to the log's, and the most likely mode's and the best mode's final displacement (FDE) against constant
velocity's. Grouped by the speed now, since a model whose speed prior is wrong errs most far from it.

    python benchmarks/bench_real_openloop.py [FILES...] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from m2i_sim.features import window_from_scenario
from m2i_sim.predict.m2i import M2IPredictor, MarginalQuery
from m2i_sim.scenario.types import AgentType
from m2i_sim.scenario.womd import iter_womd

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
MOVES_M = 5.0
HORIZON_STEPS = 80
SPEED_BANDS_MPS = ((0.0, 2.0), (2.0, 6.0), (6.0, 40.0))


def nearest_other(scenario, agent: int) -> int:
    """The agent valid now nearest to `agent` (its role: the other interacting agent)."""
    t, ci = scenario.tracks, scenario.current_index
    d = np.hypot(t.x_m[:, ci] - t.x_m[agent, ci], t.y_m[:, ci] - t.y_m[agent, ci])
    d[agent] = np.inf
    d[~t.valid[:, ci]] = np.inf
    return int(np.argmin(d))


def path_length_m(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="*", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    files = args.files or sorted(SHARED.glob("*.tfrecord"))
    predictor = M2IPredictor.from_checkpoints()
    rows = []
    for path in files:
        for scenario in iter_womd(path):
            t, ci = scenario.tracks, scenario.current_index
            if t.num_steps - 1 - ci < HORIZON_STEPS:
                continue
            window = window_from_scenario(scenario)
            for agent in range(t.num_agents):
                span = slice(ci, ci + HORIZON_STEPS + 1)
                if t.agent_type[agent] != AgentType.VEHICLE or not t.valid[agent, span].all():
                    continue
                xy = np.stack([t.x_m[agent, span], t.y_m[agent, span]], axis=1).astype(np.float64)  # (81, 2)
                if np.linalg.norm(xy - xy[0], axis=1).max() < MOVES_M:
                    continue
                prediction = predictor.marginals([MarginalQuery(window, agent, nearest_other(scenario, agent))])[0]
                modes = prediction.trajectories  # (6, 80, 2)
                best = int(np.argmax(prediction.log_probs))
                speed = float(np.hypot(t.vx_mps[agent, ci], t.vy_mps[agent, ci]))
                heading = float(t.heading_rad[agent, ci])
                cv_end = xy[0] + speed * HORIZON_STEPS * scenario.dt_s * np.array([np.cos(heading), np.sin(heading)])
                fde = np.linalg.norm(modes[:, -1] - xy[-1], axis=1)  # (6,)
                rows.append({"file": path.name, "scenario_id": scenario.scenario_id, "track": int(t.track_id[agent]),
                             "speed_now_mps": speed, "log_m": path_length_m(xy),
                             "cv_m": speed * HORIZON_STEPS * scenario.dt_s,
                             "model_m": path_length_m(np.concatenate([xy[:1], modes[best]])),
                             "model_fde_m": float(fde[best]), "model_min_fde_m": float(fde.min()),
                             "cv_fde_m": float(np.linalg.norm(cv_end - xy[-1]))})
    print(f"{'speed now':>12} {'n':>3} {'log m':>7} {'cv/log':>7} {'model/log':>9} {'FDE model':>9} "
          f"{'minFDE':>7} {'FDE cv':>7}")
    summary = {}
    for low, high in (*SPEED_BANDS_MPS, (0.0, np.inf)):
        band = [r for r in rows if low <= r["speed_now_mps"] < high]
        if not band:
            continue
        name = "all" if np.isinf(high) else f"{low:g}-{high:g} m/s"
        s = {"vehicles": len(band), "log_m": float(np.mean([r["log_m"] for r in band])),
             "cv_over_log": float(np.mean([r["cv_m"] for r in band]) / np.mean([r["log_m"] for r in band])),
             "model_over_log": float(np.mean([r["model_m"] for r in band]) / np.mean([r["log_m"] for r in band])),
             **{key: float(np.mean([r[key] for r in band])) for key in ("model_fde_m", "model_min_fde_m", "cv_fde_m")}}
        summary[name] = s
        print(f"{name:>12} {s['vehicles']:3d} {s['log_m']:7.1f} {s['cv_over_log']:7.2f} {s['model_over_log']:9.2f} "
              f"{s['model_fde_m']:9.1f} {s['model_min_fde_m']:7.1f} {s['cv_fde_m']:7.1f}")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
