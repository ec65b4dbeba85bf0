"""Command-line options checked by their effect: rollout --rrd, --replan-hz, --mode, --perfect-tracking;
sweep --oracle and --resume; a tiny train-all whose four checkpoints load back."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import m2i_sim
from m2i_sim.cli import main
from m2i_sim.models import load_checkpoint
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.sim.spec import load_spec
from m2i_sim.studies.sweep import TIMING_KEYS
from m2i_sim.viz.recording import recording_content

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
# At the roundabout entry the paper reactor's most likely modes run into the circulating car's plan, so
# the default mode choice (clear_of_plans) drives fallback plans there: the safety layer acts. (The
# plan-aware reactor waits at the entry by itself; these tests are about the guard, so they name the
# paper's reactor.)
ROUNDABOUT = SCENARIOS / "roundabout_entry.toml"


def _rollout(tmp_path: Path, name: str, *options: str) -> tuple[dict, dict[str, list[dict]]]:
    """`m2i-sim rollout` of the roundabout with the paper's m2i reactor: (its JSON, its recording's content)."""
    out, rrd = tmp_path / f"{name}.json", tmp_path / f"{name}.rrd"
    assert main(["rollout", str(ROUNDABOUT), "--policy", "m2i", "--reactor", "paper", "--json", str(out),
                 "--rrd", str(rrd), *options]) == 0
    return json.loads(out.read_text()), recording_content(rrd)


def _reactor_positions(content: dict[str, list[dict]], variant: str = "m2i") -> dict[int, np.ndarray]:
    """step -> the reactor's position, the last point of the path it has driven up to that step."""
    return {int(row["step"]): np.asarray(row["LineStrips2D:strips"][0][-1])
            for row in content[f"/world/{variant}/reactor/driven"]}


def _reactor_plans(content: dict[str, list[dict]]) -> list[tuple[int, np.ndarray]]:
    """(replan step, the plan's points from that step on, one per 0.1 s step) of every reactor replan."""
    return [(int(row["step"]), np.asarray(row["LineStrips2D:strips"][0]))
            for row in content["/world/m2i/reactor/plan"]]


def _distances_to_plan(content: dict[str, list[dict]]) -> np.ndarray:
    """At every step after "now": how far the reactor is from where its current plan puts it."""
    positions, plans = _reactor_positions(content), _reactor_plans(content)
    ends = [step for step, _ in plans[1:]] + [max(positions) + 1]
    out = [np.hypot(*(positions[s] - points[s - start]))
           for (start, points), end in zip(plans, ends) for s in range(start, end) if s - start < len(points)]
    return np.array(out)


@pytest.fixture(scope="module")
def default_rollout(tmp_path_factory):
    return _rollout(tmp_path_factory.mktemp("rollout"), "default")


def test_rollout_rrd_is_a_readable_recording_of_both_reactors(default_rollout):
    data, content = default_rollout
    scene = load_spec(ROUNDABOUT)
    names = [scene.names[a] for a in range(scene.num_agents)]
    expected = {"/world/map/lanes", "/world/m2i/reactor/plan", "/world/m2i/reactor/modes", "/world/m2i/relation",
                "/world/m2i/influencer/plan", "/metrics/m2i/gap_m", "/metrics/m2i/reactor_speed_mps",
                "/events/m2i", "/world/oracle/reactor/driven", "/metrics/oracle/gap_m"}
    expected |= {f"/world/{variant}/agents/{name}" for variant in ("m2i", "oracle") for name in names}
    assert expected <= set(content), sorted(expected - set(content))
    steps = scene.current_index + 1 + scene.horizon_steps
    for name in names:  # a footprint at every step of the scene, history included
        assert [int(r["step"]) for r in content[f"/world/m2i/agents/{name}"]] == list(range(steps))
    # The two variants are the two rollouts the JSON scores: the m2i reactor drives elsewhere than the oracle.
    m2i, oracle = _reactor_positions(content), _reactor_positions(content, "oracle")
    gap = max(np.hypot(*(m2i[s] - oracle[s])) for s in m2i)
    assert data["metrics"]["fidelity_ade_m"] > 0.1 and gap > 0.1
    # The fallback plans the JSON counts are among the recording's events.
    events = " ".join(str(r) for r in content["/events/m2i"])
    assert data["metrics"]["reactor_fallback_share"] > 0 and "fallback" in events


