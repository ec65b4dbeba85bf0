"""`m2i-sim sweep --backend ray` with the m2i reactor: a local Ray instance gives the local backend's rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from m2i_sim.cli import main
from m2i_sim.sim.rollout_io import load_rollouts
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.studies.sweep import TIMING_KEYS, SweepConfig, run_sweep

SPEC = Path(__file__).resolve().parents[1] / "scenarios" / "unprotected_left.toml"
GRID = ("delay=0,1.5", "speed=1.2")


def _without_timings(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in rows]


@pytest.mark.slow
def test_cli_ray_backend_with_the_m2i_reactor_gives_the_local_rows(tmp_path, capsys):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'm2i-sim[ray]')")
    local = run_sweep(SPEC, GRID, SweepConfig(policy=PolicyKind.M2I, oracle=True, batch_size=1, recording=False),
                      tmp_path / "local")
    out = tmp_path / "ray"
    # One Ray task per variant (batch size 1), on a local Ray instance the sweep starts and stops.
    assert main(["sweep", str(SPEC), *[arg for axis in GRID for arg in ("--grid", axis)], "--policy", "m2i",
                 "--oracle", "--backend", "ray", "--workers", "1", "--batch-size", "1", "--out", str(out),
                 "--no-rrd", "--quiet"]) == 0
    assert "2 variants (2 ok, 0 infeasible, 0 error); computed 2, reused 0" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["backend"] == "ray" and summary["policy"] == "m2i"
    rows = [json.loads((out / "variants" / f"v000{i}.json").read_text())["row"] for i in range(2)]
    assert _without_timings(rows) == _without_timings(local.rows)
    assert all(row["policy"] == "m2i" and row["status"] == "ok" for row in rows)
    assert rows[0]["reactor_entry_s"] != rows[1]["reactor_entry_s"]  # the two variants really differ
    for variant in ("v0000", "v0001"):  # the rollouts themselves, not only their scores
        ray_rollouts = load_rollouts(out / "variants" / f"{variant}.rollouts.npz")
        local_rollouts = load_rollouts(tmp_path / "local" / "variants" / f"{variant}.rollouts.npz")
        assert set(ray_rollouts) == {variant, f"{variant}-oracle"}
        assert (ray_rollouts[variant].tracks.xy_m == local_rollouts[variant].tracks.xy_m).all()
