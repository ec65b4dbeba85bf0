"""Small static line / scatter plots drawn with OpenCV (no matplotlib): axes, ticks, labels, legend.

    image = line_plot([Series("m2i", x, y), Series("oracle", x, y_ref, dashed=True)],
                      title="PET against delay", x_label="delay (s)", y_label="PET (s)")
    write_png("pet.png", image)

Images are (H, W, 3) uint8 BGR arrays, as OpenCV writes them. Non-finite y values are left out
(a line is broken there). `x_ticks` gives categorical axes their labels (x positions 0, 1, ...).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from m2i_sim.atomic_write import write_atomically
from m2i_sim.errors import SpecError

# The "tab10" palette, as BGR.
PALETTE_BGR: tuple[tuple[int, int, int], ...] = (
    (180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
    (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23))
FONT = cv2.FONT_HERSHEY_SIMPLEX
TEXT_BGR = (40, 40, 40)
GRID_BGR = (228, 228, 228)
AXIS_BGR = (90, 90, 90)


@dataclasses.dataclass(frozen=True)
class Series:
    """One data series: x (N,), y (N,) floats (non-finite y are skipped).

    colour_bgr: None picks the next palette colour; dashed: a dashed line (e.g. a reference);
    line / markers: draw the connecting line, the point markers.
    """

    label: str
    x: np.ndarray
    y: np.ndarray
    colour_bgr: tuple[int, int, int] | None = None
    dashed: bool = False
    line: bool = True
    markers: bool = True

    def __post_init__(self) -> None:
        x, y = np.asarray(self.x, np.float64), np.asarray(self.y, np.float64)
        if x.ndim != 1 or x.shape != y.shape:
            raise SpecError(f"series {self.label!r}: x and y must be 1-D of one length, got {x.shape} and {y.shape}")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", y)


def nice_ticks(lo: float, hi: float, max_ticks: int = 6) -> np.ndarray:
    """Round tick values (1, 2, 2.5 or 5 x 10^k apart) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise SpecError(f"ticks: expected a finite range, got [{lo}, {hi}]")
    if hi < lo:
        lo, hi = hi, lo
    if hi - lo < 1e-12:
        pad = max(abs(lo) * 0.1, 0.5)
        lo, hi = lo - pad, hi + pad
    raw = (hi - lo) / max(max_ticks - 1, 1)
    magnitude = 10.0 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * magnitude >= raw * (1 - 1e-9))
    first = math.floor(lo / step + 1e-9) * step
    last = math.ceil(hi / step - 1e-9) * step
    count = round((last - first) / step) + 1
    return np.round(first + step * np.arange(count), 10)


def _tick_text(value: float, ticks: np.ndarray) -> str:
    step = float(f"{np.min(np.diff(ticks)):.6g}") if len(ticks) > 1 else 1.0
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step > 0 else 0
    if not float(step * 10**decimals).is_integer():
        decimals += 1
    text = f"{value:.{decimals}f}"
    return "0" if text.lstrip("-").strip("0.") == "" else text


def _text_size(text: str, scale: float, thickness: int = 1) -> tuple[int, int]:
    (w, h), baseline = cv2.getTextSize(text, FONT, scale, thickness)
    return w, h + baseline


