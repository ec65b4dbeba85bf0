"""rerun recordings of rollouts: one `log_*` function per kind of thing, a fixed entity tree.

Entity tree (`<variant>` is the label a rollout is passed under, `<name>` an agent's name, both
escaped with `rr.escape_entity_path_part`):

    world/map/lanes, lines, edges, crosswalks  the road; static, logged once
    world/<variant>/agents/<name>           each agent's oriented footprint (closed line strip), every
                                            step it is valid, labelled "<name> (<policy>)"
    world/<variant>/influencer/plan         the influencer's scripted plan (static): what it was told to do
    world/<variant>/influencer/driven       the path it has driven up to each step: what it did
    world/<variant>/reactor/driven          the same for the reactor
    world/<variant>/reactor/plan            the reactor's plan at each of its replans
    world/<variant>/reactor/modes           a learned reactor's predicted modes at each replan, labelled
                                            with their probabilities; the chosen one drawn thicker
    world/<variant>/plans/<name>            the plans of the other agents that replan
    world/<variant>/relation                TextDocument, at each reactor replan where it changes: its
                                            influencer, the predicted relation and its probabilities,
                                            what the plan was conditioned on
    metrics/<variant>/reactor_speed_mps     scalars: the reactor's speed,
    metrics/<variant>/gap_m                 the centre distance reactor - influencer,
    metrics/<variant>/ttc_s                 the pair's constant-velocity time to collision (steps where
                                            the boxes would meet within 5 s only)
    events/<variant>                        TextLog: collision, yield / resume, relation change,
                                            influencer change, the reactor's fallback plans
    overview/...                            a sweep's overview (more than MAX_OVERLAID variants, or an
                                            explicit `SweepOverview`): the fan of every variant's
                                            reactor coloured by the swept value, the response plots and
                                            the colour key; its own tree is in `viz.overview`

Time: one timeline, `step` (a sequence at 10 Hz: the index into the Rollout's arrays, 0 at the
scene's first history step, `current_index` at "now"). No wall-clock or log-tick timeline and no
automatic recording properties, so the same rollouts give the same data.

Yields, resumes and the reactor's fallback plans are events derived from the rollout
(`metrics.rollout_events`), not the simulator's; relation changes are derived here.

Determinism: rerun (0.41 to 0.47) cannot write byte-identical files for the same data: row and chunk ids are
TUIDs (nanoseconds since the epoch plus a random per-thread counter), the SetStoreInfo message
carries a fresh one, the Arrow metadata maps are serialised in hash-map order, and the blueprint
store gets a random store id and random view ids. What is fixed: the recording's application and
store id (`m2i_sim` and a hash of the content), every entity, timeline value and component value,
and the chunking (the batcher never flushes on a timer). `recording_content` reads that content
back for comparison.

The default blueprint, for up to `MAX_OVERLAID` variants (a rollout beside its oracle): map views
(all variants overlaid, then one tab per variant, zoomed on the agents), the three metrics over time
(each line in its reactor's map colour, named in the overlaid map's title: no legend over the curves) and
the events log. For a sweep: the overview tab first, then one map tab per variant (up to
`MAX_VARIANT_TABS`), titled with its swept values; each variant's metrics and events stay in the
entity tree (drag `metrics/<variant>` into a view to plot them). The file is written under a
temporary name and renamed, so a reader never sees half a recording.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import shapely

from m2i_sim.atomic_write import temporary_path
from m2i_sim.metrics.compliance import time_to_collision_s
from m2i_sim.metrics.rollout_events import fallback_events, yield_events
from m2i_sim.scenario.types import STATE_FIELDS, RelationLabel, RoadMap, RoadType, TrafficLights
from m2i_sim.sim.types import EventKind, Replan, Rollout
from m2i_sim.viz.entities import MAP_BACKGROUND, TIMELINE, closed_footprints, part, send_strips, variant_path
from m2i_sim.viz.overview import SweepOverview, log_overview, order_overview, overview_view

APPLICATION_ID = "m2i_sim"
METRICS = {"reactor_speed_mps": "speed m/s", "gap_m": "gap m", "ttc_s": "TTC s"}  # entity name: view title
TTC_HORIZON_S = 5.0

INFLUENCER_COLOUR = (230, 120, 30)
OTHER_COLOUR = (150, 150, 150)
REACTOR_COLOURS = ((40, 140, 230), (60, 190, 110), (180, 90, 220), (220, 60, 90), (40, 190, 190), (200, 180, 40))
REACTOR_COLOUR_NAMES = ("blue", "green", "purple", "red", "cyan", "yellow")  # in the time-series titles
MAX_OVERLAID = 4  # up to this many variants share one map; more get the overview (`viz.overview`) instead
MAX_VARIANT_TABS = 64  # a sweep's recording has a map tab for each of its first this many variants
MAP_STYLE = {RoadType.LANE_CENTER: ("lanes", (70, 70, 70), 0.05), RoadType.ROAD_LINE: ("lines", (120, 120, 120), 0.05),
             RoadType.ROAD_EDGE: ("edges", (200, 200, 200), 0.10), RoadType.CROSSWALK: ("crosswalks", (110, 110, 60), 0.08)}
# Draw order (higher on top): map, plans and modes, driven paths, footprints.
ORDER_MAP, ORDER_MODES, ORDER_PLAN, ORDER_DRIVEN, ORDER_AGENT = 10.0, 20.0, 22.0, 24.0, 30.0


def reactor_colour(index: int) -> tuple[int, int, int]:
    return REACTOR_COLOURS[index % len(REACTOR_COLOURS)]


# ------------------------------------------------------------------------------------------ blueprint
def _bounds(rollouts: Iterable[Rollout], margin_m: float = 10.0) -> rrb.VisualBounds2D | None:
    """The box around every valid agent position, plus a margin: the map view's initial zoom."""
    xs, ys = [], []
    for result in rollouts:
        xs.append(result.tracks.x_m[result.tracks.valid])
        ys.append(result.tracks.y_m[result.tracks.valid])
    x, y = (np.concatenate(xs), np.concatenate(ys)) if xs else (np.empty(0), np.empty(0))
    if x.size == 0:
        return None
    return rrb.VisualBounds2D(x_range=[float(x.min()) - margin_m, float(x.max()) + margin_m],
                              y_range=[float(y.min()) - margin_m, float(y.max()) + margin_m])


