"""Hold m2i_sim.metrics.motion against Waymo's official motion-metrics op on random problems.

    python benchmarks/waymo_crosscheck.py --waymo-python /path/to/waymo-venv/bin/python
        [--problems 300] [--seed 0] [--json OUT] [--keep DIR]

The op (waymo-open-dataset-tf-2-12-0 1.6.7 on tensorflow-cpu 2.13, numpy < 1.25) cannot share a
process with the project, so it runs in its own virtual environment through
`benchmarks/waymo_crosscheck_op.py`, and the two exchange arrays through .npz files. It is never a
dependency of the package, its tests or CI. One way to build that environment (python 3.11):
    python3.11 -m venv /tmp/wodvenv
    /tmp/wodvenv/bin/pip install tensorflow-cpu==2.13.1 "numpy<1.25"
    /tmp/wodvenv/bin/pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7

Problems (seeded): 91-step 10 Hz tracks of 2-6 vehicles moving in mixed ways (parked, straight,
speeding up, braking, left and right turns, U-turns, lane changes) near each other so that boxes
overlap; invalid steps (gaps, tracks that end early or start after the current step, now and then
a predicted agent invalid at the horizon or at the current step), padded the tf.Example way (-1 in
every field); K = 6 samples of graded noise around the truth (easy and hard problems), their scores
often tied (rounded, or all equal), now and then all zero or negative (log-probabilities).
Four sets: joint (2 agents) and marginal (1 agent), each at 10 Hz (80 predicted steps; horizons at
steps 29/49/79) and at 2 Hz (16 steps; 5/9/15), the ground truth at 10 Hz for both. Every set is
scored by the op (all problems in one call, and one call per problem) and by
`MotionMetricsAccumulator` with `MotionMetricsConfig.womd_10hz()` / `womd_2hz()`.

Reported per set and horizon: both values of each metric and their difference, the relative
difference of minADE/minFDE, the counts of misses and overlaps on both sides, and how many
problems disagree one by one (per-problem miss, overlap, minADE, minFDE, single-problem mAP).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from m2i_sim.metrics.motion import MotionMetricsAccumulator, MotionMetricsConfig, MotionScene

NUM_STEPS = 91
CURRENT = 10
NUM_SAMPLES = 6
DT_S = 0.1
OP_SCRIPT = Path(__file__).resolve().parent / "waymo_crosscheck_op.py"
MOTIONS = ("parked", "straight", "speed_up", "brake", "left_turn", "right_turn", "left_u_turn", "right_u_turn",
           "lane_change")


def _motion(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Speed (T,) and yaw rate (T,) profiles of one kind of motion at 10 Hz."""
    t = np.arange(NUM_STEPS) * DT_S
    speed = np.full(NUM_STEPS, rng.uniform(3.0, 15.0))
    yaw_rate = np.zeros(NUM_STEPS)
    start_s, duration_s = rng.uniform(0.0, 4.0), rng.uniform(2.0, 5.0)
    window = (t >= start_s) & (t < start_s + duration_s)
    if kind == "parked":
        speed[:] = rng.uniform(0.0, 0.3)
    elif kind == "speed_up":
        speed = np.clip(rng.uniform(0.0, 4.0) + rng.uniform(0.5, 2.5) * t, 0.0, 20.0)
    elif kind == "brake":
        speed = np.clip(rng.uniform(6.0, 15.0) - rng.uniform(1.0, 4.0) * t, 0.0, None)
    elif kind in ("left_turn", "right_turn"):
        speed[:] = rng.uniform(4.0, 10.0)
        yaw_rate[window] = (1 if kind == "left_turn" else -1) * rng.uniform(0.35, 0.65) * math.pi / duration_s
    elif kind in ("left_u_turn", "right_u_turn"):
        speed[:] = rng.uniform(2.5, 6.0)
        yaw_rate[window] = (1 if kind == "left_u_turn" else -1) * rng.uniform(0.9, 1.1) * math.pi / duration_s
    elif kind == "lane_change":
        yaw_rate[window] = rng.choice([-1, 1]) * 0.15 * np.sin(2 * math.pi * (t[window] - start_s) / duration_s)
    return speed, yaw_rate


