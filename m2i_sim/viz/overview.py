"""A sweep at a glance: every variant's reactor in one view, coloured by the swept value.

Entity tree (`<variant>` escaped as in `recording`):

    overview/reactor/<variant>       the reactor's footprint at each step, in its variant's colour
    overview/reactor_path/<variant>  the path the reactor drives from "now" on (static), same colour
    overview/influencer/<variant>    the influencer's footprint at each step, same colour, fainter
    overview/progress/<variant>      scalar: the metres the reactor has driven since "now" (the fan:
                                     a reactor that yields flattens out, one that goes climbs)
    overview/response/<metric>       static image: PET and minimum gap against the swept value, one line
                                     per series (e.g. per value of a second axis), references dashed; a
                                     sweep's plots show the values its rows scored (results.csv)
    overview/colour_key              static image: which colour is which swept value

Colours run from blue (the smallest swept value) through cyan, green and yellow to red (the
largest), a scale with no end too dark for the native viewer's dark background or too pale for the
web viewer's light one. Reference runs (the oracle reactor of a sweep) are left out of the fan and drawn
dashed in the response plots. Where the rollouts come without sweep values, `order_overview` uses
each variant's position in the recording as its value.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from m2i_sim.errors import SpecError
from m2i_sim.metrics.compliance import min_gap_m
from m2i_sim.metrics.rollout_metrics import closed_loop_tracks, rollout_pet
from m2i_sim.sim.types import Rollout
from m2i_sim.viz.entities import MAP_BACKGROUND, TIMELINE, closed_footprints, part, send_strips
from m2i_sim.viz.plots import FONT, PALETTE_BGR, TEXT_BGR, Series, line_plot, nice_ticks

RESPONSES = (("pet_s", "PET (s)"), ("min_gap_m", "minimum gap (m)"))  # metric: its axis label
SCALE_RGB = np.array([(60, 90, 230), (30, 170, 210), (70, 185, 90), (225, 190, 40), (215, 60, 60)], np.float64)
ORDER_PATH, ORDER_INFLUENCER, ORDER_REACTOR = 20.0, 28.0, 30.0
MAX_ORDER_TICKS = 12  # an order overview labels its x axis with the variant names up to this many


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    """Where one variant sits in the sweep: `value` on the swept axis (a category's index for a
    categorical axis), the response-plot line it belongs to, its tab title; `reference`: a reference
    run (the oracle reactor), dashed in the plots and not in the fan. `pet_s` and `min_gap_m`: the
    pair's PET (s) and minimum gap (m) as the sweep scored the run (its row, with the conflict paths;
    nan where the row has none), None when it was not scored (`pair_response` then computes them)."""

    value: float
    series: str
    title: str
    reference: bool = False
    pet_s: float | None = None
    min_gap_m: float | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.value):
            raise SpecError(f"sweep point {self.title!r}: value must be finite, got {self.value}")


@dataclasses.dataclass(frozen=True)
class SweepOverview:
    """The swept axis (`axis_label`, with its unit) and each variant's point (variant label -> point);
    `x_ticks` [(value, text), ...] names a categorical axis's values."""

    axis_label: str
    points: Mapping[str, SweepPoint]
    x_ticks: tuple[tuple[float, str], ...] | None = None

    def __post_init__(self) -> None:
        if not self.axis_label:
            raise SpecError("sweep overview: axis_label must not be empty")
        if not self.points:
            raise SpecError("sweep overview: no variants (points is empty)")

    def restricted(self, variants: Sequence[str]) -> SweepOverview | None:
        """The points of `variants` only (None when there are none)."""
        points = {v: self.points[v] for v in variants if v in self.points}
        return dataclasses.replace(self, points=points) if points else None

    @property
    def fan(self) -> list[str]:
        """The variants drawn in the fan (all but the references)."""
        return [v for v, p in self.points.items() if not p.reference]

    @property
    def value_range(self) -> tuple[float, float]:
        values = [p.value for p in self.points.values()]
        return min(values), max(values)

    def colour(self, variant: str) -> tuple[int, int, int]:
        lo, hi = self.value_range
        return scale_colour(self.points[variant].value, lo, hi)