def _put(image: np.ndarray, text: str, x: int, y: int, scale: float, anchor: str = "left",
         thickness: int = 1, colour: tuple[int, int, int] = TEXT_BGR) -> None:
    """Text with its vertical centre at y; anchor left / centre / right at x."""
    (w, h), _ = cv2.getTextSize(text, FONT, scale, thickness)
    dx = {"left": 0, "centre": -w // 2, "right": -w}[anchor]
    cv2.putText(image, text, (x + dx, y + h // 2), FONT, scale, colour, thickness, cv2.LINE_AA)


def _put_vertical(image: np.ndarray, text: str, x: int, y: int, scale: float) -> None:
    """Text rotated 90 degrees anticlockwise, centred at (x, y)."""
    w, h = _text_size(text, scale)
    patch = np.full((h + 4, w + 4, 3), 255, np.uint8)
    _put(patch, text, 2, (h + 4) // 2, scale)
    patch = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)  # (w + 4, h + 4, 3)
    top, left = y - patch.shape[0] // 2, x - patch.shape[1] // 2
    top, left = max(top, 0), max(left, 0)
    bottom, right = min(top + patch.shape[0], image.shape[0]), min(left + patch.shape[1], image.shape[1])
    image[top:bottom, left:right] = np.minimum(image[top:bottom, left:right], patch[:bottom - top, :right - left])


def _dashed_line(image: np.ndarray, p: tuple[int, int], q: tuple[int, int], colour: tuple[int, int, int],
                 thickness: int, dash_px: int = 9, gap_px: int = 6) -> None:
    length = math.hypot(q[0] - p[0], q[1] - p[1])
    if length < 1:
        return
    ux, uy = (q[0] - p[0]) / length, (q[1] - p[1]) / length
    s = 0.0
    while s < length:
        e = min(s + dash_px, length)
        a = (round(p[0] + ux * s), round(p[1] + uy * s))
        b = (round(p[0] + ux * e), round(p[1] + uy * e))
        cv2.line(image, a, b, colour, thickness, cv2.LINE_AA)
        s = e + gap_px


def _range(values: list[np.ndarray], ticks: Sequence[tuple[float, str]] | None) -> tuple[float, float]:
    finite = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.zeros(0)
    if ticks:
        finite = np.concatenate([finite, np.array([t for t, _ in ticks], np.float64)])
    if not len(finite):
        return 0.0, 1.0
    return float(finite.min()), float(finite.max())


def line_plot(series: Sequence[Series], *, title: str, x_label: str, y_label: str,
              size_px: tuple[int, int] = (820, 500), x_ticks: Sequence[tuple[float, str]] | None = None,
              note: str = "") -> np.ndarray:
    """A line / scatter plot of `series` as a (H, W, 3) uint8 BGR image of `size_px` = (W, H).

    `x_ticks` [(position, label), ...] replaces the numeric x ticks (categorical axes); `note` is a
    small line of text under the title (e.g. what was averaged)."""
    width, height = int(size_px[0]), int(size_px[1])
    if width < 320 or height < 240:
        raise SpecError(f"plot size: expected at least 320 x 240 px, got {width} x {height}")
    image = np.full((height, width, 3), 255, np.uint8)
    scale, small = 0.5, 0.42

    legend = [s for s in series if s.label]
    legend_w = (max(_text_size(s.label, small)[0] for s in legend) + 48) if legend else 0
    legend_w = min(legend_w, width // 3)
    top = 46 if note else 34
    left, right, bottom = 78, width - 16 - legend_w, height - 52
    if right - left < 120:
        raise SpecError(f"plot size: {width} px is too narrow for the legend")

    xs = [s.x for s in series]
    ys = [np.where(np.isfinite(s.y), s.y, np.nan) for s in series]
    x_lo, x_hi = _range(xs, x_ticks)
    y_lo, y_hi = _range([y for y in ys], None)
    xt = np.array([t for t, _ in x_ticks]) if x_ticks else nice_ticks(x_lo, x_hi)
    yt = nice_ticks(y_lo, y_hi)
    if x_ticks:
        pad = 0.5 if len(xt) > 1 else 1.0
        x0, x1 = float(xt.min()) - pad * 0.6, float(xt.max()) + pad * 0.6
    else:
        pad = 0.03 * float(xt[-1] - xt[0])
        x0, x1 = float(xt[0]) - pad, float(xt[-1]) + pad
    pad = 0.03 * float(yt[-1] - yt[0])
    y0, y1 = float(yt[0]) - pad, float(yt[-1]) + pad

    def px(x: float, y: float) -> tuple[int, int]:
        u = (x - x0) / (x1 - x0) if x1 > x0 else 0.5
        v = (y - y0) / (y1 - y0) if y1 > y0 else 0.5
        return round(left + u * (right - left)), round(bottom - v * (bottom - top))

    # Grid and ticks.
    for value in yt:
        _, yy = px(x0, float(value))
        cv2.line(image, (left, yy), (right, yy), GRID_BGR, 1)
        _put(image, _tick_text(float(value), yt), left - 8, yy, small, "right")
    labels = [label for _, label in x_ticks] if x_ticks else [_tick_text(float(v), xt) for v in xt]
    for value, label in zip(xt, labels):
        xx, _ = px(float(value), y0)
        cv2.line(image, (xx, top), (xx, bottom), GRID_BGR, 1)
        cv2.line(image, (xx, bottom), (xx, bottom + 5), AXIS_BGR, 1)
        _put(image, label, xx, bottom + 16, small, "centre")
    cv2.rectangle(image, (left, top), (right, bottom), AXIS_BGR, 1)

    # Data.
    colours = []
    for k, (s, y) in enumerate(zip(series, ys)):
        colour = s.colour_bgr or PALETTE_BGR[k % len(PALETTE_BGR)]
        colours.append(colour)
        order = np.argsort(s.x, kind="stable")
        points = [(px(float(a), float(b)) if math.isfinite(b) else None) for a, b in zip(s.x[order], y[order])]
        if s.line:
            for p, q in itertools.pairwise(points):
                if p is None or q is None:
                    continue
                if s.dashed:
                    _dashed_line(image, p, q, colour, 2)
                else:
                    cv2.line(image, p, q, colour, 2, cv2.LINE_AA)
        if s.markers:
            for p in points:
                if p is None:
                    continue
                if s.dashed:
                    cv2.rectangle(image, (p[0] - 4, p[1] - 4), (p[0] + 4, p[1] + 4), colour, 2, cv2.LINE_AA)
                else:
                    cv2.circle(image, p, 4, colour, -1, cv2.LINE_AA)
    if not any(np.isfinite(y).any() for y in ys):
        _put(image, "no finite values", (left + right) // 2, (top + bottom) // 2, scale, "centre")

    # Labels, title, legend.
    _put(image, title, width // 2, 16, 0.58, "centre", thickness=1)
    if note:
        _put(image, note, width // 2, 34, 0.4, "centre", colour=(110, 110, 110))
    _put(image, x_label, (left + right) // 2, height - 16, scale, "centre")
    _put_vertical(image, y_label, 16, (top + bottom) // 2, scale)
    row = top + 10
    for s, colour in zip(series, colours):
        if not s.label:
            continue
        x_line = right + 14
        if s.dashed:
            _dashed_line(image, (x_line, row), (x_line + 26, row), colour, 2, dash_px=7, gap_px=4)
        elif s.line:
            cv2.line(image, (x_line, row), (x_line + 26, row), colour, 2, cv2.LINE_AA)
        if s.markers:
            centre = (x_line + 13, row)
            if s.dashed:
                cv2.rectangle(image, (centre[0] - 4, row - 4), (centre[0] + 4, row + 4), colour, 2, cv2.LINE_AA)
            else:
                cv2.circle(image, centre, 4, colour, -1, cv2.LINE_AA)
        text = s.label
        while _text_size(text, small)[0] > legend_w - 40 and len(text) > 4:
            text = text[:-2] + "~"
        _put(image, text, x_line + 34, row, small)
        row += 20
        if row > bottom:
            break
    return image


def png_bytes(image: np.ndarray) -> bytes:
    """PNG-encoded bytes of a (H, W, 3) uint8 image."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise SpecError(f"image: expected (H, W, 3) uint8, got {image.dtype} {image.shape}")
    ok, encoded = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - OpenCV fails only on invalid input, checked above
        raise SpecError("image: OpenCV could not encode it as PNG")
    return encoded.tobytes()


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write `image` as a PNG file, atomically."""
    data = png_bytes(image)
    return write_atomically(path, lambda handle: handle.write(data))
