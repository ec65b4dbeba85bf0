"""rerun recordings of rollouts: one `log_*` function per kind of thing, a fixed entity tree.

    world/map/lanes, world/map/edges             the road, logged once as static
    world/<variant>/agents/<name>                 each agent's oriented footprint (closed line strip)
    world/<variant>/influencer_plan               the influencer's scripted plan (static)
    world/<variant>/plans/<name>                  each replan's plan (the reactor's chosen mode)
    world/<variant>/modes/<name>                  a learned reactor's predicted modes at each replan
    metrics/<variant>/reactor_speed_mps, gap_m   scalars over time
    events/<variant>                              collisions and influencer changes as a text log

One timeline, `step` (10 Hz, 0 at the scene's first history step); no wall-clock time, so the
same rollout gives the same file. The file is written under a temporary name and renamed.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from m2i_sim.scenario.geometry import box_corners
from m2i_sim.scenario.types import RoadMap, RoadType
from m2i_sim.sim.types import Rollout

TIMELINE = "step"
ROLE_COLOURS = {"influencer": (230, 120, 30), "reactor": (40, 140, 230), "other": (150, 150, 150)}


def blueprint(variants: list[str]) -> rrb.Blueprint:
    """Map view on top, reactor speed and gap over time, and the events log."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Spatial2DView(origin="world", name="map"),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="metrics", name="metrics"),
                rrb.TextLogView(origin="events", name="events"),
            ),
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )


def log_map(rec: rr.RecordingStream, road: RoadMap) -> None:
    lanes = road.polylines_of_type(RoadType.LANE_CENTER)
    edges = road.polylines_of_type(RoadType.ROAD_EDGE)
    rec.log("world/map/lanes", rr.LineStrips2D([p[:, :2] for p in lanes], colors=[(70, 70, 70)], radii=0.05),
            static=True)
    if edges:
        rec.log("world/map/edges", rr.LineStrips2D([p[:, :2] for p in edges], colors=[(200, 200, 200)], radii=0.1),
                static=True)


def _role(result: Rollout, agent: int) -> str:
    return "influencer" if agent == result.influencer else "reactor" if agent == result.reactor else "other"


def log_rollout(rec: rr.RecordingStream, result: Rollout, variant: str) -> None:
    base = f"world/{variant}"
    rec.log(f"{base}/influencer_plan", rr.LineStrips2D([result.influencer_plan.xy_m], colors=[(230, 120, 30, 90)],
                                                        radii=0.15), static=True)
    corners = box_corners(result.x_m, result.y_m, result.heading_rad, result.length_m[:, None],
                          result.width_m[:, None])  # (A, T, 4, 2)
    replans_at: dict[int, list] = {}
    for replan in result.replans:
        replans_at.setdefault(replan.step, []).append(replan)
    events_at: dict[int, list] = {}
    for event in result.events:
        events_at.setdefault(event.step, []).append(event)
    speed = np.hypot(result.vx_mps, result.vy_mps)
    gap = np.hypot(result.x_m[result.reactor] - result.x_m[result.influencer],
                   result.y_m[result.reactor] - result.y_m[result.influencer])
    for step in range(result.num_steps):
        rec.set_time(TIMELINE, sequence=step)
        for agent in range(result.num_agents):
            if not result.valid[agent, step]:
                continue
            box = corners[agent, step]
            rec.log(f"{base}/agents/{result.names[agent]}",
                    rr.LineStrips2D([np.concatenate([box, box[:1]])], colors=[ROLE_COLOURS[_role(result, agent)]],
                                    radii=0.12, labels=[f"{result.names[agent]} ({result.policies[agent]})"]))
        for replan in replans_at.get(step, []):
            if replan.agent == result.influencer:
                continue
            name = result.names[replan.agent]
            rec.log(f"{base}/plans/{name}", rr.LineStrips2D([replan.plan.xy_m[:81]], colors=[(40, 200, 120)],
                                                              radii=0.08))
            modes = replan.debug.get("modes_xy_m")
            if modes is not None:
                scores = np.exp(np.asarray(replan.debug["mode_log_probs"]))
                rec.log(f"{base}/modes/{name}", rr.LineStrips2D(list(modes), radii=0.04, colors=[(120, 120, 255, 120)],
                                                                  labels=[f"p={p:.2f}" for p in scores]))
        for event in events_at.get(step, []):
            rec.log(f"events/{variant}", rr.TextLog(f"[{event.kind.value}] {event.text}", level=rr.TextLogLevel.WARN))
        rec.log(f"metrics/{variant}/reactor_speed_mps", rr.Scalars(float(speed[result.reactor, step])))
        rec.log(f"metrics/{variant}/gap_m", rr.Scalars(float(gap[step])))


def write_recording(path: str | Path, road: RoadMap, rollouts: Mapping[str, Rollout], application: str = "m2i_sim") -> Path:
    """Write rollouts (variant label -> Rollout) of one scene to an .rrd file, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    name = next(iter(rollouts.values())).scene_name if rollouts else "scene"
    rec = rr.RecordingStream(application, recording_id=f"{application}-{name}", send_properties=False)
    rec.set_log_time_enabled(False)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.close(fd)
    try:
        rec.save(tmp, default_blueprint=blueprint(list(rollouts)))
        log_map(rec, road)
        for variant, result in rollouts.items():
            log_rollout(rec, result, variant)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
