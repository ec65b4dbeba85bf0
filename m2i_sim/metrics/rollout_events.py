"""Events derived from a rollout (not the simulator's own): the reactor's yields and resumes, and
its fallback plans. Each is (step, kind, text), for event logs, recordings and the command line.

Yield: after "now", the reactor yields from the first step its speed drops below `YIELD_SPEED_MPS`
while its centre is within `YIELD_RADIUS_M` of the influencer's scripted path, until its speed is
back above `RESUME_SPEED_MPS` ("resume").
Fallback: a learned reactor's mode choice (CLEAR_OF_PLANS) that drove a fallback plan (stop, hard
stop, hold speed) because no predicted mode stayed clear of the influencer's plan; "learned" when it
drives a predicted mode again.
"""

from __future__ import annotations

import numpy as np
import shapely

from m2i_sim.sim.types import Replan, Rollout

YIELD_SPEED_MPS = 1.0  # the reactor yields below this speed ...
RESUME_SPEED_MPS = 2.0  # ... and resumes above this one (hysteresis, so a crawl is one yield)
YIELD_RADIUS_M = 15.0  # ... while within this distance of the influencer's scripted path


def yield_events(result: Rollout) -> list[tuple[int, str, str]]:
    """(step, kind, text) for each yield and resume of the reactor (see the module docstring)."""
    r, tracks = result.reactor, result.tracks
    path = result.influencer_plan.xy_m
    line = shapely.LineString(path) if len(path) >= 2 else shapely.Point(path[0])
    distance = shapely.distance(shapely.points(tracks.x_m[r], tracks.y_m[r]), line)  # (T,)
    speed = np.hypot(tracks.vx_mps[r], tracks.vy_mps[r])
    out, yielding = [], False
    for step in range(result.current_index + 1, tracks.num_steps):
        if not tracks.valid[r, step]:
            continue
        if not yielding and speed[step] < YIELD_SPEED_MPS and distance[step] <= YIELD_RADIUS_M:
            yielding = True
            text = (f"{result.names[r]} slows below {YIELD_SPEED_MPS:g} m/s, "
                    f"{distance[step]:.1f} m from {result.names[result.influencer]}'s path")
            out.append((step, "yield", text))
        elif yielding and speed[step] > RESUME_SPEED_MPS:
            yielding = False
            out.append((step, "resume", f"{result.names[r]} moves on ({speed[step]:.1f} m/s)"))
    return out


FALLBACK_WORDS = {"stop": "brakes to a stop", "hard_stop": "brakes hard to a stop", "hold_speed": "holds its speed"}


def mode_choices(result: Rollout) -> list[Replan]:
    """The reactor's replans that chose between predicted modes and fallback plans (a learned
    policy's CLEAR_OF_PLANS; `debug["fallback"]` is the fallback's name, or None for a mode)."""
    return [replan for replan in result.replans if replan.agent == result.reactor and "fallback" in replan.debug]


def fallback_share(result: Rollout) -> float | None:
    """The share of the reactor's mode choices that drove a fallback plan instead of a predicted
    mode; None for a reactor whose policy makes no such choice."""
    choices = mode_choices(result)
    if not choices:
        return None
    return sum(replan.debug["fallback"] is not None for replan in choices) / len(choices)


def fallback_events(result: Rollout) -> list[tuple[int, str, str]]:
    """(step, kind, text): each reactor replan where a learned reactor turns to a fallback plan
    (`debug["fallback"]`: no predicted mode stayed clear of the influencer's plan), and where it
    drives a predicted mode again ("learned")."""
    out, last = [], None
    for replan in mode_choices(result):
        fallback = replan.debug["fallback"]
        if fallback != last:
            me = result.names[replan.agent]
            if fallback is None:
                out.append((replan.step, "learned", f"{me} drives its predicted mode again"))
            else:
                other = result.names[replan.influencer] if replan.influencer is not None else "the influencer"
                text = (f"no predicted mode of {me} stays clear of {other}'s plan: "
                        f"it {FALLBACK_WORDS.get(fallback, fallback)}")
                out.append((replan.step, "fallback", text))
            last = fallback
    return out
