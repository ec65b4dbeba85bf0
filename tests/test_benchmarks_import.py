"""Every benchmark script still imports: they are run by hand, so a moved or renamed module would
otherwise break them unnoticed. Importing runs only their imports and constants (each guards its
work with `if __name__ == "__main__"`)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(p for p in BENCHMARKS.glob("bench_*.py"))


def test_there_are_benchmarks():
    assert len(SCRIPTS) >= 8


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.stem)
def test_benchmark_imports(path, monkeypatch):
    assert 'if __name__ == "__main__":' in path.read_text(encoding="utf-8"), f"{path.name}: no main guard"
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # their shared helper, benchmarks/timing.py
    spec = importlib.util.spec_from_file_location(f"benchmark_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)
    assert callable(getattr(module, "main", None)), f"{path.name}: no main()"
