"""Off-road and collisions on real maps: the logs' own rates, and the project's tests against Waymo's Sim
Agents (WOSAC) definitions.

For every scene of the WOMD files given (default: the shared test files), with the scene's logged tracks:
  - moving vehicles: vehicles whose logged positions span more than 2 m;
  - `offroad_log_moving`: the share of them off the road at some valid step, by the project's default test
    (`compliance.off_road` against `studies.drivable_area.womd_drivable_area`, 0.5 m^2 of the box allowed
    out), and `offroad_log_moving_wosac` by WOSAC's (`metrics.road_edges.off_road_wosac`: any corner past
    the nearest road edge);
  - `agreement`: the share of (object, scene) pairs, every object, on which the two off-road flags agree;
  - `collision_agreement`: the same for "collides with another object at some valid step", by the
    project's test (`compliance.overlaps`, sharp box corners) and WOSAC's
    (`metrics.wosac_interaction.rounded_box_collisions`, corners rounded); `collided_log` and
    `collided_log_wosac`: the shares of objects that collide by each.

    python benchmarks/bench_offroad.py [FILES...] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from m2i_sim.metrics.compliance import off_road, overlaps
from m2i_sim.metrics.road_edges import RoadEdges, off_road_wosac
from m2i_sim.metrics.wosac_interaction import rounded_box_collisions
from m2i_sim.scenario.types import AgentType, RoadType
from m2i_sim.scenario.womd import iter_womd
from m2i_sim.studies.drivable_area import womd_drivable_area

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
MOVING_SPAN_M = 2.0


def scene_flags(scene) -> dict:
    tracks = scene.tracks
    xy = np.stack([tracks.x_m, tracks.y_m], axis=-1)
    started = time.perf_counter()
    area = womd_drivable_area(scene.road)
    area_s = time.perf_counter() - started
    default = off_road(xy, tracks.heading_rad, tracks.length_m, tracks.width_m, tracks.valid, area).any(axis=1)
    edges = scene.road.polylines_of_type(RoadType.ROAD_EDGE)
    wosac = (off_road_wosac(xy, tracks.heading_rad, tracks.length_m, tracks.width_m, tracks.valid,
                            RoadEdges.from_polylines(edges)).any(axis=1) if edges else np.zeros_like(default))
    seen = np.where(tracks.valid[..., None], xy, np.nan)
    span = np.nanmax(seen, axis=1) - np.nanmin(seen, axis=1)
    moving = (tracks.agent_type == AgentType.VEHICLE) & (tracks.valid.sum(axis=1) > 1) & (np.hypot(*span.T) > MOVING_SPAN_M)
    collided = overlaps(xy, tracks.heading_rad, tracks.length_m, tracks.width_m, tracks.valid).any(axis=(1, 2))
    collided_wosac = rounded_box_collisions(xy, tracks.heading_rad, tracks.length_m.astype(np.float64),
                                            tracks.width_m.astype(np.float64), tracks.valid,
                                            range(len(default))).any(axis=1)
    return {"scenario_id": scene.scenario_id, "objects": int(len(default)), "moving_vehicles": int(moving.sum()),
            "off_road_moving": int(default[moving].sum()), "off_road_moving_wosac": int(wosac[moving].sum()),
            "agreeing_objects": int((default == wosac).sum()), "collided": int(collided.sum()),
            "collided_wosac": int(collided_wosac.sum()),
            "collision_agreeing_objects": int((collided == collided_wosac).sum()), "area_seconds": round(area_s, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path, default=sorted(SHARED.glob("*.tfrecord")))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    scenes = [scene_flags(scene) for path in args.files for scene in iter_womd(path)]
    moving = sum(s["moving_vehicles"] for s in scenes)
    objects = sum(s["objects"] for s in scenes)
    report = {"scenes": scenes, "num_scenes": len(scenes),
              "offroad_log_moving": sum(s["off_road_moving"] for s in scenes) / max(moving, 1),
              "offroad_log_moving_wosac": sum(s["off_road_moving_wosac"] for s in scenes) / max(moving, 1),
              "agreement": sum(s["agreeing_objects"] for s in scenes) / max(objects, 1),
              "collided_log": sum(s["collided"] for s in scenes) / max(objects, 1),
              "collided_log_wosac": sum(s["collided_wosac"] for s in scenes) / max(objects, 1),
              "collision_agreement": sum(s["collision_agreeing_objects"] for s in scenes) / max(objects, 1),
              "median_area_seconds": float(np.median([s["area_seconds"] for s in scenes])) if scenes else 0.0}
    for s in scenes:
        print(f"{s['scenario_id']}: {s['moving_vehicles']} moving vehicles, off-road {s['off_road_moving']} "
              f"(WOSAC {s['off_road_moving_wosac']}); flags agree on {s['agreeing_objects']} of {s['objects']} "
              f"objects; {s['collided']} objects collide (WOSAC {s['collided_wosac']}), flags agree on "
              f"{s['collision_agreeing_objects']}; area {s['area_seconds']} s")
    print(f"{len(scenes)} scenes: moving vehicles off-road {report['offroad_log_moving']:.3f} (WOSAC's definition "
          f"{report['offroad_log_moving_wosac']:.3f}); flags agree on {report['agreement']:.3f} of (object, scene) pairs; "
          f"objects colliding {report['collided_log']:.3f} (WOSAC {report['collided_log_wosac']:.3f}), collision flags "
          f"agree on {report['collision_agreement']:.3f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
