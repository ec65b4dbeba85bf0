"""The motion metrics against numbers recorded from Waymo's official op, without the op installed.

`benchmarks/waymo_crosscheck.py` generates seeded problems (joint and marginal, mixed motion types,
invalid steps with tf.Example padding, tied scores) and scores them with the official op
(waymo-open-dataset 1.6.7) in a separate virtual environment. The op's outputs for its first
40 + 40 problems of seed 7 are recorded below, from
    python benchmarks/waymo_crosscheck.py --waymo-python WAYMO_VENV/bin/python --problems 40 --seed 7 --json OUT
(the "op" entries of OUT, rounded to 7 digits). If the problem generator changes, re-record them.
Tolerances are the issue's: minADE/minFDE 1e-5 relative, miss and overlap counts identical, mAP 2e-4.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from m2i_sim.metrics.motion import MotionMetricsAccumulator, MotionMetricsConfig

CROSSCHECK = Path(__file__).resolve().parents[1] / "benchmarks" / "waymo_crosscheck.py"
SEED, NUM_PROBLEMS = 7, 40

# {set: {horizon: the op's minADE, minFDE, MR, OR, mAP}} (TYPE_VEHICLE breakdown)
OP = {
    "joint_10Hz": {"3s": (0.5967347, 1.2107297, 0.4545455, 0.225, 0.056965),
                   "5s": (1.1115539, 2.0655167, 0.4285714, 0.225, 0.0858338),
                   "8s": (2.006474, 4.793725, 0.5142857, 0.225, 0.0793048)},
    "joint_2Hz": {"3s": (0.6864833, 1.2107297, 0.4545455, 0.125, 0.056965),
                  "5s": (1.1827503, 2.0655167, 0.4285714, 0.125, 0.0858338),
                  "8s": (2.1548204, 4.793725, 0.5142857, 0.125, 0.0793048)},
    "marginal_10Hz": {"3s": (0.2468646, 0.3444222, 0.0833333, 0.325, 0.6025845),
                      "5s": (0.4433859, 1.1029533, 0.0909091, 0.35, 0.6378518),
                      "8s": (0.9715132, 2.5187209, 0.2285714, 0.375, 0.5002441)},
    "marginal_2Hz": {"3s": (0.267507, 0.3444222, 0.0833333, 0.175, 0.6025845),
                     "5s": (0.5031929, 1.1029533, 0.0909091, 0.175, 0.6378518),
                     "8s": (1.0463058, 2.5187209, 0.2285714, 0.225, 0.5002441)},
}


@pytest.fixture(scope="module")
def crosscheck():
    spec = importlib.util.spec_from_file_location("waymo_crosscheck_for_tests", CROSSCHECK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


@pytest.fixture(scope="module")
def problems(crosscheck):
    rng = np.random.default_rng(SEED)  # the order waymo_crosscheck.main draws them in
    joint = [crosscheck.make_problem(rng, 2) for _ in range(NUM_PROBLEMS)]
    marginal = [crosscheck.make_problem(rng, 1) for _ in range(NUM_PROBLEMS)]
    return {"joint": (joint, 2), "marginal": (marginal, 1)}


@pytest.mark.parametrize("name", sorted(OP))
def test_equal_to_the_recorded_official_op(name, crosscheck, problems):
    kind, rate = name.split("_")
    config = MotionMetricsConfig.womd_10hz() if rate == "10Hz" else MotionMetricsConfig.womd_2hz()
    chosen, num_predicted = problems[kind]
    acc = MotionMetricsAccumulator(config)
    for problem in chosen:
        acc.add(crosscheck.motion_scene(problem, num_predicted, config.track_steps_per_prediction_step))
    summary = acc.summary()
    for horizon, (min_ade, min_fde, miss_rate, overlap_rate, mean_ap) in OP[name].items():
        ours = summary[float(horizon[:-1])]
        evaluable = int(ours["num_scenes"])
        assert ours["minADE"] == pytest.approx(min_ade, rel=1e-5), (name, horizon)
        assert ours["minFDE"] == pytest.approx(min_fde, rel=1e-5), (name, horizon)
        assert round(ours["MR"] * evaluable) == round(miss_rate * evaluable), (name, horizon)
        assert round(ours["OR"] * NUM_PROBLEMS) == round(overlap_rate * NUM_PROBLEMS), (name, horizon)
        assert abs(ours["mAP"] - mean_ap) <= 2e-4, (name, horizon)


def test_the_op_runner_imports_nothing_of_the_project():
    runner = CROSSCHECK.with_name("waymo_crosscheck_op.py").read_text(encoding="utf-8")
    assert "m2i_sim" not in runner.replace("imports neither m2i_sim", "")
    assert 'if __name__ == "__main__":' in runner
