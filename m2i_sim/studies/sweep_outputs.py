"""A sweep's outputs: the results table, the summary, report.md, the plots and sweep.rrd.

`sweep.run_sweep` runs the variants and writes each finished one into the directory
(`SweepLayout`: `variants/vNNNN.json`, its row, and `variants/vNNNN.rollouts.npz`, its rollouts in
the `sim.rollout_io` format); then `write_outputs` rebuilds, from all rows:

    results.csv, results.parquet   one row per variant (`table_columns`: identity, axes, status, metrics)
    summary.json                   counts by status and outcome, mean scores, fidelity (`summarise`;
                                   written by `run_sweep`, which adds how the run went)
    plots/<metric>_vs_<axis>.png   the reactor's (and the oracle's) response against each axis
    report.md                      what was swept, the counts, one table row per variant, the plots
    sweep.rrd                      every ok variant's rollouts, read back from their files

Nothing here runs a simulation or imports the running half: an axis is anything with a name,
values, a label and whether it is categorical (`SweptAxis`; `sweep.GridAxis` is one).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from m2i_sim.atomic_write import write_atomically
from m2i_sim.errors import FormatError
from m2i_sim.sim.rollout_io import load_rollouts
from m2i_sim.sim.scene import SimScene
from m2i_sim.sim.types import Rollout
from m2i_sim.studies.report import cell_text

STATUSES = ("ok", "infeasible", "error")

AxisValue = float | str


class SweptAxis(Protocol):
    """What the outputs need of a grid axis: its name, its values (floats; names for a
    categorical axis), its label in plots and reports (with its unit)."""

    @property
    def name(self) -> str: ...

    @property
    def values(self) -> tuple[AxisValue, ...]: ...

    @property
    def label(self) -> str: ...

    @property
    def categorical(self) -> bool: ...


# ----------------------------------------------------------------------------------------------
# The directory


@dataclasses.dataclass(frozen=True)
class SweepLayout:
    """Where a sweep's files live under `root`."""

    root: Path

    @property
    def definition(self) -> Path:
        return self.root / "sweep.json"

    @property
    def variants(self) -> Path:
        return self.root / "variants"

    @property
    def plots(self) -> Path:
        return self.root / "plots"

    def row(self, variant_id: str) -> Path:
        return self.variants / f"{variant_id}.json"

    def rollouts(self, variant_id: str) -> Path:
        return self.variants / f"{variant_id}.rollouts.npz"

    def file(self, name: str) -> Path:
        return self.root / name


# ----------------------------------------------------------------------------------------------
# Tables, summary, report, plots, recording


def table_columns(rows: Sequence[Mapping[str, Any]], axes: Sequence[SweptAxis]) -> list[str]:
    """Every column of the rows: identity, axes, status, then metrics in first-seen order."""
    lead = ["variant", "index", *[a.name for a in axes], "perturbation", "status", "outcome", "error", "policy"]
    seen = dict.fromkeys(lead)
    for row in rows:
        for key in row:
            seen.setdefault(key)
    return list(seen)


def csv_text(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if row.get(c) is None else row.get(c) for c in columns])
    return buffer.getvalue()


