"""A sweep's grid: the axes (`AXES`: which perturbation parameter each sets), parsing them, their variants.

Every variant is one point of the cartesian product of the grid axes (the first axis varies
slowest). Each axis sets one perturbation parameter (`delay` -> TimeShift.delay_s, `speed` ->
SpeedScale.factor, `stop_at` / `stop_wait` -> StopAndWait, `brake_at` / `brake_decel` / `brake_to` /
`brake_hold` -> HardBrake, `offset` -> LateralOffset, `gap` -> GapAcceptance, `route` ->
AlternateRoute); a variant's perturbations are composed in a fixed order (`COMPOSE_ORDER`: gap,
route, delay, speed, stop, brake, offset).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

from m2i_sim.errors import SpecError
from m2i_sim.policies.perturbations import (
    AlternateRoute,
    Compose,
    GapAcceptance,
    HardBrake,
    InfeasiblePlanError,
    LateralOffset,
    Perturbation,
    PerturbationContext,
    SpeedScale,
    StopAndWait,
    TimeShift,
)
from m2i_sim.sim.scene import SimScene
from m2i_sim.studies.sweep_outputs import AxisValue

MAX_AXIS_VALUES = 10_000
MAX_VARIANTS = 100_000


@dataclasses.dataclass(frozen=True)
class AxisKind:
    """How a grid axis maps onto a perturbation: `perturbation.field` takes the axis's values.

    primary: the axis makes the perturbation (the others only tune one made by a primary axis);
    minimum / strict: the smallest allowed value (strict: exclusive), None for any;
    label: the axis in plots and reports, with its unit.
    """

    name: str
    perturbation: type[Perturbation]
    field: str
    primary: bool
    label: str
    minimum: float | None = None
    strict: bool = False

    @property
    def categorical(self) -> bool:
        return self.perturbation is AlternateRoute


AXES: dict[str, AxisKind] = {a.name: a for a in (
    AxisKind("delay", TimeShift, "delay_s", True, "influencer delay (s)"),
    AxisKind("speed", SpeedScale, "factor", True, "influencer speed factor", 0.0, strict=True),
    AxisKind("stop_at", StopAndWait, "at_m", True, "influencer stops at (m along its path)", 0.0),
    AxisKind("stop_wait", StopAndWait, "wait_s", False, "influencer stop duration (s)", 0.0),
    AxisKind("brake_at", HardBrake, "at_s", True, "influencer brakes at (s)", 0.0),
    AxisKind("brake_decel", HardBrake, "decel_mps2", False, "influencer braking (m/s^2)", 0.0, strict=True),
    AxisKind("brake_to", HardBrake, "to_speed_mps", False, "influencer brakes to (m/s)", 0.0),
    AxisKind("brake_hold", HardBrake, "hold_s", False, "influencer holds the braked speed (s)", 0.0),
    AxisKind("offset", LateralOffset, "offset_m", True, "influencer lateral offset (m, left +)"),
    AxisKind("gap", GapAcceptance, "factor", True, "influencer critical-gap factor", 0.0, strict=True),
    AxisKind("route", AlternateRoute, "route", True, "influencer route"),
)}
# The order in which one variant's perturbations are composed: the oracle re-drive and the route
# swap make a new plan, the timing changes re-time its path, the offset moves it last.
COMPOSE_ORDER: tuple[type[Perturbation], ...] = (GapAcceptance, AlternateRoute, TimeShift, SpeedScale, StopAndWait,
                                                 HardBrake, LateralOffset)


@dataclasses.dataclass(frozen=True)
class GridAxis:
    """One swept parameter: an `AXES` name and its values (floats; route names for `route`)."""

    name: str
    values: tuple[AxisValue, ...]

    @property
    def kind(self) -> AxisKind:
        return AXES[self.name]

    @property
    def label(self) -> str:
        return self.kind.label

    @property
    def categorical(self) -> bool:
        return self.kind.categorical

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "values": list(self.values)}


def _known_axes() -> str:
    return ", ".join(AXES)


def _number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SpecError(f"{where}: {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise SpecError(f"{where}: expected a finite number, got {text.strip()!r}")
    return value


def _range_values(spec: str, where: str) -> tuple[float, ...]:
    parts = spec.split(":")
    if len(parts) != 3:
        raise SpecError(f"{where}: expected start:stop:step (an inclusive range), got {spec!r}")
    start, stop, step = (_number(p, where) for p in parts)
    if step <= 0:
        raise SpecError(f"{where}: the step must be positive, got {step:g}")
    if stop < start:
        raise SpecError(f"{where}: the range ends ({stop:g}) before it starts ({start:g})")
    count = math.floor((stop - start) / step + 1e-9) + 1
    if count > MAX_AXIS_VALUES:
        raise SpecError(f"{where}: {count} values, more than the {MAX_AXIS_VALUES} an axis may have")
    return tuple(round(start + k * step, 10) + 0.0 for k in range(count))  # + 0.0: no -0.0


def parse_grid(expression: str) -> GridAxis:
    """`NAME=start:stop:step` (inclusive), `NAME=v1,v2,...`, or `route=name1,name2` -> a `GridAxis`.

    Raises `SpecError` naming the expression: an unknown axis, a malformed range or number, a
    duplicate or out-of-range value."""
    if not isinstance(expression, str):
        raise SpecError(f"grid: expected a string like 'delay=-2:2:0.5', got {type(expression).__name__}")
    name, sep, spec = expression.partition("=")
    name, spec = name.strip(), spec.strip()
    if not sep or not name:
        raise SpecError(f"grid {expression!r}: expected NAME=VALUES, e.g. 'delay=-2:2:0.5' (axes: {_known_axes()})")
    kind = AXES.get(name)
    if kind is None:
        raise SpecError(f"grid {expression!r}: unknown axis {name!r} (known: {_known_axes()})")
    where = f"grid {name}"
    if not spec:
        raise SpecError(f"{where}: no values given")
    values: tuple[AxisValue, ...]
    if kind.categorical:
        names = tuple(v.strip() for v in spec.split(","))
        if any(not v for v in names):
            raise SpecError(f"{where}: empty route name in {spec!r}")
        values = names
    elif ":" in spec:
        values = _range_values(spec, where)
    else:
        values = tuple(_number(v, where) + 0.0 for v in spec.split(","))
    if len(set(values)) != len(values):
        repeated = next(v for v in values if values.count(v) > 1)
        raise SpecError(f"{where}: value {repeated!r} is given twice")
    if kind.minimum is not None:
        for v in values:
            assert isinstance(v, float)
            if v < kind.minimum or (kind.strict and v == kind.minimum):
                bound = ">" if kind.strict else ">="
                raise SpecError(f"{where}: {v:g} is out of range (expected {bound} {kind.minimum:g})")
    return GridAxis(name, values)


def parse_grids(expressions: Sequence[str | GridAxis]) -> tuple[GridAxis, ...]:
    """Several grid axes (expressions or `GridAxis`), checked together: at least one, no axis twice,
    every tuning axis (e.g. `stop_wait`) with its primary one (`stop_at`), not too many variants."""
    axes = tuple(e if isinstance(e, GridAxis) else parse_grid(e) for e in expressions)
    if not axes:
        raise SpecError("grid: no axes given (e.g. --grid 'delay=-2:2:0.5')")
    names = [a.name for a in axes]
    for a in axes:
        if a.name not in AXES:
            raise SpecError(f"grid {a.name}: unknown axis (known: {_known_axes()})")
        if not a.values:
            raise SpecError(f"grid {a.name}: no values given")
        if names.count(a.name) > 1:
            raise SpecError(f"grid {a.name}: the axis is given twice")
    for a in axes:
        if not a.kind.primary:
            primary = next(k.name for k in AXES.values() if k.perturbation is a.kind.perturbation and k.primary)
            if primary not in names:
                raise SpecError(f"grid {a.name}: needs a {primary} axis too (e.g. --grid '{primary}=20'), which "
                                f"places the {a.kind.perturbation.kind} it tunes")
    total = math.prod(len(a.values) for a in axes)
    if total > MAX_VARIANTS:
        raise SpecError(f"grid: {total} variants, more than the {MAX_VARIANTS} a sweep may have")
    return axes


@dataclasses.dataclass(frozen=True)
class Variant:
    """One point of the grid: `values` are (axis name, value) pairs in the axes' order."""

    index: int
    values: tuple[tuple[str, AxisValue], ...]

    @property
    def id(self) -> str:
        return f"v{self.index:04d}"

    @property
    def perturbation(self) -> Perturbation:
        return variant_perturbation(dict(self.values))