def colour_key(variants: list[str], colour_index: Mapping[str, int]) -> str:
    """Which variant is which colour, in words: "m2i blue, oracle green"."""
    return ", ".join(f"{v} {REACTOR_COLOUR_NAMES[colour_index[v] % len(REACTOR_COLOUR_NAMES)]}" for v in variants)


def series_views(variants: list[str], colour_index: Mapping[str, int]) -> list[rrb.TimeSeriesView]:
    """The reactor's speed, the gap and the TTC over time, one line per variant in its reactor's map
    colour (named on hover). No legend to cover the curves: the map's title names the colours."""
    return [rrb.TimeSeriesView(origin="metrics", contents=[f"metrics/{part(v)}/{metric}" for v in variants], name=title,
                               overrides={f"metrics/{part(v)}/{metric}": rr.SeriesLines(
                                   colors=[reactor_colour(colour_index[v])], names=[v]) for v in variants},
                               plot_legend=rrb.PlotLegend(visible=False))
            for metric, title in METRICS.items()]


def variant_map(variant: str, bounds: rrb.VisualBounds2D | None, title: str) -> rrb.Spatial2DView:
    """One variant's map (with the road), zoomed on the agents."""
    return rrb.Spatial2DView(origin="world", contents=["world/map/**", f"{variant_path(variant)}/**"], name=title,
                             visual_bounds=bounds, background=MAP_BACKGROUND)


