"""Could any reactor have avoided the collision? Simple escapes against the influencer's fixed plan.

A scripted influencer follows its plan without reacting, so some plans run into the reactor
whatever it does. Before a collision is blamed on a reactor policy, the sweep asks whether an
escape existed: the reactor, from its state at "now", along its own route, either brakes to a stop
as hard as the tracking controller allows, holds its speed, or speeds up gently. Each escape is a
timed footprint checked against the influencer's plan at the same times (oriented boxes, no margin).
When every one of them is hit, the collision is called unavoidable: no reactor, learned or oracle,
could be expected to avoid it. The check is one-sided: an escape found proves the collision could be
avoided; none found is strong evidence, not proof (a swerve, or a stop then a start, is not tried).
Other agents are not part of the check (they react, the influencer's plan does not).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from m2i_sim.sim.controller import ControllerConfig
from m2i_sim.sim.scene import SimScene


@dataclasses.dataclass(frozen=True)
class Escape:
    """A constant acceleration along the route, its speed kept in [0, start speed + gain]."""

    name: str
    accel_mps2: float
    max_speed_gain_mps: float = 0.0


ESCAPES: tuple[Escape, ...] = (
    Escape("hard stop", -ControllerConfig().max_decel_mps2),  # the controller's hardest braking
    Escape("hold speed", 0.0),
    Escape("speed up", 2.0, max_speed_gain_mps=5.0),
)


@dataclasses.dataclass(frozen=True)
class EscapeCheck:
    """Which escapes hit the influencer's plan (in `ESCAPES` order)."""

    hits: tuple[bool, ...]

    @property
    def unavoidable(self) -> bool:
        return all(self.hits)

    @property
    def escape(self) -> str | None:
        """The first escape that stays clear of the influencer's plan (None: none does)."""
        return next((e.name for e, hit in zip(ESCAPES, self.hits) if not hit), None)


def check_escapes(scene: SimScene) -> EscapeCheck | None:
    """The escapes of `scene`'s reactor against its influencer's plan over the horizon; None when
    the reactor has no route to escape along (e.g. a logged agent of a real scene)."""
    route = scene.context.routes[scene.reactor]
    if route is None:
        return None
    history, r, i = scene.history, scene.reactor, scene.influencer
    now = history.num_steps - 1
    if not history.valid[r, now]:
        return None
    speed0 = float(np.hypot(history.vx_mps[r, now], history.vy_mps[r, now]))
    s0 = float(route.project(np.array([history.x_m[r, now], history.y_m[r, now]]))[0])
    dt = scene.dt_s
    times_s = dt * np.arange(1, scene.horizon_steps + 1)  # (T,) after now
    mid_s = times_s - 0.5 * dt  # (T,) the middle of each step
    length, width = scene.context.length_m, scene.context.width_m
    hits = []
    for escape in ESCAPES:
        top_mps = speed0 + escape.max_speed_gain_mps
        speed = np.clip(speed0 + escape.accel_mps2 * mid_s, 0.0, top_mps)  # (T,) over each step
        s = np.minimum(s0 + np.cumsum(speed * dt), route.length_m)  # (T,)
        x, y, heading = route.pose_at(s)
        hit = scene.influencer_plan.hits_box(times_s, length[i], width[i], np.stack([x, y], axis=-1), heading,
                                             length[r], width[r])  # (T,)
        hits.append(bool(hit.any()))
    return EscapeCheck(tuple(hits))