def _track(rng: np.random.Generator, kind: str) -> np.ndarray:
    """One vehicle's true state (T, 7): x, y, length, width, heading, vx, vy, from a unicycle at 10 Hz."""
    speed, yaw_rate = _motion(rng, kind)
    heading = rng.uniform(-math.pi, math.pi) + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * DT_S)])
    heading -= heading[CURRENT] - heading[0]  # the drawn heading holds at the current step
    velocity = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)  # (T, 2)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(velocity[:-1] * DT_S, axis=0)])
    xy += rng.uniform(-15.0, 15.0, 2) - xy[CURRENT]  # near the other vehicles now
    size = np.array([rng.uniform(3.8, 5.5), rng.uniform(1.7, 2.2)])
    return np.concatenate([xy, np.broadcast_to(size, (NUM_STEPS, 2)), heading[:, None], velocity], axis=1)


def _validity(rng: np.random.Generator, predicted: bool) -> np.ndarray:
    """(T,) validity: gaps, early ends, late starts; predicted agents mostly valid now."""
    valid = np.ones(NUM_STEPS, bool)
    roll = rng.random()
    if roll < 0.25:  # a gap
        start = int(rng.integers(0, NUM_STEPS - 5))
        valid[start: start + int(rng.integers(1, 30))] = False
    elif roll < 0.35:  # the track ends early
        valid[int(rng.integers(CURRENT + 1, NUM_STEPS)):] = False
    elif roll < 0.45 and not predicted:  # appears after the current step
        valid[: int(rng.integers(CURRENT + 1, NUM_STEPS - 10))] = False
    elif roll < 0.5:  # scattered drop-outs, sometimes on a horizon step
        valid[rng.integers(0, NUM_STEPS, int(rng.integers(1, 10)))] = False
    if predicted and rng.random() < 0.05:
        valid[CURRENT] = False
    if not valid.any():
        valid[int(rng.integers(0, NUM_STEPS))] = True  # the op drops tracks with no valid step
    return valid


def _scores(rng: np.random.Generator) -> np.ndarray:
    scores = rng.dirichlet(np.ones(NUM_SAMPLES))
    roll = rng.random()
    if roll < 0.3:
        scores = np.round(scores, 1)  # ties, zeros included
    elif roll < 0.4:
        scores = np.full(NUM_SAMPLES, 1.0 / NUM_SAMPLES)
    elif roll < 0.42:
        scores = np.zeros(NUM_SAMPLES)
    elif roll < 0.47:  # log-probabilities: a negative sum, which the op's overlap normalisation flips
        scores = np.log(scores)
    return scores.astype(np.float32)


def _samples(rng: np.random.Generator, truth: np.ndarray, difficulty: float) -> np.ndarray:
    """K predictions (K, 80, 2) around one agent's true future (80, 7), of graded noise times `difficulty`."""
    t = np.arange(1, NUM_STEPS - CURRENT) * DT_S  # (80,)
    heading = truth[CURRENT + 1:, 4]
    forward = np.stack([np.cos(heading), np.sin(heading)], -1)
    left = np.stack([-np.sin(heading), np.cos(heading)], -1)
    out = []
    for _ in range(NUM_SAMPLES):
        level = difficulty * rng.choice([0.0, 0.3, 1.0, 2.5, 5.0, 8.0], p=[0.1, 0.2, 0.2, 0.2, 0.2, 0.1])
        along = level * (rng.normal() * t + rng.normal() * t ** 2 / 4)
        across = level * (rng.normal() * t + 0.2 * rng.normal(size=t.size).cumsum() * DT_S)
        out.append(truth[CURRENT + 1:, :2] + along[:, None] * forward + across[:, None] * left)
    return np.stack(out)