def parquet_bytes(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> bytes:
    """The rows as a Parquet file (pyarrow, which rerun-sdk depends on)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({c: pa.array([row.get(c) for row in rows]) for c in columns})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def _mean(rows: Sequence[Mapping[str, Any]], key: str) -> float | None:
    values = [float(r[key]) for r in rows if isinstance(r.get(key), int | float)]
    return float(np.mean(values)) if values else None


def _policy_summary(rows: Sequence[Mapping[str, Any]], prefix: str = "") -> dict[str, Any]:
    ok = [r for r in rows if r.get("status") == "ok"]
    return {
        "num_variants": len(ok),
        "collision_rate": _mean(ok, f"{prefix}reactor_collided"),
        "reactor_first_rate": (float(np.mean([r.get(f"{prefix}passed_first") == "reactor" for r in ok]))
                               if ok else None),
        "mean_pet_s": _mean(ok, f"{prefix}pet_s"),
        "mean_min_gap_m": _mean(ok, f"{prefix}min_gap_m"),
        "mean_min_ttc_s": _mean(ok, f"{prefix}min_ttc_s"),
        "mean_reactor_entry_s": _mean(ok, f"{prefix}reactor_entry_s"),
    }


def summarise(rows: Sequence[Mapping[str, Any]], definition: Mapping[str, Any]) -> dict[str, Any]:
    """Counts by status and outcome, the reactor's (and the oracle's) mean scores, the fidelity."""
    counts = {s: sum(r.get("status") == s for r in rows) for s in STATUSES}
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[str(r.get("outcome"))] = outcomes.get(str(r.get("outcome")), 0) + 1
    out: dict[str, Any] = {
        "scene": definition["spec"]["name"], "policy": definition["policy"], "oracle": definition["oracle"],
        "axes": {a["name"]: a["values"] for a in definition["axes"]},
        "num_variants": len(rows), "status_counts": counts, "outcome_counts": outcomes,
        "reactor": _policy_summary(rows),
    }
    if definition["oracle"]:
        ok = [r for r in rows if r.get("status") == "ok"]
        out["oracle_reactor"] = _policy_summary(rows, "oracle_")
        out["fidelity"] = {"order_agreement": _mean(ok, "order_agrees"), "mean_ade_m": _mean(ok, "fidelity_ade_m"),
                           "mean_fde_m": _mean(ok, "fidelity_fde_m"),
                           "mean_pet_abs_difference_s": _mean(ok, "pet_abs_difference_s")}
    return out


PLOT_METRICS = (("pet_s", "PET (s)"), ("reactor_entry_s", "reactor arrival at the conflict (s)"),
                ("min_gap_m", "minimum gap (m)"))
MAX_PLOT_SERIES = 5


def _value_text(value: AxisValue) -> str:
    return value if isinstance(value, str) else f"{value:g}"


def plot_sweep(rows: Sequence[Mapping[str, Any]], axes: Sequence[SweptAxis], policy: str, oracle: bool,
               directory: Path) -> list[Path]:
    """PNG plots of the reactor's response against each swept axis (with more than one value): one
    per (axis, metric of `PLOT_METRICS`), one line per combination of the other axes (their mean
    when there are more than `MAX_PLOT_SERIES`), the oracle reactor dashed beside it."""
    from m2i_sim.viz.plots import PALETTE_BGR, Series, line_plot, write_png

    ok = [r for r in rows if r.get("status") == "ok"]
    written = []
    for axis in axes:
        if len(axis.values) < 2:
            continue
        others = [a for a in axes if a is not axis and len(a.values) > 1]
        combos = list(itertools.product(*(a.values for a in others)))
        aggregate = len(combos) > MAX_PLOT_SERIES
        groups = [()] if aggregate else combos
        position = {v: float(k) for k, v in enumerate(axis.values)} if axis.categorical else None
        x_ticks = [(float(k), str(v)) for k, v in enumerate(axis.values)] if position else None
        note = f"mean over {', '.join(a.name for a in others)}" if aggregate else ""
        for metric, metric_label in PLOT_METRICS:
            series = []
            for g, combo in enumerate(groups):
                members = [r for r in ok if all(r.get(a.name) == v for a, v in zip(others, combo))]
                suffix = " ".join(f"{a.name}={_value_text(v)}" for a, v in zip(others, combo))
                colour = PALETTE_BGR[g % len(PALETTE_BGR)]
                for prefix, name, dashed in (("", policy, False), ("oracle_", "oracle", True)):
                    if dashed and not oracle:
                        continue
                    xs, ys = [], []
                    for value in axis.values:
                        at = [r for r in members if r.get(axis.name) == value]
                        mean = _mean(at, prefix + metric)
                        xs.append(position[value] if position else float(value))  # type: ignore[arg-type]
                        ys.append(np.nan if mean is None else mean)
                    series.append(Series(f"{name} {suffix}".strip(), np.array(xs), np.array(ys), colour, dashed))
            image = line_plot(series, title=f"{metric_label} against {axis.label}", x_label=axis.label,
                              y_label=metric_label, x_ticks=x_ticks, note=note)
            written.append(write_png(directory / f"{metric}_vs_{axis.name}.png", image))
    return written


REPORT_COLUMNS = (("status", "status"), ("outcome", "outcome"), ("passed_first", "first"), ("pet_s", "PET s"),
                  ("min_gap_m", "min gap m"), ("min_ttc_s", "min TTC s"), ("reactor_collided", "collision"),
                  ("reactor_entry_s", "arrival s"))
ORACLE_REPORT_COLUMNS = (("oracle_passed_first", "oracle first"), ("oracle_pet_s", "oracle PET s"),
                         ("oracle_reactor_entry_s", "oracle arrival s"), ("fidelity_ade_m", "ADE vs oracle m"),
                         ("order_agrees", "order = oracle"))


def _md_cell(value: Any) -> str:
    return cell_text(value).replace("|", "\\|").replace("\n", " ")


def _legend(oracle: bool) -> list[str]:
    """What the report's columns mean (times in seconds after now)."""
    lines = [
        "How to read the table (times in seconds after now; '-': not defined):",
        "- **first**: who entered the pair's *conflict area* first (where the two agents' swept paths overlap): "
        "`reactor` (it went first) or `influencer` (the reactor let it pass).",
        "- **PET s** (post-encroachment time): the time from the first agent leaving the conflict area to the "
        "second entering it. Small is a close call; **0 or negative** means both were inside it at the same "
        "time (a collision, or boxes passing within centimetres); '-' when the second never entered.",
        "- **min gap m**: the smallest distance between the pair's boxes; **min TTC s**: the smallest "
        "time to collision if both kept their velocity (0: touching).",
        "- **collision**: the reactor's box overlapped another agent's at some step; **arrival s**: when the "
        "reactor entered the conflict area.",
        "- **status** `infeasible`: the perturbed plan asks more than a vehicle can do (see the error); not run.",
    ]
    if oracle:
        lines.append("- **oracle ...**: the same for the oracle reactor, the true counterfactual response to the same "
                     "influencer plan; **ADE vs oracle m**: mean distance between the two reactors' trajectories; "
                     "**order = oracle**: whether the same agent passed first.")
    return lines