def blueprint(variants: list[str], bounds: rrb.VisualBounds2D | None = None,
              overview: SweepOverview | None = None) -> rrb.Blueprint:
    """Without `overview`: map views on top (all variants overlaid, then one per variant when there
    are several), the metrics of all variants over time below, next to the events log. With it: the
    overview tab first (`viz.overview`), then one map tab per variant (the first `MAX_VARIANT_TABS`),
    titled with its swept values. One view per variant at most: the 0.47 viewer failed to load a
    recording whose blueprint held 26 tabs of 5 views each ("data source finished without loading a
    recording"), and loaded 53 tabs of one view."""
    colour_index = {v: k for k, v in enumerate(variants)}
    if overview is None:
        name = "map" if len(variants) < 2 else f"map: {colour_key(variants, colour_index)} (reactors and the lines below)"
        maps = [rrb.Spatial2DView(origin="world", name=name, visual_bounds=bounds, background=MAP_BACKGROUND)]
        if len(variants) > 1:
            maps += [variant_map(v, bounds, f"map: {v}") for v in variants]
        layout = rrb.Vertical(
            rrb.Tabs(*maps, active_tab=0),
            rrb.Horizontal(*series_views(variants, colour_index), rrb.TextLogView(origin="events", name="events"),
                           column_shares=[1, 1, 1, 2]),
            row_shares=[3, 1])
    else:
        titles = {v: overview.points[v].title if v in overview.points else v for v in variants}
        layout = rrb.Tabs(overview_view(overview, bounds),
                          *[variant_map(v, bounds, titles[v]) for v in variants[:MAX_VARIANT_TABS]], active_tab=0)
    return rrb.Blueprint(layout, rrb.TimePanel(timeline=TIMELINE, state="collapsed"), collapse_panels=True)


# ------------------------------------------------------------------------------------------ map
def log_map(rec: rr.RecordingStream, road: RoadMap) -> None:
    """The road's polylines by type, static."""
    for road_type, (name, colour, radius) in MAP_STYLE.items():
        lines = road.polylines_of_type(road_type)
        if lines:
            rec.log(f"world/map/{name}", rr.LineStrips2D([p[:, :2] for p in lines], colors=[colour], radii=radius,
                                                         draw_order=ORDER_MAP), static=True)


# WOMD lane-state codes -> colour: arrows and flashing states as their plain ones
SIGNAL_COLOURS = {1: (230, 40, 40), 4: (230, 40, 40), 7: (230, 40, 40),  # stop (arrow, plain, flashing)
                  2: (240, 180, 20), 5: (240, 180, 20), 8: (240, 180, 20),  # caution
                  3: (40, 200, 80), 6: (40, 200, 80)}  # go
SIGNAL_UNKNOWN_COLOUR = (110, 110, 110)


def log_signals(rec: rr.RecordingStream, lights: TrafficLights | None, num_steps: int) -> None:
    """Each traffic signal's stop point in its state's colour at every step 0 .. num_steps - 1 (a step past the
    last known state repeats it); nothing for a scene without signals."""
    if lights is None or not len(lights.lane_id):
        return
    steps = np.arange(num_steps)
    states = lights.state[np.minimum(steps, lights.state.shape[0] - 1)]  # (T, S)
    count = len(lights.lane_id)
    colours = [SIGNAL_COLOURS.get(int(code), SIGNAL_UNKNOWN_COLOUR) for code in states.reshape(-1)]
    columns = rr.Points2D.columns(positions=np.tile(lights.stop_point_m.astype(np.float32), (num_steps, 1)),
                                  colors=colours, radii=[0.9] * (num_steps * count)).partition([count] * num_steps)
    rec.send_columns("world/map/signals", indexes=[rr.TimeColumn(TIMELINE, sequence=steps)], columns=columns)


# ------------------------------------------------------------------------------------------ agents
def _role_colour(result: Rollout, agent: int, index: int) -> tuple[int, int, int]:
    if agent == result.influencer:
        return INFLUENCER_COLOUR
    return reactor_colour(index) if agent == result.reactor else OTHER_COLOUR


def log_agents(rec: rr.RecordingStream, result: Rollout, variant: str, index: int = 0) -> None:
    """Every agent's oriented footprint at every step it is valid."""
    base = variant_path(variant)
    closed = closed_footprints(result)  # (A, T, 5, 2)
    for agent in range(result.tracks.num_agents):
        steps = np.flatnonzero(result.tracks.valid[agent])
        send_strips(rec, f"{base}/agents/{part(result.names[agent])}", steps, list(closed[agent, steps]),
                    _role_colour(result, agent, index), 0.12, ORDER_AGENT,
                    label=f"{result.names[agent]} ({result.policies[agent]})")


def log_influencer_plan(rec: rr.RecordingStream, result: Rollout, variant: str) -> None:
    """The influencer's scripted plan, static (each variant has its own)."""
    rec.log(f"{variant_path(variant)}/influencer/plan",
            rr.LineStrips2D([result.influencer_plan.xy_m], colors=[(*INFLUENCER_COLOUR, 110)], radii=0.15,
                            draw_order=ORDER_PLAN), static=True)