def make_problem(rng: np.random.Generator, num_predicted: int) -> dict[str, np.ndarray]:
    """One scenario: gt (A, 91, 7) padded with -1, valid (A, 91), pred (K, N, 80, 2), scores (K,)."""
    num_agents = int(rng.integers(max(2, num_predicted), 7))
    truth = np.stack([_track(rng, str(rng.choice(MOTIONS))) for _ in range(num_agents)])  # (A, T, 7)
    valid = np.stack([_validity(rng, a < num_predicted) for a in range(num_agents)])  # (A, T)
    difficulty = rng.choice([0.2, 1.0])  # easy problems (mostly hits) and hard ones (mostly misses)
    pred = np.stack([_samples(rng, truth[a], difficulty) for a in range(num_predicted)], axis=1)  # (K, N, 80, 2)
    gt = np.where(valid[..., None], truth, -1.0)  # tf.Example padding
    return dict(gt=gt.astype(np.float32), valid=valid, pred=pred.astype(np.float32), scores=_scores(rng))


def motion_scene(problem: dict[str, np.ndarray], num_predicted: int, steps_per_prediction: int) -> MotionScene:
    """The project's view of a problem: agents 0..N-1 predicted, the rest other objects; gt at 10 Hz."""
    gt, valid = problem["gt"].astype(np.float64), problem["valid"]
    future = slice(CURRENT + 1, NUM_STEPS)
    speed = np.hypot(gt[..., 5], gt[..., 6])  # (A, T)
    agents, others = slice(0, num_predicted), slice(num_predicted, None)
    pred = problem["pred"][:, :, steps_per_prediction - 1:: steps_per_prediction]  # (K, N, TP, 2)
    return MotionScene(
        pred_xy_m=pred, scores=problem["scores"], gt_xy_m=gt[agents, future, :2], gt_heading_rad=gt[agents, future, 4],
        gt_speed_mps=speed[agents, future], gt_valid=valid[agents, future], current_xy_m=gt[agents, CURRENT, :2],
        current_heading_rad=gt[agents, CURRENT, 4], current_speed_mps=speed[agents, CURRENT],
        length_m=gt[agents, future, 2], width_m=gt[agents, future, 3], current_valid=valid[agents, CURRENT],
        others_xy_m=gt[others, future, :2], others_heading_rad=gt[others, future, 4],
        others_length_m=gt[others, future, 2], others_width_m=gt[others, future, 3],
        others_valid=valid[others, future], others_current_valid=valid[others, CURRENT])


def op_inputs(problems: list[dict[str, np.ndarray]], num_predicted: int, config: MotionMetricsConfig,
              steps_per_prediction: int) -> dict[str, np.ndarray]:
    """The op's tensors for all problems (one scenario per batch row), agents padded to the largest scene."""
    num_agents = max(p["gt"].shape[0] for p in problems)
    batch = len(problems)
    gt = np.full((batch, num_agents, NUM_STEPS, 7), -1.0, np.float32)
    valid = np.zeros((batch, num_agents, NUM_STEPS), bool)
    for b, p in enumerate(problems):
        gt[b, : p["gt"].shape[0]] = p["gt"]
        valid[b, : p["gt"].shape[0]] = p["valid"]
    pred = np.stack([p["pred"][:, :, steps_per_prediction - 1:: steps_per_prediction] for p in problems])[:, None]
    return dict(
        prediction_trajectory=pred.astype(np.float32),
        prediction_score=np.stack([p["scores"] for p in problems])[:, None],
        ground_truth_trajectory=gt, ground_truth_is_valid=valid,
        prediction_ground_truth_indices=np.broadcast_to(np.arange(num_predicted), (batch, 1, num_predicted)).copy(),
        prediction_ground_truth_indices_mask=np.ones((batch, 1, num_predicted), bool),
        object_type=np.ones((batch, num_agents), np.int64),
        prediction_steps_per_second=np.array(round(1.0 / config.dt_s)),
        measurement_steps=np.array(config.horizon_steps),
        lateral_miss_threshold=np.array(config.lateral_miss_threshold_m),
        longitudinal_miss_threshold=np.array(config.longitudinal_miss_threshold_m), per_scene=np.array(True))


def run_op(waymo_python: str, inputs: dict[str, np.ndarray], workdir: Path, name: str) -> dict[str, np.ndarray]:
    source, target = workdir / f"{name}_in.npz", workdir / f"{name}_out.npz"
    np.savez(source, **inputs)
    done = subprocess.run([waymo_python, str(OP_SCRIPT), str(source), str(target)], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"the op failed on {name}:\n{done.stderr[-4000:]}")
    with np.load(target) as stored:
        return {key: stored[key] for key in stored.files}