def scale_colour(value: float, lo: float, hi: float) -> tuple[int, int, int]:
    """RGB of `value` on the colour scale spanning [lo, hi] (the middle colour when lo == hi)."""
    u = 0.5 if hi <= lo else min(max((value - lo) / (hi - lo), 0.0), 1.0)
    position = u * (len(SCALE_RGB) - 1)
    k = min(int(position), len(SCALE_RGB) - 2)
    rgb = SCALE_RGB[k] + (position - k) * (SCALE_RGB[k + 1] - SCALE_RGB[k])
    return int(round(rgb[0])), int(round(rgb[1])), int(round(rgb[2]))


def order_overview(variants: Sequence[str]) -> SweepOverview:
    """An overview of rollouts without sweep values: a variant's position in the recording is its value."""
    ticks = tuple((float(k), v) for k, v in enumerate(variants)) if len(variants) <= MAX_ORDER_TICKS else None
    return SweepOverview("variant (recording order)",
                         {v: SweepPoint(float(k), "reactor", v) for k, v in enumerate(variants)}, ticks)


def _value_text(value: Any) -> str:
    return value if isinstance(value, str) else f"{value:g}"


def _scored(row: Mapping[str, Any], prefix: str) -> dict[str, float | None]:
    """The PET and minimum gap a sweep row scored for its reactor (`prefix` "") or its oracle reference
    ("oracle_"): nan where the column holds None (inf and nan are written as None), None where the
    row has no such column."""
    def value(key: str) -> float | None:
        if key not in row:
            return None
        return float("nan") if row[key] is None else float(row[key])

    return {"pet_s": value(f"{prefix}pet_s"), "min_gap_m": value(f"{prefix}min_gap_m")}


def sweep_overview(rows: Sequence[Mapping[str, Any]], axes: Sequence[Any], policy: str) -> SweepOverview | None:
    """The overview of a sweep from its rows and axes (anything with `name`, `values`, `label` and
    `categorical`, like `studies.sweep.GridAxis`): coloured by the first axis with more than one
    value, one response line per combination of the other axes, each ok variant's oracle run
    (`<variant>-oracle`) as its reference. Each point carries the PET and minimum gap its row scored
    (the reference's from the `oracle_` columns), so the response plots show results.csv's values
    instead of scoring the rollouts again. None when nothing was swept or no variant is ok."""
    swept = [a for a in axes if len(a.values) > 1]
    ok = [r for r in rows if r.get("status") == "ok"]
    if not swept or not ok:
        return None
    axis, others = swept[0], swept[1:]
    index = {v: float(k) for k, v in enumerate(axis.values)}
    points = {}
    for row in ok:
        value = index[row[axis.name]] if axis.categorical else float(row[axis.name])
        rest = " ".join(f"{a.name}={_value_text(row[a.name])}" for a in others)
        title = f"{row['variant']}: " + ", ".join(f"{a.name} {_value_text(row[a.name])}" for a in swept)
        points[row["variant"]] = SweepPoint(value, f"{policy} {rest}".strip(), title, **_scored(row, ""))
        points[f"{row['variant']}-oracle"] = SweepPoint(value, f"oracle {rest}".strip(), f"{title}, oracle", True,
                                                        **_scored(row, "oracle_"))
    ticks = tuple((k, str(v)) for v, k in index.items()) if axis.categorical else None
    return SweepOverview(axis.label, points, ticks)