def log_driven(rec: rr.RecordingStream, result: Rollout, variant: str, index: int = 0) -> None:
    """The influencer's and the reactor's driven paths so far, at every step after "now"."""
    base = variant_path(variant)
    for role, agent, colour in (("influencer", result.influencer, INFLUENCER_COLOUR),
                                ("reactor", result.reactor, reactor_colour(index))):
        xy = np.stack([result.tracks.x_m[agent], result.tracks.y_m[agent]], axis=-1)  # (T, 2)
        valid = result.tracks.valid[agent]
        steps = [s for s in range(result.current_index, result.tracks.num_steps) if valid[:s + 1].sum() >= 2]
        send_strips(rec, f"{base}/{role}/driven", np.array(steps, dtype=np.int64),
                    [xy[:s + 1][valid[:s + 1]] for s in steps], colour, 0.1, ORDER_DRIVEN)


# ------------------------------------------------------------------------------------------ replans
def relation_key(result: Rollout, replan: Replan) -> tuple[Any, ...]:
    """What the reactor's relation is at a replan: (influencer, predicted label or None, conditioned_on)."""
    log_probs = replan.debug.get("relation_log_probs")
    label = None if log_probs is None else RelationLabel(int(np.argmax(log_probs)))
    return replan.influencer, label, replan.debug.get("conditioned_on", "-")


def relation_text(result: Rollout, replan: Replan, *, detail: bool = True) -> str:
    """The reactor's relation at a replan, in words (markdown when `detail`)."""
    name = result.names
    me = name[replan.agent]
    influencer, label, conditioned = relation_key(result, replan)
    parts = [f"influencer: {name[influencer]}" if influencer is not None else "influencer: none"]
    if label is not None and influencer is not None:
        other = name[influencer]
        words = {RelationLabel.FIRST_INFLUENCES: f"{me} passes {other}",
                 RelationLabel.SECOND_INFLUENCES: f"{me} yields to {other}",
                 RelationLabel.NONE: f"no relation between {me} and {other}"}
        p = np.exp(np.asarray(replan.debug["relation_log_probs"], dtype=float))
        p = p / p.sum()
        text = f"predicted: {words[label]} ({p[int(label)]:.2f})"
        if detail:
            text += f"; pass {p[0]:.2f}, yield {p[1]:.2f}, none {p[2]:.2f}"
        parts.append(text)
    if conditioned != "-":
        parts.append(f"conditioned on {name[conditioned]}'s plan" if conditioned is not None
                     else "marginal (not conditioned)")
    if not detail:
        return "; ".join(parts)
    return f"**{me}**\n\n" + "\n".join(f"- {p}" for p in parts)


def _future(result: Rollout, replan: Replan) -> np.ndarray:
    """(P, 2) the part of a replan's plan from its replan time on (all of it if that is under 2 points)."""
    future = replan.plan.xy_m[replan.plan.t_s >= result.t_s[replan.step] - 1e-9]
    return future if len(future) >= 2 else replan.plan.xy_m


def log_replans(rec: rr.RecordingStream, result: Rollout, variant: str, index: int = 0) -> None:
    """Each replanning agent's plan; the reactor's modes and relation at each of its replans."""
    base = variant_path(variant)
    others: dict[int, list[Replan]] = {}
    for replan in result.replans:
        if replan.agent not in (result.influencer, result.reactor):
            others.setdefault(replan.agent, []).append(replan)
    for agent, replans in others.items():
        send_strips(rec, f"{base}/plans/{part(result.names[agent])}", np.array([p.step for p in replans]),
                    [_future(result, p) for p in replans], (*OTHER_COLOUR, 160), 0.06, ORDER_PLAN)
    colour, last_text = reactor_colour(index), None
    for replan in result.replans:  # the relation document is logged when it changes
        if replan.agent != result.reactor:
            continue
        rec.set_time(TIMELINE, sequence=replan.step)
        plan_xy = _future(result, replan)
        rec.log(f"{base}/reactor/plan", rr.LineStrips2D([plan_xy], colors=[(*colour, 200)], radii=0.1,
                                                          draw_order=ORDER_PLAN))
        modes = replan.debug.get("modes_xy_m")
        if modes is not None:
            log_modes(rec, f"{base}/reactor/modes", np.asarray(modes), np.asarray(replan.debug["mode_log_probs"]),
                      replan.debug.get("chosen"), colour)
        text = relation_text(result, replan)
        if text != last_text:
            rec.log(f"{base}/relation", rr.TextDocument(text, media_type="text/markdown"))
            last_text = text