def variant_perturbation(values: Mapping[str, AxisValue]) -> Perturbation:
    """The perturbation of one grid point (axis name -> value): one per perturbation kind, composed
    in `COMPOSE_ORDER`; a kind's fields without an axis keep their defaults."""
    fields: dict[type[Perturbation], dict[str, AxisValue]] = {}
    for name, value in values.items():
        kind = AXES[name]
        fields.setdefault(kind.perturbation, {})[kind.field] = value
    parts = [cls(**fields[cls]) for cls in COMPOSE_ORDER if cls in fields]
    return parts[0] if len(parts) == 1 else Compose(tuple(parts))


def grid_variants(axes: Sequence[GridAxis]) -> list[Variant]:
    """The cartesian product of the axes, the first axis varying slowest."""
    names = [a.name for a in axes]
    return [Variant(i, tuple(zip(names, combo))) for i, combo in enumerate(itertools.product(*(a.values for a in axes)))]


def check_axes_fit_scene(axes: Sequence[GridAxis], scene: SimScene, context: PerturbationContext) -> None:
    """Fail before any work when an axis cannot apply to the scene: an unknown route, a route that does
    not start where the influencer is, a gap axis on a scene without an oracle."""
    for axis in axes:
        if axis.name == "gap" and context.replan is None:
            raise SpecError(f"grid gap: scene {scene.name} has no oracle to re-drive its influencer")
        if axis.name != "route":
            continue
        for route in axis.values:
            try:
                AlternateRoute(str(route)).apply(scene.influencer_plan, context)
            except InfeasiblePlanError:
                continue  # a property of this variant, recorded as such
            except SpecError as err:
                raise SpecError(f"grid route: {err}") from None
