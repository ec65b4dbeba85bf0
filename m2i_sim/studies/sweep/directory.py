"""A sweep's run directory: opening it (new, resumed, or refused), its finished variants, writing one.

    sweep.json                   the sweep's definition (`config.sweep_definition`) and its hash
    variants/v0007.json          one finished variant's row, written atomically when it finishes
    variants/v0007.rollouts.npz  its rollouts, labelled v0007 (and v0007-oracle), written just
                                 before the row, in the `sim.rollout_io` format

The directory is a `RunDirectory` (`m2i_sim.run_directory`) whose record is sweep.json. A run killed
midway and rerun with `resume=True` keeps every finished variant and computes only the others;
rerunning into a directory that holds another sweep is a `SpecError`.
"""

from __future__ import annotations

import functools
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from m2i_sim.atomic_write import write_json_atomically
from m2i_sim.errors import FormatError, SpecError
from m2i_sim.run_directory import Refusal, Refused, RunDirectory, open_run_directory
from m2i_sim.sim.rollout_io import save_rollouts
from m2i_sim.studies.sweep.chunks import VariantOutcome
from m2i_sim.studies.sweep.config import SWEEP_FORMAT, SWEEP_VERSION, definition_hash
from m2i_sim.studies.sweep.grid import Variant
from m2i_sim.studies.sweep_outputs import SweepLayout

VARIANT_FILE_RE = re.compile(r"v(\d{4,})\.json")


def _read_json(path: Path) -> Any:
    """A JSON file of the directory; `FormatError` naming it when it cannot be read."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FormatError(f"{path}: not a readable JSON file ({err}); delete it to recompute it") from None


def _differences(stored: Mapping[str, Any], wanted: Mapping[str, Any]) -> list[str]:
    """The keys in which a stored definition differs from the wanted one ("spec (its content)": another spec file)."""
    keys = sorted(set(stored) | set(wanted))
    out = []
    for key in keys:
        if key == "spec":
            a, b = stored.get(key) or {}, wanted.get(key) or {}
            if a.get("sha256") != b.get("sha256"):
                out.append("spec (its content)")
            elif a != b:
                out.append("spec")
        elif stored.get(key) != wanted.get(key):
            out.append(key)
    return out


def _not_a_sweep_directory(root: Path) -> SpecError:
    return SpecError(f"--out {root}: not empty and not a sweep directory (no sweep.json); choose another "
                     f"--out or empty it")


def _stored_definition(layout: SweepLayout) -> Any:
    """The definition in sweep.json; `SpecError` where there is no such file, `FormatError` where it is damaged."""
    if not layout.definition.is_file():
        raise _not_a_sweep_directory(layout.root)
    stored = _read_json(layout.definition)
    if not isinstance(stored, dict) or stored.get("format") != SWEEP_FORMAT:
        raise FormatError(f"{layout.definition}: not a sweep definition (format {SWEEP_FORMAT!r})")
    return stored.get("definition", {})


def _refusal(layout: SweepLayout, definition: Mapping[str, Any], num_variants: int, refused: Refused) -> Exception:
    """The error of a directory this sweep cannot run in (telling, without resume, whether it holds this sweep)."""
    root = layout.root
    if refused.reason is Refusal.NOT_A_DIRECTORY:
        return SpecError(f"--out {root}: exists and is not a directory")
    if refused.reason is Refusal.NOT_A_RUN:
        return _not_a_sweep_directory(root)
    if refused.reason is Refusal.ANOTHER_RUN:
        return SpecError(f"--resume: {root} holds another sweep (it differs in: {', '.join(refused.differences)}); "
                         f"rerun with that sweep's spec and grids, or choose another --out")
    differs = _differences(_stored_definition(layout), definition)
    if differs:
        return SpecError(f"--out {root}: already holds a different sweep (it differs in: {', '.join(differs)}); "
                         f"choose another --out or delete it")
    done = len(list(layout.variants.glob("v*.json"))) if layout.variants.is_dir() else 0
    return SpecError(f"--out {root}: already holds this sweep ({done} of {num_variants} variants done); pass "
                     f"--resume to finish it, or choose another --out")


def prepare_directory(layout: SweepLayout, definition: Mapping[str, Any], spec_path: Path, resume: bool,
                      num_variants: int) -> None:
    """Check `layout.root` can take this sweep (new, empty, or this sweep with `resume`) and store
    its definition. Raises `SpecError` naming the directory and what differs."""
    open_run_directory(RunDirectory(layout.root, layout.definition.name), resume=resume,
                       read_record=lambda: _stored_definition(layout),
                       differences=lambda stored: _differences(stored, definition),
                       refuse=functools.partial(_refusal, layout, definition, num_variants))
    layout.variants.mkdir(exist_ok=True)
    for stray in layout.variants.glob(".*.tmp-*"):  # left by a run killed while writing
        stray.unlink(missing_ok=True)
    write_json_atomically(layout.definition, {"format": SWEEP_FORMAT, "version": SWEEP_VERSION,
                                              "hash": definition_hash(definition), "spec_path": str(spec_path),
                                              "definition": definition})


def finished_rows(layout: SweepLayout, variants: Sequence[Variant], sweep_hash: str) -> dict[int, dict[str, Any]]:
    """The rows of finished variants on disk (index -> row), each checked to belong to this sweep."""
    by_id = {v.id: v for v in variants}
    rows: dict[int, dict[str, Any]] = {}
    for path in sorted(layout.variants.glob("v*.json")):
        if not VARIANT_FILE_RE.fullmatch(path.name):
            continue
        data = _read_json(path)
        if not isinstance(data, dict) or not isinstance(data.get("row"), dict):
            raise FormatError(f"{path}: not a sweep variant record; delete it to recompute it")
        variant = by_id.get(path.stem)
        if variant is None or data.get("sweep") != sweep_hash or data["row"].get("variant") != path.stem:
            raise FormatError(f"{path}: does not belong to this sweep (sweep {data.get('sweep')!r}, expected "
                              f"{sweep_hash!r}); delete it to recompute it")
        rows[variant.index] = data["row"]
    return rows


def write_outcome(layout: SweepLayout, outcome: VariantOutcome, sweep_hash: str) -> None:
    """A finished variant: its rollouts first, then its row (whose presence marks it done)."""
    variant_id = outcome.row["variant"]
    if outcome.rollouts:
        save_rollouts(layout.rollouts(variant_id), outcome.rollouts)
    write_json_atomically(layout.row(variant_id), {"sweep": sweep_hash, "row": outcome.row})
