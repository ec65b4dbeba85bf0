"""The main job: a counterfactual sweep on embedded defaults.

The bundled unprotected-left-turn scene, the shipped checkpoints, and a default sweep of the
oncoming car's plan (delays from 1.5 s early to 3 s late, at 0.7x, 1x and 1.3x its speed), with
the M2I reactor and, alongside, the oracle reactor (the true counterfactual response). It writes
what `m2i-sim sweep` writes (report, tables, plots, one rerun recording).
"""

from __future__ import annotations

from pathlib import Path

from m2i_sim.errors import SpecError
from m2i_sim.studies.suite import default_scenarios_dir
from m2i_sim.studies.sweep import SweepConfig, SweepResult, run_sweep

DEMO_SPEC = "unprotected_left.toml"
DEMO_GRID = ("delay=-1.5:3:0.5", "speed=0.7,1.0,1.3")


def demo_spec() -> Path:
    """The bundled scene's spec file."""
    path = default_scenarios_dir() / DEMO_SPEC
    if not path.is_file():
        raise SpecError(f"demo: the bundled scene {DEMO_SPEC} was not found in {path.parent} "
                        "(run from the repository root, or install the package from a checkout)")
    return path


def demo_config(workers: int = 2) -> SweepConfig:
    """The demo's sweep settings (checked now: a bad `workers` is a SpecError before anything runs)."""
    return SweepConfig(oracle=True, workers=workers)


def run_demo(out_dir: str | Path, config: SweepConfig | None = None, *, progress: bool = True) -> SweepResult:
    """Run the default sweep into `out_dir` (resuming a finished or interrupted demo there)."""
    config = demo_config() if config is None else config
    return run_sweep(demo_spec(), list(DEMO_GRID), config, Path(out_dir), resume=True, progress=progress)
