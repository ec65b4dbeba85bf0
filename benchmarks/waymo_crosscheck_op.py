"""The official Waymo motion-metrics op on problems stored as .npz (the other half of waymo_crosscheck.py).

    /path/to/waymo-venv/bin/python benchmarks/waymo_crosscheck_op.py IN.npz OUT.npz

Runs in a separate virtual environment with tensorflow-cpu 2.13 and waymo-open-dataset-tf-2-12-0
1.6.7 (numpy < 1.25), never in the project's: it imports neither m2i_sim nor anything but numpy,
tensorflow and waymo_open_dataset. IN.npz holds the op's own tensors for B scenarios (one
scenario per batch row, ids 0..B-1) and the configuration:
    prediction_trajectory (B, G, K, N, TP, 2) float32, prediction_score (B, G, K) float32,
    ground_truth_trajectory (B, A, 91, 7) float32 [x, y, length, width, heading, vx, vy],
    ground_truth_is_valid (B, A, 91) bool, prediction_ground_truth_indices (B, G, N) int64,
    prediction_ground_truth_indices_mask (B, G, N) bool, object_type (B, A) int64,
    prediction_steps_per_second () int, measurement_steps (3,) int, lateral_miss_threshold (3,),
    longitudinal_miss_threshold (3,), per_scene () bool.
OUT.npz: min_ade, min_fde, miss_rate, overlap_rate, mean_average_precision, each (S,) over the
config's measurement steps for TYPE_VEHICLE over all B scenarios; with per_scene also the same
names with a "scene_" prefix, (B, S), from one op call per scenario.
"""

from __future__ import annotations

import sys

import numpy as np

OUTPUTS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")


def _config(data: dict) -> bytes:
    from waymo_open_dataset.protos import motion_metrics_pb2

    config = motion_metrics_pb2.MotionMetricsConfig()
    config.track_steps_per_second = 10
    config.prediction_steps_per_second = int(data["prediction_steps_per_second"])
    config.track_history_samples = 10
    config.track_future_samples = 80
    config.speed_lower_bound = 1.4
    config.speed_upper_bound = 11.0
    config.speed_scale_lower = 0.5
    config.speed_scale_upper = 1.0
    config.max_predictions = 6
    for step, lateral, longitudinal in zip(data["measurement_steps"], data["lateral_miss_threshold"],
                                           data["longitudinal_miss_threshold"]):
        step_config = config.step_configurations.add()
        step_config.measurement_step = int(step)
        step_config.lateral_miss_threshold = float(lateral)
        step_config.longitudinal_miss_threshold = float(longitudinal)
    return config.SerializeToString()


def _run(data: dict, config: bytes, rows: slice) -> dict[str, np.ndarray]:
    import tensorflow as tf
    from waymo_open_dataset.metrics.ops import py_metrics_ops

    outputs = py_metrics_ops.motion_metrics(
        prediction_trajectory=tf.constant(data["prediction_trajectory"][rows], tf.float32),
        prediction_score=tf.constant(data["prediction_score"][rows], tf.float32),
        ground_truth_trajectory=tf.constant(data["ground_truth_trajectory"][rows], tf.float32),
        ground_truth_is_valid=tf.constant(data["ground_truth_is_valid"][rows], tf.bool),
        prediction_ground_truth_indices=tf.constant(data["prediction_ground_truth_indices"][rows], tf.int64),
        prediction_ground_truth_indices_mask=tf.constant(data["prediction_ground_truth_indices_mask"][rows], tf.bool),
        object_type=tf.constant(data["object_type"][rows], tf.int64),
        config=config)
    num_steps = len(data["measurement_steps"])
    # breakdowns: VEHICLE, PEDESTRIAN, CYCLIST, each over the measurement steps; keep VEHICLE
    return {name: np.asarray(value.numpy())[:num_steps] for name, value in zip(OUTPUTS, outputs)}


def main(argv: list[str]) -> None:
    if len(argv) != 2:
        raise SystemExit("usage: waymo_crosscheck_op.py IN.npz OUT.npz")
    with np.load(argv[0]) as stored:
        data = {key: stored[key] for key in stored.files}
    config = _config(data)
    result = _run(data, config, slice(None))
    if bool(data.get("per_scene", False)):
        num_scenes = data["prediction_trajectory"].shape[0]
        per_scene = [_run(data, config, slice(b, b + 1)) for b in range(num_scenes)]
        for name in OUTPUTS:
            result[f"scene_{name}"] = np.stack([row[name] for row in per_scene])
    np.savez(argv[1], **result)


if __name__ == "__main__":
    main(sys.argv[1:])
