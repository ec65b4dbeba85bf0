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
    "joint_10Hz": {"3s": (1.2021687, 2.5181739, 0.8484849, 0.475, 0.0167603),
                   "5s": (2.1058555, 4.1023006, 0.75, 0.5, 0.0472783),
                   "8s": (3.4219718, 5.8529754, 0.7857143, 0.5, 0.1487879)},
    "joint_2Hz": {"3s": (1.3486576, 2.5181739, 0.8484849, 0.425, 0.0167603),
                  "5s": (2.2879972, 4.1023006, 0.75, 0.45, 0.0472783),
                  "8s": (3.5919626, 5.8529754, 0.7857143, 0.45, 0.1487879)},
    "marginal_10Hz": {"3s": (0.3415239, 0.641372, 0.1842105, 0.175, 0.1595547),
                      "5s": (0.6019875, 1.3674065, 0.2222222, 0.2, 0.1551006),
                      "8s": (1.1675318, 3.0767715, 0.2647059, 0.2, 0.1587628)},
    "marginal_2Hz": {"3s": (0.3768069, 0.641372, 0.1842105, 0.125, 0.1595547),
                     "5s": (0.654846, 1.3674065, 0.2222222, 0.15, 0.1551006),
                     "8s": (1.2330557, 3.0767715, 0.2647059, 0.15, 0.1587628)},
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
