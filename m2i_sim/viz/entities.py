"""What every part of a recording shares: the timeline, entity-path parts, footprints as line strips,
and the columnar send of one strip per step (`recording` and `overview` both log through these)."""

from __future__ import annotations

import numpy as np
import rerun as rr

from m2i_sim.scenario.geometry import box_corners
from m2i_sim.sim.types import Rollout

TIMELINE = "step"
MAP_BACKGROUND = (18, 18, 18)  # every map view's: the colours are chosen for it, in the web viewer's light theme too


def part(text: str) -> str:
    """One entity-path part for a variant label or an agent name (slashes, spaces, ... escaped)."""
    return rr.escape_entity_path_part(text)


def variant_path(variant: str) -> str:
    return f"world/{part(variant)}"


def closed_footprints(result: Rollout) -> np.ndarray:
    """(A, T, 5, 2) every agent's oriented box at every step, as a closed line strip."""
    t = result.tracks
    corners = box_corners(t.x_m, t.y_m, t.heading_rad, t.length_m[:, None], t.width_m[:, None])  # (A, T, 4, 2)
    return np.concatenate([corners, corners[:, :, :1]], axis=2)  # (A, T, 5, 2)


def send_strips(rec: rr.RecordingStream, path: str, steps: np.ndarray, strips: list[np.ndarray],
                colour: tuple[int, ...], radius: float, draw_order: float, label: str | None = None) -> None:
    """One line strip per step at `steps` (K,), all in one style: a single columnar send."""
    if len(strips) == 0:
        return
    n = len(strips)
    columns = rr.LineStrips2D.columns(strips=strips, colors=[colour] * n, radii=[radius] * n,
                                      labels=None if label is None else [label] * n, draw_order=[draw_order] * n)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, sequence=np.asarray(steps, dtype=np.int64))],
                     columns=columns)
