"""Fixed-time traffic signals of the signalised junction family.

The four arms of the `signalised` layout (the intersection's roads) run in two phases: arms 0 and 2
together, then arms 1 and 3. Each phase is green for `green_s`, amber for `amber_s`, then red on every arm
for `all_red_s` before the other phase's green; `offset_s` is where in that cycle the first simulated step
falls. Left turns on green are permissive (they give way to oncoming traffic at the conflict zones, as at
the unsignalised intersection), and there is no turn on red.

A driver stops at its arm's stop line (the end of its first lane) while the arm is red or amber, unless it
can no longer stop comfortably (`OracleDriver.accelerations`'s `stop_line_m`, as on real maps). Scenes carry
the states as WOMD codes (`TrafficLights`: one signal per arm, on its approach lane), so a model or a
metric reads them as it reads a real scene's.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import numpy as np

from m2i_sim.errors import SpecError
from m2i_sim.scenario.synthetic.layouts import RoadLayout
from m2i_sim.scenario.synthetic.routes import RouteTables
from m2i_sim.scenario.types import TrafficLights

NUM_ARMS = 4
PHASE_OF_ARM = (0, 1, 0, 1)  # arms 0 and 2 share a phase, arms 1 and 3 the other


class SignalState(enum.IntEnum):
    """The WOMD lane-state codes the synthetic signals use."""

    STOP = 4
    CAUTION = 5
    GO = 6


@dataclasses.dataclass(frozen=True)
class SignalPlan:
    """A two-phase fixed-time cycle; times in seconds, `offset_s` the cycle time at simulation step 0."""

    green_s: float
    amber_s: float = 3.0
    all_red_s: float = 1.0
    offset_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("green_s", "amber_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise SpecError(f"signals.{name}: expected a positive number of seconds, got {value!r}")
        for name in ("all_red_s", "offset_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise SpecError(f"signals.{name}: expected a non-negative number of seconds, got {value!r}")

    @property
    def cycle_s(self) -> float:
        return 2 * (self.green_s + self.amber_s + self.all_red_s)

    def states(self, num_steps: int, dt_s: float) -> np.ndarray:
        """(num_steps, NUM_ARMS) `SignalState` codes from simulation step 0."""
        phase_s = self.green_s + self.amber_s + self.all_red_s
        t = (self.offset_s + dt_s * np.arange(num_steps)) % self.cycle_s  # (T,)
        active = (t // phase_s).astype(np.int64)  # (T,) the phase whose green, amber, all-red it is
        within = t - active * phase_s  # (T,)
        own = active[:, None] == np.asarray(PHASE_OF_ARM)[None, :]  # (T, 4)
        state = np.full((num_steps, NUM_ARMS), int(SignalState.STOP), np.int64)
        state[own & (within < self.green_s)[:, None]] = int(SignalState.GO)
        amber = own & ((within >= self.green_s) & (within < self.green_s + self.amber_s))[:, None]
        state[amber] = int(SignalState.CAUTION)
        return state

    def must_stop(self, num_steps: int, dt_s: float) -> np.ndarray:
        """(num_steps, NUM_ARMS) bool: red or amber."""
        return self.states(num_steps, dt_s) != int(SignalState.GO)


def sample_signal_plan(rng: np.random.Generator) -> SignalPlan:
    """Green 8-16 s per phase, amber 3 s, all-red 1 s, the cycle started anywhere."""
    plan = SignalPlan(green_s=float(rng.uniform(8.0, 16.0)))
    return dataclasses.replace(plan, offset_s=float(rng.uniform(0.0, plan.cycle_s)))


def green_on_arrival(plan: SignalPlan, route_name: str, arrival_s: float, rng: np.random.Generator) -> SignalPlan:
    """`plan` shifted so that the arm of `route_name` is green at simulation time `arrival_s`, at least 2 s
    into its green (an approaching driver has seen it turn) and 1 s before its end."""
    phase_s = plan.green_s + plan.amber_s + plan.all_red_s
    within = float(rng.uniform(2.0, plan.green_s - 1.0))
    cycle_at_arrival = PHASE_OF_ARM[arm_of_route(route_name)] * phase_s + within
    return dataclasses.replace(plan, offset_s=float((cycle_at_arrival - arrival_s) % plan.cycle_s))


def arm_of_route(name: str) -> int:
    """The arm a route of the intersection layout comes from (`arm<k>-...`)."""
    if not name.startswith("arm"):
        raise SpecError(f"signals: route {name!r} does not start at an arm of the signalised junction")
    return int(name[3:].split("-")[0])


def _approach_lane(k: int) -> tuple[str, str, int]:
    return (f"o{k}", f"ir{k}", 0)


def stop_arc_lengths_m(layout: RoadLayout, tables: RouteTables,
                       route_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A,) each agent's arm and (A,) the arc length of its stop line: the end of its route's first lane, the
    arm's approach."""
    arms, stop_s = [], []
    for r in route_index:
        spec = tables.routes[int(r)].spec
        k = arm_of_route(spec.name)
        if spec.lanes[0] != _approach_lane(k):
            raise SpecError(f"signals: route {spec.name!r} does not start on arm {k}'s approach lane")
        arms.append(k)
        stop_s.append(float(layout.network.get_lane(spec.lanes[0]).length))
    return np.array(arms, np.int64), np.array(stop_s)


def stop_lines_m(plan: SignalPlan, layout: RoadLayout, tables: RouteTables, route_index: np.ndarray,
                 num_steps: int, dt_s: float) -> np.ndarray:
    """(num_steps, A) the arc length where each agent must stop at each simulation step (inf: it may go):
    its stop line while its arm is red or amber."""
    arms, stop_s = stop_arc_lengths_m(layout, tables, route_index)
    red = plan.must_stop(num_steps, dt_s)[:, arms]  # (T, A)
    return np.where(red, stop_s[None, :], np.inf)


def traffic_lights(plan: SignalPlan, layout: RoadLayout, first_step: int, num_steps: int,
                   dt_s: float) -> TrafficLights:
    """The scene's signals over its recorded window (simulation steps first_step .. first_step + num_steps - 1):
    one per arm, on the arm's approach lane (its `RoadMap` polyline id), the stop point at the lane's end."""
    lane_ids, stop_points = _approach_signals(layout)
    state = plan.states(first_step + num_steps, dt_s)[first_step:]  # (T, 4)
    return TrafficLights(lane_id=lane_ids.copy(), state=state, stop_point_m=stop_points.copy())


@functools.cache
def _approach_signals(layout: RoadLayout) -> tuple[np.ndarray, np.ndarray]:
    """(4,) the `RoadMap` polyline id of each arm's approach lane and (4, 2) float32 its end, the stop point
    (a layout's own, found once per layout: the polyline whose ends lie on the lane's)."""
    road = layout.road_map
    lanes, points = [], []
    for k in range(NUM_ARMS):
        lane = layout.network.get_lane(_approach_lane(k))
        start = np.asarray(lane.position(0.0, 0.0), np.float64)
        end = np.asarray(lane.position(float(lane.length), 0.0), np.float64)
        fit = [float(np.hypot(*(road.polyline(p)[0] - start)) + np.hypot(*(road.polyline(p)[-1] - end)))
               for p in range(road.num_polylines)]
        lanes.append(int(road.polyline_id[int(np.argmin(fit))]))
        points.append(end)
    return np.array(lanes, np.int64), np.array(points, np.float32)
