"""Plain-text tables of rollout scores and suite summaries."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

ROLLOUT_COLUMNS = (("policy", "policy"), ("reactor_collided", "collided"), ("passed_first", "first"),
                   ("pet_s", "PET s"), ("min_gap_m", "min gap m"), ("min_ttc_s", "min TTC s"),
                   ("reactor_offroad", "off-road"), ("reactor_feasible", "feasible"),
                   ("fidelity_ade_m", "ADE vs oracle m"), ("fidelity_fde_m", "FDE vs oracle m"),
                   ("order_agrees", "order = oracle"), ("tracking_error_m", "tracking m"))
SUITE_COLUMNS = (("num_rollouts", "rollouts"), ("collision_rate", "collision rate"),
                 ("order_agreement", "order agreement"), ("fidelity_ade", "fidelity ADE m"),
                 ("fidelity_fde", "fidelity FDE m"), ("pet_abs_difference_s", "|dPET| s"),
                 ("min_gap_m", "min gap m"), ("offroad_rate", "off-road"), ("feasible_rate", "feasible"),
                 ("fallback_share", "fallback"))


def cell_text(value: Any) -> str:
    """How a table shows a value: '-' for missing, yes / no, 3 decimals (1 from 100 on)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) < 100 else f"{value:.1f}"
    return str(value)


def table(rows: Sequence[Mapping[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    """Aligned columns (key, header) over dict rows; missing values print as '-'."""
    cells = [[header for _, header in columns]] + [[cell_text(row.get(key)) for key, _ in columns] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    lines = ["  ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def suite_table(policies: Mapping[str, Mapping[str, Any]]) -> str:
    rows = [{"policy": name, **values} for name, values in policies.items()]
    return table(rows, (("policy", "policy"),) + SUITE_COLUMNS)