# ------------------------------------------------------------------------------------------ responses
def pair_response(result: Rollout) -> dict[str, float]:
    """The pair's PET (from the footprints both drive from "now" on, without the conflict paths a
    sweep's scoring adds; inf: the second never reached the conflict area, nan: no conflict area) and
    minimum box-to-box gap over those steps: what the response plots show of runs nobody scored."""
    future, pair = closed_loop_tracks(result), [result.influencer, result.reactor]
    xy, heading = future.xy_m[pair], future.heading_rad[pair]  # (2, F, 2), (2, F)
    valid, length, width = future.valid[pair], future.length_m[pair], future.width_m[pair]
    pet = rollout_pet(result)  # no conflict paths
    gap = float(min_gap_m(xy, heading, length, width, valid)[0, 1])
    return {"pet_s": float(pet.pet_s), "min_gap_m": gap if math.isfinite(gap) else float("nan")}


def response_images(rollouts: Mapping[str, Rollout], overview: SweepOverview) -> dict[str, np.ndarray]:
    """metric -> (H, W, 3) uint8 RGB plot of the metric against the swept value (one line per series).

    When every point carries the values its sweep scored (`SweepPoint.pet_s`, `min_gap_m`: a sweep's
    variants and their oracle references), the plots show those, the PET results.csv shows (with the
    conflict paths), and no rollout is scored again; otherwise each run's `pair_response`.
    """
    scored = all(p.pet_s is not None and p.min_gap_m is not None for p in overview.points.values())
    responses = ({v: {"pet_s": p.pet_s, "min_gap_m": p.min_gap_m} for v, p in overview.points.items()} if scored
                 else {v: pair_response(rollouts[v]) for v in overview.points})
    series_names = list(dict.fromkeys(p.series for p in overview.points.values()))
    reference_of = {name: any(p.reference for p in overview.points.values() if p.series == name) for name in series_names}
    plain = [n for n in series_names if not reference_of[n]]
    images = {}
    for metric, label in RESPONSES:
        lines = []
        for name in series_names:
            members = sorted((p.value, v) for v, p in overview.points.items() if p.series == name)
            colour_index = plain.index(name) if name in plain else _partner(name, plain)
            lines.append(Series(name, np.array([x for x, _ in members]),
                                np.array([responses[v][metric] for _, v in members]),
                                PALETTE_BGR[colour_index % len(PALETTE_BGR)], dashed=reference_of[name]))
        image = line_plot(lines, title=f"{label} against {overview.axis_label}", x_label=overview.axis_label,
                          y_label=label, size_px=(560, 330), x_ticks=overview.x_ticks)
        images[metric] = np.ascontiguousarray(image[:, :, ::-1])  # BGR -> RGB
    return images


def _partner(reference: str, plain: list[str]) -> int:
    """A reference series's colour: that of the plain series with the same words after the first
    ("oracle speed=1" goes with "m2i speed=1"), else the next free one."""
    rest = reference.split(" ", 1)[1:] or [""]
    for k, name in enumerate(plain):
        if (name.split(" ", 1)[1:] or [""]) == rest:
            return k
    return len(plain)


