"""`m2i-sim demo`: the main job writes its table, report, plots and recording (a smaller grid here)."""

from __future__ import annotations

import pytest

from m2i_sim.cli import main
from m2i_sim.studies import demo


@pytest.mark.slow
def test_demo_runs_on_embedded_defaults(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo, "DEMO_GRID", ("delay=0,2",))  # the real default has 30 variants
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "M2I: first" in printed and "oracle: first" in printed
    assert f"m2i-sim view {out / 'sweep.rrd'}" in printed
    for name in ("report.md", "results.csv", "results.parquet", "summary.json", "sweep.rrd"):
        assert (out / name).is_file(), name
    assert list((out / "plots").glob("*.png"))
    # Running it again reuses the finished variants.
    assert main(["demo", "--out", str(out), "--workers", "1", "--quiet"]) == 0