def log_modes(rec: rr.RecordingStream, path: str, modes_xy_m: np.ndarray, log_probs: np.ndarray,
              chosen: int | None, colour: tuple[int, int, int]) -> None:
    """N predicted modes (N, T, 2) labelled with their probabilities (exp of `log_probs`, (N,))."""
    p = np.exp(log_probs.astype(float))
    chosen = -1 if chosen is None else int(chosen)
    rec.log(path, rr.LineStrips2D(list(modes_xy_m), colors=[(*colour, 230 if k == chosen else 90) for k in range(len(p))],
                                  radii=[0.09 if k == chosen else 0.04 for k in range(len(p))],
                                  labels=[f"p={v:.2f}" + (" (chosen)" if k == chosen else "") for k, v in enumerate(p)],
                                  draw_order=ORDER_MODES))


# ------------------------------------------------------------------------------------------ metrics
def pair_metrics(result: Rollout) -> dict[str, np.ndarray]:
    """(T,) per step: the reactor's speed, the centre gap and the pair's TTC (NaN where undefined)."""
    r, i, t = result.reactor, result.influencer, result.tracks
    both = t.valid[r] & t.valid[i]
    speed = np.where(t.valid[r], np.hypot(t.vx_mps[r], t.vy_mps[r]), np.nan)
    gap = np.where(both, np.hypot(t.x_m[r] - t.x_m[i], t.y_m[r] - t.y_m[i]), np.nan)
    pair = [i, r]
    ttc = time_to_collision_s(t.xy_m[pair], t.heading_rad[pair], t.velocity_mps[pair], t.length_m[pair],
                              t.width_m[pair], t.valid[pair], horizon_s=TTC_HORIZON_S)[0, 1]  # (T,)
    return {"reactor_speed_mps": speed, "gap_m": gap, "ttc_s": np.where(np.isfinite(ttc), ttc, np.nan)}


def log_metrics(rec: rr.RecordingStream, result: Rollout, variant: str) -> None:
    """The pair's metrics as scalars over time (steps where a value is undefined are left out)."""
    for metric, values in pair_metrics(result).items():
        steps = np.flatnonzero(np.isfinite(values))
        if steps.size:
            rec.send_columns(f"metrics/{part(variant)}/{metric}", indexes=[rr.TimeColumn(TIMELINE, sequence=steps)],
                             columns=rr.Scalars.columns(scalars=values[steps]))


# ------------------------------------------------------------------------------------------ events
def relation_events(result: Rollout) -> list[tuple[int, str, str]]:
    """(step, kind, text): the reactor's relation at its first replan, then each change of it."""
    out, last = [], None
    for replan in result.replans:
        if replan.agent != result.reactor:
            continue
        key = relation_key(result, replan)
        if key != last:
            out.append((replan.step, "relation" if last is None else "relation_change",
                        relation_text(result, replan, detail=False)))
            last = key
    return out


LEVELS = {EventKind.COLLISION.value: rr.TextLogLevel.ERROR, EventKind.INFLUENCER_CHANGE.value: rr.TextLogLevel.WARN,
          "relation_change": rr.TextLogLevel.WARN, "yield": rr.TextLogLevel.INFO, "resume": rr.TextLogLevel.INFO,
          "relation": rr.TextLogLevel.INFO, "scene": rr.TextLogLevel.INFO, "fallback": rr.TextLogLevel.WARN,
          "learned": rr.TextLogLevel.INFO}


def events_of(result: Rollout) -> list[tuple[int, str, str]]:
    """All events of a rollout as (step, kind, text), in time order (the simulator's first at a step)."""
    r, i = result.reactor, result.influencer
    text = (f"{result.scene_name}: {result.names[i]} (influencer, {result.policies[i]}) "
            f"-> {result.names[r]} (reactor, {result.policies[r]})")
    scene = (result.current_index, "scene", text)
    simulated = [(e.step, e.kind.value, e.text) for e in result.events]
    derived = relation_events(result) + fallback_events(result) + yield_events(result)
    return [scene] + sorted(simulated + derived, key=lambda e: e[0])  # stable: the simulator's first


