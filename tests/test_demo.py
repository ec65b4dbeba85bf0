"""`m2i-sim demo`: the main job writes its table, report, plots and recording (a smaller grid here)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from m2i_sim.cli import main
from m2i_sim.studies import demo


def variant_files(out: Path) -> dict[str, tuple[int, bytes]]:
    """Each file of the finished variants: name -> (modification time in ns, contents)."""
    return {path.name: (path.stat().st_mtime_ns, path.read_bytes()) for path in (out / "variants").iterdir()}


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
    # Running it again reuses the finished variants: nothing is recomputed or rewritten, the results are the same.
    finished = variant_files(out)
    assert len([name for name in finished if name.endswith(".json")]) == 2
    results = (out / "results.csv").read_text()
    assert main(["demo", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    run = json.loads((out / "summary.json").read_text())["run"]
    assert (run["computed"], run["reused"]) == (0, 2)
    assert variant_files(out) == finished
    assert (out / "results.csv").read_text() == results
    agreement = [line for line in printed.splitlines() if "who passes first agrees" in line]
    assert len(agreement) == 1 and agreement[0] in capsys.readouterr().out
