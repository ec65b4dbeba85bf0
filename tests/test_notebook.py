"""The walkthrough notebook runs top to bottom with the public API (executed with nbclient)."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_counterfactual_walkthrough_runs():
    notebook = nbformat.read(ROOT / "notebooks" / "counterfactual_walkthrough.ipynb", as_version=4)
    NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    outputs = [out for cell in notebook.cells if cell.cell_type == "code" for out in cell.get("outputs", [])]
    assert not [out for out in outputs if out.get("output_type") == "error"]
    text = "".join(out.get("text", "") for out in outputs)
    assert "ADE vs oracle m" in text and "walkthrough.rrd" in text
    assert any("image/png" in out.get("data", {}) for out in outputs)  # the plot