def compare(problems: list[dict[str, np.ndarray]], num_predicted: int, config: MotionMetricsConfig,
            op: dict[str, np.ndarray]) -> dict[str, object]:
    """Ours against the op, per horizon: aggregate values and problem-by-problem disagreements."""
    ratio = config.track_steps_per_prediction_step
    acc = MotionMetricsAccumulator(config)
    singles = []
    for problem in problems:
        result = acc.add(motion_scene(problem, num_predicted, ratio))
        single = MotionMetricsAccumulator(config)
        single.add_result(result)
        singles.append(single.summary())
    summary = acc.summary()
    report: dict[str, object] = {}
    for i, horizon_s in enumerate(config.horizons_s):
        ours = summary[horizon_s]
        rows = [r.horizons[i] for r in acc.results]
        evaluable = [h for h in rows if h.hits is not None]
        per = {"minADE": op["scene_min_ade"][:, i], "minFDE": op["scene_min_fde"][:, i],
               "MR": op["scene_miss_rate"][:, i], "OR": op["scene_overlap_rate"][:, i],
               "mAP": op["scene_mean_average_precision"][:, i]}
        ade = np.array([h.min_ade_m for h in rows])
        fde = np.array([h.min_fde_m for h in rows])
        defined_miss = np.array([h.hits is not None for h in rows])
        miss = np.array([bool(h.miss) for h in rows])
        overlap = np.array([h.overlap for h in rows])
        single_map = np.array([s[horizon_s]["mAP"] for s in singles])
        row = {
            "num_problems": len(rows), "num_evaluable": len(evaluable),
            "ours": {k: ours[k] for k in ("minADE", "minFDE", "MR", "OR", "mAP")},
            "op": {"minADE": float(op["min_ade"][i]), "minFDE": float(op["min_fde"][i]),
                   "MR": float(op["miss_rate"][i]), "OR": float(op["overlap_rate"][i]),
                   "mAP": float(op["mean_average_precision"][i])},
            "misses": {"ours": int(miss[defined_miss].sum()), "op": round(float(op["miss_rate"][i]) * len(evaluable))},
            "overlaps": {"ours": int(overlap.sum()), "op": round(float(op["overlap_rate"][i]) * len(rows))},
            "disagreeing_problems": {
                "minADE": int((np.isfinite(ade) & ~np.isclose(ade, per["minADE"], rtol=1e-5, atol=0)).sum()),
                "minFDE": int((np.isfinite(fde) & ~np.isclose(fde, per["minFDE"], rtol=1e-5, atol=0)).sum()),
                "MR": int((defined_miss & (miss != (per["MR"] > 0.5))).sum()),
                "OR": int((overlap != (per["OR"] > 0.5)).sum()),
                "mAP": int((np.isfinite(single_map) & (np.abs(single_map - per["mAP"]) > 2e-4)).sum()),
            },
        }
        for name in ("minADE", "minFDE"):
            row[f"{name}_relative_difference"] = abs(ours[name] - row["op"][name]) / abs(row["op"][name])
        row["mAP_difference"] = abs(ours["mAP"] - row["op"]["mAP"])
        report[f"{horizon_s:g}s"] = row
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--waymo-python", required=True, help="python of the venv with the official op")
    parser.add_argument("--problems", type=int, default=300, help="problems per set (4 sets)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the report here")
    parser.add_argument("--keep", type=Path, help="keep the exchanged .npz files in this folder")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    report: dict[str, object] = {"problems_per_set": args.problems, "seed": args.seed}
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.keep or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        for kind, num_predicted in (("joint", 2), ("marginal", 1)):
            problems = [make_problem(rng, num_predicted) for _ in range(args.problems)]
            for rate, config in (("10Hz", MotionMetricsConfig.womd_10hz()), ("2Hz", MotionMetricsConfig.womd_2hz())):
                ratio = config.track_steps_per_prediction_step
                op = run_op(args.waymo_python, op_inputs(problems, num_predicted, config, ratio), workdir,
                            f"{kind}_{rate}")
                report[f"{kind}_{rate}"] = compare(problems, num_predicted, config, op)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main(sys.argv[1:])