def test_replan_hz_sets_how_often_the_reactor_replans(tmp_path, default_rollout):
    _, two_hz = default_rollout
    _, five_hz = _rollout(tmp_path, "five", "--replan-hz", "5")
    scene = load_spec(ROUNDABOUT)
    for content, every in ((two_hz, 5), (five_hz, 2)):  # steps between replans at 10 Hz
        steps = [step for step, _ in _reactor_plans(content)]
        assert steps == list(range(scene.current_index, scene.current_index + scene.horizon_steps, every))
    assert main(["rollout", str(ROUNDABOUT), "--replan-hz", "20"]) == 2


def test_perfect_tracking_puts_the_reactor_exactly_on_its_plan(tmp_path, default_rollout):
    _, tracked = default_rollout
    _, perfect = _rollout(tmp_path, "perfect", "--perfect-tracking")
    controller, exact = _distances_to_plan(tracked), _distances_to_plan(perfect)
    assert len(exact) == load_spec(ROUNDABOUT).horizon_steps + 1
    assert exact.max() < 1e-3  # the recording stores float32 positions
    assert controller.max() > 0.05  # the tracking controller lags its plan


def test_mode_most_likely_ignores_the_plans_the_default_keeps_clear_of(tmp_path, default_rollout):
    default, default_content = default_rollout
    likely, likely_content = _rollout(tmp_path, "likely", "--mode", "most_likely")
    assert default["metrics"]["reactor_fallback_share"] > 0 and likely["metrics"]["reactor_fallback_share"] == 0
    a, b = _reactor_positions(default_content), _reactor_positions(likely_content)
    assert max(np.hypot(*(a[s] - b[s])) for s in a) > 1.0  # a different drive, not only different labels
    # Driving its most likely mode regardless, the reactor comes closer to the circulating car.
    assert likely["metrics"]["min_gap_m"] < default["metrics"]["min_gap_m"]


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as handle:
        return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in csv.DictReader(handle)]


def test_sweep_oracle_and_resume(tmp_path, capsys):
    spec = SCENARIOS / "unprotected_left.toml"
    base = ["sweep", str(spec), "--grid", "delay=0,0.5,1", "--policy", "cv", "--workers", "1", "--no-rrd", "--quiet"]
    plain, scored = tmp_path / "plain", tmp_path / "oracle"
    assert main(base + ["--out", str(plain)]) == 0
    assert main(base + ["--out", str(scored), "--oracle"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("against the oracle: order agreement") == 1  # only the --oracle run
    without, with_oracle = _rows(plain), _rows(scored)
    assert not any(key.startswith(("oracle_", "fidelity_")) for key in without[0])
    assert all(row["fidelity_ade_m"] and row["oracle_passed_first"] for row in with_oracle)
    assert [r["min_gap_m"] for r in without] == [r["min_gap_m"] for r in with_oracle]  # the same cv rollouts

    (scored / "variants" / "v0001.json").unlink()  # as if killed before its row was written
    assert main(base + ["--out", str(scored), "--oracle"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(base + ["--out", str(scored), "--oracle", "--resume"]) == 0
    assert "computed 1, reused 2" in capsys.readouterr().out
    assert _rows(scored) == with_oracle


def test_train_all_tiny_writes_four_checkpoints_that_load(tmp_path, capsys):
    out = tmp_path / "all"
    assert main(["train-all", "--out", str(out), "--episodes", "8", "--epochs", "1", "--max-samples", "2",
                 "--workers", "1", "--quiet"]) == 0
    assert "train-all: total" in capsys.readouterr().out
    report = json.loads((out / "train_all.json").read_text())
    kinds = ("relation", "marginal", "conditional", "joint")
    for kind in kinds:
        _, meta = load_checkpoint(out / "checkpoints" / f"{kind}.pt", expected_kind=kind)
        assert meta["extra"]["epoch"] == 1 and meta["extra"]["num_train_samples"] == 2
        assert report["samples"][kind]["train"] == 2
    # The directory is what `--checkpoints` takes: the M2I predictor loads it and predicts a scene.
    predictor = M2IPredictor.from_checkpoints(out / "checkpoints")
    scene = next(iter(m2i_sim.load_dataset(out / "data")))
    joint = predictor.predict_pair(scene)
    assert joint.trajectories.shape[1:] == (2, 80, 2) and np.isfinite(joint.trajectories).all()