def _collision_notes(rows: Sequence[Mapping[str, Any]], axes: Sequence[SweptAxis], policy: str) -> list[str]:
    """One line per variant in which a reactor collided: who, when, and whether any reactor could
    have escaped the influencer's plan (`studies.escape`)."""
    notes = []
    for row in rows:
        who = [(name, prefix) for name, prefix in ((f"the {policy} reactor", ""), ("the oracle reactor", "oracle_"))
               if row.get(f"{prefix}reactor_collided")]
        if row.get("status") != "ok" or not who:
            continue
        values = ", ".join(f"{a.name} {_value_text(row[a.name])}" for a in axes if row.get(a.name) is not None)
        parts = []
        for name, prefix in who:
            first, pet = row.get(f"{prefix}passed_first"), row.get(f"{prefix}pet_s")
            order = {"reactor": "it went first", "influencer": "it let the influencer go first"}.get(str(first), "")
            parts.append(f"{name} collided" + (f" ({order}, PET {_md_cell(pet)} s)" if order else ""))
        if row.get("collision_unavoidable"):
            verdict = ("**unavoidable**: braking to a stop as hard as the controller allows, holding the speed and "
                       "speeding up all run into the influencer's plan, which does not react")
        elif row.get("escape"):
            verdict = (f"avoidable (a {row['escape']} along the route stays clear of the influencer's plan), so it "
                       "comes from the reactor's decision, not from the plan alone")
            if row.get("oracle_reactor_collided") and row.get("oracle_passed_first") == "reactor":
                verdict += ("; the oracle driver keeps a choice to go first once it is close to the conflict zone, "
                            "and the scripted influencer does not give way")
        else:
            verdict = "not checked (the reactor has no route to escape along)"
        notes.append(f"- {row['variant']} ({values}): {'; '.join(parts)}; {verdict}.")
    if not notes:
        return []
    return ["", "## Collisions", "", *notes]


def report_markdown(rows: Sequence[Mapping[str, Any]], axes: Sequence[SweptAxis], summary: Mapping[str, Any],
                    plots: Sequence[Path], root: Path) -> str:
    """report.md: what was swept, the counts, one table row per variant, the plots."""
    oracle = bool(summary["oracle"])
    columns = [("variant", "variant"), *[(a.name, a.name) for a in axes], *REPORT_COLUMNS,
               *(ORACLE_REPORT_COLUMNS if oracle else ()), ("error", "error")]
    counts = summary["status_counts"]
    lines = [f"# Sweep: {summary['scene']}, {summary['policy']} reactor", ""]
    lines += ["- axes: " + "; ".join(f"{a.name} = {', '.join(_value_text(v) for v in a.values)}" for a in axes),
              (f"- variants: {summary['num_variants']} ({counts['ok']} ok, {counts['infeasible']} infeasible, "
              f"{counts['error']} error)"),
              "- outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["outcome_counts"].items())),
              (f"- reactor collision rate: {_md_cell(summary['reactor']['collision_rate'])}, mean PET "
              f"{_md_cell(summary['reactor']['mean_pet_s'])} s")]
    if oracle:
        f = summary["fidelity"]
        lines.append(f"- against the oracle reactor: order agreement {_md_cell(f['order_agreement'])}, mean ADE "
                     f"{_md_cell(f['mean_ade_m'])} m, mean |dPET| {_md_cell(f['mean_pet_abs_difference_s'])} s")
    check = summary.get("oracle_check")
    if check is not None:
        verdict = ("reproduces the log's outcome" if check["reproduces_log"] else
                   "does NOT reproduce the log's outcome: treat its counterfactuals with care")
        lines.append(f"- the oracle on this real map, under the logged plan, {verdict} (logged order "
                     f"{_md_cell(check['order_agrees'])}, collided {_md_cell(check['collided'])}, ADE vs the log "
                     f"{_md_cell(check['ade_m'])} m)")
    lines += ["", *_legend(oracle), ""]
    lines += ["| " + " | ".join(h for _, h in columns) + " |", "|" + "---|" * len(columns)]
    axis_names = {a.name for a in axes}
    for row in rows:
        cells = [_value_text(row[k]) if k in axis_names and row.get(k) is not None else _md_cell(row.get(k))
                 for k, _ in columns]
        lines.append("| " + " | ".join(cells) + " |")
    lines += _collision_notes(rows, axes, str(summary["policy"]))
    if "sweep.rrd" in summary.get("files", ()):
        lines += ["", ("Every variant's rollouts (and the oracle's, labelled `vNNNN-oracle`) are in `sweep.rrd` "
                  "(open it with `m2i-sim view sweep.rrd`).")]
    if plots:
        lines += ["", "## Plots", ""]
        lines += [f"![{p.stem}]({p.relative_to(root).as_posix()})" for p in plots]
    return "\n".join(lines) + "\n"


