"""Counterfactual sweeps: grid parsing, outputs, resume, failing variants, workers, batching, plots."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import m2i_sim.sim.rollout as rollout_module
import m2i_sim.studies.sweep.chunks as chunks_module
from m2i_sim.cli import main
from m2i_sim.errors import SpecError
from m2i_sim.policies.perturbations import Compose, SpeedScale, StopAndWait, TimeShift
from m2i_sim.sim.rollout_io import load_rollouts
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.spec import load_spec
from m2i_sim.studies.sweep import (
    TIMING_KEYS,
    GridAxis,
    SweepConfig,
    grid_variants,
    parse_grid,
    parse_grids,
    run_sweep,
    variant_perturbation,
)
from m2i_sim.viz.plots import Series, line_plot, nice_ticks

SPEC = Path(__file__).parents[1] / "scenarios" / "unprotected_left.toml"
# delay 1 s with speed 1.2 asks for 10.7 m/s^2: infeasible (above the 10.4 m/s^2 limit).
GRID = ("delay=0,1", "speed=0.8,1.2")


def _without_timings(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in rows]


# ----------------------------------------------------------------------------------------------
# Grids


@pytest.mark.parametrize("expression, name, values", [
    ("delay=-2:2:0.5", "delay", (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0)),
    ("speed=0.6:1.4:0.2", "speed", (0.6, 0.8, 1.0, 1.2, 1.4)),
    ("speed = 0.6 : 1.0 : 0.3", "speed", (0.6, 0.9)),  # the stop is included only when the steps reach it
    ("offset=-0.5,0,0.5", "offset", (-0.5, 0.0, 0.5)),
    ("stop_at=25", "stop_at", (25.0,)),
    ("route=arm2-left, arm2-straight", "route", ("arm2-left", "arm2-straight")),
])
def test_parse_grid_accepts_ranges_lists_and_routes(expression, name, values):
    axis = parse_grid(expression)
    assert axis == GridAxis(name, values)


@pytest.mark.parametrize("expression, message", [
    ("dely=1", "unknown axis 'dely'"),
    ("delay", "expected NAME=VALUES"),
    ("=1", "expected NAME=VALUES"),
    ("delay=", "grid delay: no values"),
    ("delay=0:2", "start:stop:step"),
    ("delay=0:2:x", "'x' is not a number"),
    ("delay=0:2:0", "step must be positive"),
    ("delay=2:0:1", "ends .* before it starts"),
    ("delay=1,1", "given twice"),
    ("delay=nan", "finite"),
    ("speed=0,1", "out of range"),
    ("gap=-1", "out of range"),
    ("route=arm2-left,", "empty route name"),
    ("delay=0:1000000:1", "more than the"),
])
def test_parse_grid_rejects_bad_expressions_naming_them(expression, message):
    with pytest.raises(SpecError, match=message):
        parse_grid(expression)


def test_parse_grids_checks_the_axes_together():
    with pytest.raises(SpecError, match="no axes"):
        parse_grids([])
    with pytest.raises(SpecError, match="delay: the axis is given twice"):
        parse_grids(["delay=0", "delay=1"])
    with pytest.raises(SpecError, match="stop_wait: needs a stop_at axis"):
        parse_grids(["stop_wait=1,2"])
    assert [a.name for a in parse_grids(["stop_at=20", "stop_wait=1,2"])] == ["stop_at", "stop_wait"]


def test_variants_are_the_cartesian_product_first_axis_slowest():
    variants = grid_variants(parse_grids(["delay=0,1", "speed=0.8,1.2,1.4"]))
    assert [v.id for v in variants] == [f"v{i:04d}" for i in range(6)]
    assert [dict(v.values) for v in variants[:4]] == [{"delay": 0.0, "speed": 0.8}, {"delay": 0.0, "speed": 1.2},
                                                     {"delay": 0.0, "speed": 1.4}, {"delay": 1.0, "speed": 0.8}]


def test_variant_perturbations_compose_in_a_fixed_order():
    assert variant_perturbation({"delay": 1.0}) == TimeShift(delay_s=1.0)
    assert variant_perturbation({"speed": 0.8, "delay": 1.0}) == Compose((TimeShift(delay_s=1.0),
                                                                          SpeedScale(factor=0.8)))
    assert variant_perturbation({"stop_at": 20.0, "stop_wait": 1.5}) == StopAndWait(at_m=20.0, wait_s=1.5)


def test_axes_that_cannot_apply_to_the_scene_fail_before_any_work(tmp_path):
    with pytest.raises(SpecError, match="grid route: .*unknown route 'nowhere'"):
        run_sweep(SPEC, ["route=nowhere"], SweepConfig(policy=PolicyKind.CV), tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------
# One sweep's outputs (cv reactor and the oracle: no model, fast)


@pytest.fixture(scope="module")
def cv_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "cv"
    result = run_sweep(SPEC, GRID, SweepConfig(policy=PolicyKind.CV, oracle=True), out)
    return out, result


def test_sweep_writes_consistent_outputs(cv_sweep):
    out, result = cv_sweep
    assert len(result.rows) == 4 and result.computed == ("v0000", "v0001", "v0002", "v0003") and not result.reused
    for name in ("sweep.json", "results.csv", "results.parquet", "summary.json", "report.md", "sweep.rrd"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name

    with open(out / "results.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert [r["variant"] for r in table] == ["v0000", "v0001", "v0002", "v0003"]
    assert [(float(r["delay"]), float(r["speed"])) for r in table] == [(0, 0.8), (0, 1.2), (1, 0.8), (1, 1.2)]
    for key in ("passed_first", "pet_s", "min_gap_m", "min_ttc_s", "reactor_collided", "reactor_entry_s",
                "fidelity_ade_m", "order_agrees", "oracle_pet_s", "oracle_reactor_entry_s"):
        assert key in table[0], key

    import pyarrow.parquet as pq

    parquet = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["variant"] for r in parquet] == [r["variant"] for r in table]
    assert parquet[0]["min_gap_m"] == pytest.approx(result.rows[0]["min_gap_m"])

    summary = json.loads((out / "summary.json").read_text())
    for key in ("scene", "policy", "oracle", "axes", "num_variants", "status_counts", "outcome_counts", "reactor",
                "oracle_reactor", "fidelity", "run", "files"):
        assert key in summary, key
    assert summary["num_variants"] == 4 and summary["axes"] == {"delay": [0.0, 1.0], "speed": [0.8, 1.2]}
    assert summary["status_counts"] == {"ok": 3, "infeasible": 1, "error": 0}

    report = (out / "report.md").read_text()
    table_rows = [line for line in report.splitlines() if line.startswith("| v0")]
    assert [line.split("|")[1].strip() for line in table_rows] == ["v0000", "v0001", "v0002", "v0003"]
    assert "ADE vs oracle m" in report

    plots = sorted((out / "plots").glob("*.png"))
    assert {p.name for p in plots} == {f"{m}_vs_{a}.png" for m in ("pet_s", "reactor_entry_s", "min_gap_m")
                                       for a in ("delay", "speed")}
    for p in plots:
        image = cv2.imread(str(p))
        assert image is not None and image.shape[0] >= 240 and image.shape[1] >= 320
        assert image.std() > 10  # lines, text and markers on white, not a blank image
        assert f"plots/{p.name}" in report


def test_infeasible_variants_are_recorded_with_their_error(cv_sweep):
    _, result = cv_sweep
    row = result.rows[3]
    assert (row["delay"], row["speed"], row["status"], row["outcome"]) == (1.0, 1.2, "infeasible", "infeasible")
    assert "m/s^2" in row["error"] and row.get("pet_s") is None
    assert all(r["status"] == "ok" and r["error"] is None for r in result.rows[:3])


def test_the_recording_holds_every_variant_and_its_oracle(cv_sweep):
    out, _ = cv_sweep
    rollouts = load_rollouts(out / "variants" / "v0001.rollouts.npz")
    assert set(rollouts) == {"v0001", "v0001-oracle"}
    assert rollouts["v0001"].policies[1] != rollouts["v0001-oracle"].policies[1]
    assert not (out / "variants" / "v0003.rollouts.npz").exists()  # infeasible: nothing was rolled out


# ----------------------------------------------------------------------------------------------
# Reliability: resume, and directories that hold another sweep


def test_resume_after_a_kill_recomputes_only_the_missing_variants(cv_sweep, tmp_path):
    source, first = cv_sweep
    out = tmp_path / "cv"
    shutil.copytree(source, out)
    variants = out / "variants"
    # A run killed after two variants, before the end: two rows missing, a half-written file, no summary.
    for name in ("v0001.json", "v0002.json"):
        (variants / name).unlink()
    (variants / ".v0001.json.tmp-99999").write_text("{")
    for name in ("summary.json", "results.csv", "report.md"):
        (out / name).unlink()
    kept = {p.name: p.stat().st_mtime_ns for p in variants.glob("v*.json")}

    result = run_sweep(SPEC, GRID, SweepConfig(policy=PolicyKind.CV, oracle=True), out, resume=True)

    assert result.computed == ("v0001", "v0002") and result.reused == ("v0000", "v0003")
    assert {p.name: p.stat().st_mtime_ns for p in variants.glob("v*.json") if p.name in kept} == kept
    assert not list(variants.glob(".*.tmp-*"))
    assert _without_timings(result.rows) == _without_timings(first.rows)
    assert json.loads((out / "summary.json").read_text())["run"]["computed"] == 2
    assert (out / "results.csv").is_file() and (out / "report.md").is_file()

    again = run_sweep(SPEC, GRID, SweepConfig(policy=PolicyKind.CV, oracle=True), out, resume=True)
    assert again.computed == () and len(again.reused) == 4


def test_directories_holding_another_sweep_are_refused(cv_sweep, tmp_path):
    out, _ = cv_sweep
    config = SweepConfig(policy=PolicyKind.CV, oracle=True)
    with pytest.raises(SpecError, match="already holds this sweep .*--resume"):
        run_sweep(SPEC, GRID, config, out)
    with pytest.raises(SpecError, match="already holds a different sweep .*differs in: axes"):
        run_sweep(SPEC, ["delay=0,2", "speed=0.8,1.2"], config, out)
    with pytest.raises(SpecError, match="--resume: .* holds another sweep .*differs in: policy"):
        run_sweep(SPEC, GRID, SweepConfig(policy=PolicyKind.IDM, oracle=True), out, resume=True)
    other_spec = SPEC.parent / "four_way_crossing.toml"
    with pytest.raises(SpecError, match="differs in: spec"):
        run_sweep(other_spec, GRID, config, out, resume=True)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SpecError, match="not a sweep directory"):
        run_sweep(SPEC, GRID, config, foreign)


# ----------------------------------------------------------------------------------------------
# Failing variants


def test_a_variant_that_raises_is_recorded_and_the_sweep_goes_on(tmp_path, monkeypatch):
    scene = load_spec(SPEC)
    bad_plan = TimeShift(delay_s=1.0).apply(scene.influencer_plan)
    real_rollout = chunks_module.rollout

    def failing_rollout(variant_scene, policies, config=None):
        plan = variant_scene.influencer_plan
        if plan.x_m.shape == bad_plan.x_m.shape and np.allclose(plan.x_m, bad_plan.x_m):
            raise RuntimeError("simulated failure")
        return real_rollout(variant_scene, policies, config)

    monkeypatch.setattr(chunks_module, "rollout", failing_rollout)
    result = run_sweep(SPEC, ["delay=0,1,2"], SweepConfig(policy=PolicyKind.CV, recording=False), tmp_path / "out")
    assert [r["status"] for r in result.rows] == ["ok", "error", "ok"]
    assert result.rows[1]["error"].startswith("RuntimeError: simulated failure")
    assert result.summary["status_counts"] == {"ok": 2, "infeasible": 0, "error": 1}
    assert "simulated failure" in (tmp_path / "out" / "report.md").read_text()


def test_a_failing_batch_is_rerun_variant_by_variant(tmp_path, monkeypatch):
    def broken_batch(items):
        raise RuntimeError("batch broke")

    # Make the cv reactor take the batched path, whose batch then fails: each variant runs alone.
    monkeypatch.setattr(chunks_module, "LEARNED", (PolicyKind.CV,))
    monkeypatch.setattr(chunks_module, "rollout_batched", broken_batch)
    result = run_sweep(SPEC, ["delay=0,1"], SweepConfig(policy=PolicyKind.CV, recording=False), tmp_path / "out")
    assert [r["status"] for r in result.rows] == ["ok", "ok"]


# ----------------------------------------------------------------------------------------------
# Parallel workers and batched replanning


def test_one_or_two_workers_give_identical_rows(tmp_path):
    grid = ["delay=-1,0,1,2"]
    rows = {}
    for workers in (1, 2):
        config = SweepConfig(policy=PolicyKind.ORACLE, workers=workers, batch_size=2, recording=False)
        rows[workers] = run_sweep(SPEC, grid, config, tmp_path / f"w{workers}").rows
    assert _without_timings(rows[1]) == _without_timings(rows[2])
    assert len({r["reactor_entry_s"] for r in rows[1]}) > 1  # the variants really differ


def test_batched_m2i_replanning_matches_per_variant_rollouts(tmp_path, monkeypatch):
    batch_sizes = []
    real_act_batched = rollout_module.act_batched

    def counting(requests):
        batch_sizes.append(len(requests))
        return real_act_batched(requests)

    monkeypatch.setattr(rollout_module, "act_batched", counting)
    grid = ["delay=0,1.5", "speed=1.2"]
    batched = run_sweep(SPEC, grid, SweepConfig(recording=False), tmp_path / "batched")
    assert max(batch_sizes) == 2  # both variants' reactor queries in one forward per round
    batch_sizes.clear()
    alone = run_sweep(SPEC, grid, SweepConfig(batched=False, recording=False), tmp_path / "alone")
    assert max(batch_sizes) == 1
    for variant in ("v0000", "v0001"):
        loaded = []
        for out in ("batched", "alone"):
            loaded.append(load_rollouts(tmp_path / out / "variants" / f"{variant}.rollouts.npz")[variant])
        assert np.abs(loaded[0].tracks.xy_m - loaded[1].tracks.xy_m).max() < 1e-4
    for a, b in zip(batched.rows, alone.rows):
        assert a["status"] == b["status"] == "ok"
        assert a["passed_first"] == b["passed_first"]
        assert a["min_gap_m"] == pytest.approx(b["min_gap_m"], abs=1e-4)


# ----------------------------------------------------------------------------------------------
# The command line and the Ray backend


def test_cli_sweep(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["sweep", str(SPEC), "--grid", "delay=0,1", "--policy", "cv", "--out", str(out), "--workers", "1",
                 "--no-rrd", "--quiet"])
    assert code == 0
    assert "2 variants (2 ok, 0 infeasible, 0 error)" in capsys.readouterr().out
    assert (out / "report.md").is_file() and not (out / "sweep.rrd").exists()
    code = main(["sweep", str(SPEC), "--grid", "delay=0:1", "--out", str(tmp_path / "bad"), "--quiet"])
    assert code == 2
    assert "grid delay: expected start:stop:step" in capsys.readouterr().err


# The Ray backend (with the m2i reactor, through the CLI): tests/test_ray_backend.py


# ----------------------------------------------------------------------------------------------
# Plots


def test_nice_ticks_are_round_and_cover_the_range():
    assert nice_ticks(-2, 2).tolist() == [-2, -1, 0, 1, 2]
    assert nice_ticks(0.6, 1.4).tolist() == pytest.approx([0.6, 0.8, 1.0, 1.2, 1.4])
    ticks = nice_ticks(0.13, 17.3)
    assert ticks[0] <= 0.13 and ticks[-1] >= 17.3 and len(ticks) <= 7


def test_line_plot_draws_series_with_gaps_and_checks_its_input():
    x = np.arange(5.0)
    image = line_plot([Series("m2i", x, np.array([1.0, 2.0, np.nan, 2.5, np.inf])),
                       Series("oracle", x, x, dashed=True)],
                      title="PET against delay", x_label="delay (s)", y_label="PET (s)", size_px=(640, 400))
    assert image.shape == (400, 640, 3) and image.dtype == np.uint8
    assert (image < 250).any(axis=2).mean() > 0.02
    categorical = line_plot([Series("m2i", np.arange(2.0), np.array([1.0, 2.0]))], title="t", x_label="route",
                            y_label="PET (s)", x_ticks=[(0.0, "arm2-left"), (1.0, "arm2-straight")])
    assert categorical.std() > 10
    with pytest.raises(SpecError, match="one length"):
        Series("bad", np.arange(3.0), np.arange(2.0))
    with pytest.raises(SpecError, match="at least 320"):
        line_plot([], title="t", x_label="x", y_label="y", size_px=(100, 100))