def log_events(rec: rr.RecordingStream, result: Rollout, variant: str) -> None:
    """The events as a text log, one entity per variant."""
    for step, kind, text in events_of(result):
        rec.set_time(TIMELINE, sequence=step)
        rec.log(f"events/{part(variant)}", rr.TextLog(f"[{kind}] {text}", level=LEVELS.get(kind, rr.TextLogLevel.INFO)))


# ------------------------------------------------------------------------------------------ rollouts
def log_rollout(rec: rr.RecordingStream, result: Rollout, variant: str, index: int = 0) -> None:
    """Everything of one rollout under its variant's part of the tree (`index` picks its colour)."""
    log_influencer_plan(rec, result, variant)
    log_agents(rec, result, variant, index)
    log_driven(rec, result, variant, index)
    log_replans(rec, result, variant, index)
    log_metrics(rec, result, variant)
    log_events(rec, result, variant)


def recording_id(rollouts: Mapping[str, Rollout]) -> str:
    """A store id from the content: the same rollouts share it, different ones do not (so the viewer
    never merges two different recordings into one)."""
    digest = hashlib.sha256()
    for variant, result in rollouts.items():
        digest.update(f"{variant}\0{result.scene_name}\0{result.names}\0{result.policies}\0".encode())
        states = [getattr(result.tracks, name) for name in STATE_FIELDS]
        for array in (*states, result.influencer_plan.x_m, result.influencer_plan.y_m):
            digest.update(np.ascontiguousarray(array).tobytes())
        digest.update(f"{len(result.replans)}\0{[(e.step, e.text) for e in result.events]}".encode())
    name = next(iter(rollouts.values())).scene_name if rollouts else "empty"
    return f"{name}-{digest.hexdigest()[:16]}"


def write_recording(path: str | Path, road: RoadMap, rollouts: Mapping[str, Rollout],
                    application: str = APPLICATION_ID, overview: SweepOverview | None = None,
                    traffic_lights: TrafficLights | None = None) -> Path:
    """Write rollouts (variant label -> Rollout) of one scene to an .rrd file, atomically, readable
    like the other outputs (the process's umask, not a private temporary file's 0600). `overview`:
    where each variant sits in a sweep (`viz.overview.sweep_overview`); without one, more than
    `MAX_OVERLAID` variants get an overview in recording order. `traffic_lights`: the scene's signals by
    scene step (`SceneContext.traffic_lights`), drawn at their stop points in their states' colours."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if overview is not None:
        overview = overview.restricted(list(rollouts))
    elif len(rollouts) > MAX_OVERLAID:
        overview = order_overview(list(rollouts))
    rec = rr.RecordingStream(application, recording_id=recording_id(rollouts), send_properties=False,
                             batcher_config=rr.ChunkBatcherConfig.NEVER())
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    tmp = temporary_path(path)  # rerun creates it, like open(): mode 0666 less the umask
    try:
        rec.save(str(tmp), default_blueprint=blueprint(list(rollouts), _bounds(rollouts.values()), overview))
        if rollouts:
            rec.send_recording_name(next(iter(rollouts.values())).scene_name)
        log_map(rec, road)
        if rollouts:
            log_signals(rec, traffic_lights, max(r.tracks.num_steps for r in rollouts.values()))
        for index, (variant, result) in enumerate(rollouts.items()):
            log_rollout(rec, result, variant, index)
        if overview is not None:
            log_overview(rec, rollouts, overview)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


# ------------------------------------------------------------------------------------------ reading back
def recording_content(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """The recording store of an .rrd as {entity path: rows}, without row ids: each row a dict of
    its timeline values and component values, static rows first, then in `step` order. Two
    recordings of the same rollouts give equal results (the files themselves differ, see above)."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict[str, Any]]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        keep = [name for name in batch.schema.names if name != "rerun.controls.RowId"]
        for row in batch.select(keep).to_pylist():
            rows.setdefault(chunk.entity_path, []).append(row)
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda row: (TIMELINE in row, row.get(TIMELINE) or 0))
    return dict(sorted(rows.items()))