def _read_rollouts(layout: SweepLayout, row: Mapping[str, Any]) -> dict[str, Rollout] | None:
    path = layout.rollouts(row["variant"])
    if not path.is_file():
        return None
    try:
        return load_rollouts(path)
    except (FormatError, OSError) as err:  # the recording leaves the variant out and says so
        print(f"m2i-sim: {path}: unreadable ({err}); sweep.rrd leaves {row['variant']} out", file=sys.stderr)
        return None


def write_sweep_recording(layout: SweepLayout, scene: SimScene, rows: Sequence[Mapping[str, Any]],
                          axes: Sequence[SweptAxis], policy: str) -> tuple[Path | None, list[str]]:
    """sweep.rrd with every ok variant's rollouts, and an overview coloured by the first swept axis
    (`viz.overview`); returns the path (None: nothing to record) and the variants whose rollouts
    could not be read."""
    from m2i_sim.viz.overview import sweep_overview
    from m2i_sim.viz.recording import write_recording

    runs: dict[str, Rollout] = {}
    missing = []
    for row in rows:
        if row.get("status") != "ok":
            continue
        rollouts = _read_rollouts(layout, row)
        if rollouts is None:
            missing.append(row["variant"])
            continue
        runs.update(rollouts)
    if not runs:
        return None, missing
    overview = sweep_overview(rows, axes, policy)
    return write_recording(layout.file("sweep.rrd"), scene.context.road, runs, overview=overview,
                           traffic_lights=scene.context.traffic_lights), missing


# ----------------------------------------------------------------------------------------------
# All of them


def write_outputs(layout: SweepLayout, scene: SimScene, axes: Sequence[SweptAxis], rows: Sequence[Mapping[str, Any]],
                  definition: Mapping[str, Any], recording: bool = True,
                  oracle_check: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """results.csv / .parquet, plots, sweep.rrd (with `recording`), report.md from all rows (in
    variant order) and the sweep's definition (`sweep.sweep_definition`); returns the summary (with
    `oracle_check`, on a real scene, `studies.oracle_check.oracle_log_check`)."""
    columns = table_columns(rows, axes)
    text = csv_text(rows, columns)
    write_atomically(layout.file("results.csv"), lambda handle: handle.write(text), mode="w")
    data = parquet_bytes(rows, columns)
    write_atomically(layout.file("results.parquet"), lambda handle: handle.write(data))
    summary = summarise(rows, definition)
    if oracle_check is not None:
        summary["oracle_check"] = dict(oracle_check)
    plots = plot_sweep(rows, axes, str(definition["policy"]), bool(definition["oracle"]), layout.plots)
    files = ["results.csv", "results.parquet", "summary.json", "report.md",
             *[p.relative_to(layout.root).as_posix() for p in plots]]
    if recording:
        recorded, missing = write_sweep_recording(layout, scene, rows, axes, str(definition["policy"]))
        if recorded is not None:
            files.append("sweep.rrd")
        summary["recording_missing"] = missing
    summary["files"] = files
    report = report_markdown(rows, axes, summary, plots, layout.root)
    write_atomically(layout.file("report.md"), lambda handle: handle.write(report), mode="w")
    return summary