def colour_key_image(overview: SweepOverview, size_px: tuple[int, int] = (560, 80)) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the colour scale with the swept axis's ticks and label."""
    width, height = size_px
    image = np.full((height, width, 3), 255, np.uint8)
    lo, hi = overview.value_range
    left, right, top, bottom = 30, width - 30, 28, 50
    for x in range(left, right + 1):
        colour = scale_colour(lo + (hi - lo) * (x - left) / (right - left), lo, hi)
        image[top:bottom, x] = colour
    ticks = overview.x_ticks or tuple((float(t), f"{t:g}") for t in nice_ticks(lo, hi) if lo - 1e-9 <= t <= hi + 1e-9)
    for value, text in ticks:
        x = left if hi <= lo else round(left + (right - left) * (value - lo) / (hi - lo))
        cv2.line(image, (x, bottom), (x, bottom + 5), TEXT_BGR, 1)
        (w, h), _ = cv2.getTextSize(text, FONT, 0.42, 1)
        cv2.putText(image, text, (x - w // 2, bottom + 8 + h), FONT, 0.42, TEXT_BGR, 1, cv2.LINE_AA)
    caption = f"colour: {overview.axis_label}"
    cv2.putText(image, caption, (left, 19), FONT, 0.5, TEXT_BGR, 1, cv2.LINE_AA)
    return image


# ------------------------------------------------------------------------------------------ logging
def driven_since_now_m(result: Rollout) -> np.ndarray:
    """(F,) the metres the reactor has driven at each step from `current_index` on (valid steps)."""
    future, r = result.tracks.since(result.current_index), result.reactor
    xy = np.stack([future.x_m[r], future.y_m[r]], axis=-1)  # (F, 2)
    step = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
    valid = future.valid[r]
    step[~(valid & np.r_[True, valid[:-1]])] = 0.0
    return np.cumsum(step)


def log_overview(rec: rr.RecordingStream, rollouts: Mapping[str, Rollout], overview: SweepOverview) -> None:
    """The fan (footprints, paths, progress) of every non-reference variant, the response plots and
    the colour key."""
    for variant in overview.fan:
        result, colour = rollouts[variant], overview.colour(variant)
        footprints = closed_footprints(result)  # (A, T, 5, 2)
        for role, agent, alpha, order in (("reactor", result.reactor, 255, ORDER_REACTOR),
                                          ("influencer", result.influencer, 110, ORDER_INFLUENCER)):
            steps = np.flatnonzero(result.tracks.valid[agent])
            send_strips(rec, f"overview/{role}/{part(variant)}", steps, list(footprints[agent, steps]),
                        (*colour, alpha), 0.12 if role == "reactor" else 0.08, order)
        ci, r, future = result.current_index, result.reactor, result.tracks.since(result.current_index)
        path = np.stack([future.x_m[r], future.y_m[r]], axis=-1)[future.valid[r]]  # (V, 2)
        if len(path) >= 2:
            rec.log(f"overview/reactor_path/{part(variant)}",
                    rr.LineStrips2D([path], colors=[(*colour, 200)], radii=0.08, draw_order=ORDER_PATH), static=True)
        steps = np.arange(ci, result.tracks.num_steps)
        rec.send_columns(f"overview/progress/{part(variant)}", indexes=[rr.TimeColumn(TIMELINE, sequence=steps)],
                         columns=rr.Scalars.columns(scalars=driven_since_now_m(result)))
    for metric, image in response_images(rollouts, overview).items():
        rec.log(f"overview/response/{metric}", rr.Image(image, color_model="RGB"), static=True)
    rec.log("overview/colour_key", rr.Image(colour_key_image(overview), color_model="RGB"), static=True)


def overview_view(overview: SweepOverview, bounds: rrb.VisualBounds2D | None) -> rrb.Container:
    """The overview tab: the fan on the map above the colour key (left); the reactors' progress and
    the response plots (right). The progress plot has no legend: the colour key is its key."""
    lines = {f"overview/progress/{part(v)}": rr.SeriesLines(colors=[overview.colour(v)], names=[overview.points[v].title])
             for v in overview.fan}
    fan = rrb.Spatial2DView(origin="/", contents=["world/map/**", "overview/reactor/**", "overview/reactor_path/**",
                                                   "overview/influencer/**"],
                            name=f"all variants, coloured by {overview.axis_label}", visual_bounds=bounds,
                            background=MAP_BACKGROUND)
    progress = rrb.TimeSeriesView(origin="overview/progress", name="reactor: metres driven since now",
                                  overrides=lines, plot_legend=rrb.PlotLegend(visible=False))
    plots = [rrb.Spatial2DView(origin=f"overview/response/{metric}", name=label) for metric, label in RESPONSES]
    key = rrb.Spatial2DView(origin="overview/colour_key", name="colour key")
    return rrb.Horizontal(rrb.Vertical(fan, key, row_shares=[6, 1]), rrb.Vertical(progress, *plots),
                          column_shares=[1, 1], name="overview")
