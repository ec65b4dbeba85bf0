"""rerun recordings of rollouts, read back with `rerun.chunk.RrdReader`: the fixed entity tree, one
`step` timeline with a frame per simulation step, the static map, a learned reactor's modes and
relation, derived events, and equal content for the same rollouts."""

from __future__ import annotations

import dataclasses
import math
import os
import types
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from m2i_sim.cli import main
from m2i_sim.errors import SpecError
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.viz import overview as overview_module
from m2i_sim.viz import recording
from m2i_sim.metrics.rollout_events import fallback_events, yield_events
from m2i_sim.viz.overview import (SweepOverview, SweepPoint, colour_key_image, driven_since_now_m, order_overview,
                                  pair_response, response_images, scale_colour, sweep_overview)
from m2i_sim.viz.recording import MAX_OVERLAID, events_of, part, recording_content, write_recording
from m2i_sim.viz.viewer import BIND, viewer_command

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
HORIZON = 20


@pytest.fixture(scope="module")
def left_turn():
    return load_spec(SCENARIOS / "unprotected_left.toml")


@pytest.fixture(scope="module")
def runs(left_turn):
    """Two variants of the left turn: a constant-velocity and an oracle reactor, 20 steps."""
    config = RolloutConfig(horizon_steps=HORIZON)
    return {kind.value: rollout(left_turn, make_policies(left_turn, kind), config)
            for kind in (PolicyKind.CV, PolicyKind.ORACLE)}


@pytest.fixture(scope="module")
def m2i_run(left_turn):
    predictor = M2IPredictor.from_checkpoints()
    return rollout(left_turn, make_policies(left_turn, PolicyKind.M2I, predictor=predictor),
                   RolloutConfig(horizon_steps=HORIZON))


def _chunks(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def test_entity_tree_timeline_and_static_map(tmp_path, left_turn, runs):
    path = write_recording(tmp_path / "left.rrd", left_turn.context.road, runs)
    chunks = _chunks(path)
    content = recording_content(path)
    num_steps = left_turn.history.num_steps + HORIZON
    for variant, result in runs.items():
        assert result.tracks.num_steps == num_steps
        base = f"/world/{variant}"
        expected = [f"{base}/agents/{name}" for name in result.names] + [
            f"{base}/influencer/plan", f"{base}/influencer/driven", f"{base}/reactor/driven",
            f"{base}/reactor/plan", f"{base}/relation", f"/metrics/{variant}/reactor_speed_mps",
            f"/metrics/{variant}/gap_m", f"/events/{variant}"]
        assert set(expected) <= set(chunks), set(expected) - set(chunks)
        for name in result.names:  # a footprint at every step, on the step timeline
            rows = content[f"{base}/agents/{name}"]
            assert [row["step"] for row in rows] == list(range(num_steps))
            assert all(len(row["LineStrips2D:strips"][0]) == 5 for row in rows)  # a closed box
        assert [row["step"] for row in content[f"/metrics/{variant}/reactor_speed_mps"]] == list(range(num_steps))
        driven = content[f"{base}/reactor/driven"]
        assert [row["step"] for row in driven] == list(range(result.current_index, num_steps))
        assert all(chunk.is_static for chunk in chunks[f"{base}/influencer/plan"])
        speeds = [row["Scalars:scalars"][0] for row in content[f"/metrics/{variant}/reactor_speed_mps"]]
        np.testing.assert_allclose(speeds, np.hypot(result.tracks.vx_mps[result.reactor], result.tracks.vy_mps[result.reactor]),
                                   rtol=1e-6)
    for entity in ("/world/map/lanes", "/world/map/edges"):
        assert chunks[entity] and all(chunk.is_static for chunk in chunks[entity])
        assert len(content[entity]) == 1  # logged once
    timelines = {name for entity_chunks in chunks.values() for chunk in entity_chunks for name in chunk.timeline_names}
    assert timelines == {"step"}  # no wall-clock or log-tick timeline
    temporal = [e for e, cs in chunks.items() if not e.startswith(("/world/map", "/__properties"))
                and not e.endswith("/influencer/plan")]
    assert all(not chunk.is_static for entity in temporal for chunk in chunks[entity])
    reader = RrdReader(path)
    assert [store.application_id for store in reader.recordings()] == ["m2i_sim"]
    assert len(reader.blueprints()) == 1  # the default blueprint travels in the file
    assert not any(name.startswith("/overview") for name in chunks)  # two variants share one map: no overview
    assert [p.name for p in tmp_path.iterdir()] == ["left.rrd"]  # no temporary file left beside it


def test_the_recording_is_written_with_the_umask_like_the_other_outputs(tmp_path, left_turn, runs):
    previous = os.umask(0o022)
    try:
        path = write_recording(tmp_path / "mode.rrd", left_turn.context.road, {"cv": runs["cv"]})
    finally:
        os.umask(previous)
    assert path.stat().st_mode & 0o777 == 0o644


def test_m2i_reactor_logs_modes_with_scores_and_relation(tmp_path, left_turn, m2i_run):
    path = write_recording(tmp_path / "m2i.rrd", left_turn.context.road, {"m2i": m2i_run})
    content = recording_content(path)
    reactor_replans = [r for r in m2i_run.replans if r.agent == m2i_run.reactor]
    modes = content["/world/m2i/reactor/modes"]
    assert [row["step"] for row in modes] == [r.step for r in reactor_replans]
    for row, replan in zip(modes, reactor_replans):
        n = len(replan.debug["mode_log_probs"])
        assert len(row["LineStrips2D:strips"]) == n and len(row["LineStrips2D:strips"][0]) == 80
        scores = [float(label.split("=")[1].split()[0]) for label in row["LineStrips2D:labels"]]
        np.testing.assert_allclose(scores, np.exp(replan.debug["mode_log_probs"]), atol=0.006)
        assert sum("(chosen)" in label for label in row["LineStrips2D:labels"]) == 1
    relation = content["/world/m2i/relation"]
    assert relation[0]["step"] == reactor_replans[0].step
    assert "influencer: oncoming" in relation[0]["TextDocument:text"][0]
    assert "predicted:" in relation[0]["TextDocument:text"][0]
    events = [row["TextLog:text"][0] for row in content["/events/m2i"]]
    assert events[0].startswith("[scene] unprotected-left")
    assert any(text.startswith("[relation] influencer: oncoming; predicted:") for text in events)


def test_same_rollouts_give_the_same_content(tmp_path, left_turn, runs):
    a = write_recording(tmp_path / "a.rrd", left_turn.context.road, runs)
    b = write_recording(tmp_path / "b.rrd", left_turn.context.road, runs)
    assert recording_content(a) == recording_content(b)
    ids = [RrdReader(p).recordings()[0].recording_id for p in (a, b)]
    assert ids[0] == ids[1]
    chunk_shapes = [[(c.entity_path, c.num_rows) for c in RrdReader(p).stream().to_chunks()] for p in (a, b)]
    assert chunk_shapes[0] == chunk_shapes[1]  # the batcher never flushes on a timer
    other = write_recording(tmp_path / "c.rrd", left_turn.context.road, {"cv": runs["cv"]})
    assert RrdReader(other).recordings()[0].recording_id != ids[0]  # different content, different store
    assert recording_content(other) != recording_content(a)


def test_ttc_is_logged_where_the_pair_is_on_a_collision_course(tmp_path):
    scene = load_spec(SCENARIOS / "four_way_crossing.toml")
    result = rollout(scene, make_policies(scene, PolicyKind.CV), RolloutConfig(horizon_steps=10))
    content = recording_content(write_recording(tmp_path / "x.rrd", scene.context.road, {"cv": result}))
    ttc = content["/metrics/cv/ttc_s"]
    assert ttc and all(0 <= row["Scalars:scalars"][0] <= recording.TTC_HORIZON_S for row in ttc)


def _with_states(result, **states):
    """The rollout with some of its tracks' state arrays replaced."""
    return dataclasses.replace(result, tracks=dataclasses.replace(result.tracks, **states))


def test_yield_and_resume_events(runs):
    result = runs["cv"]
    r, ci = result.reactor, result.current_index
    vx, vy = result.tracks.vx_mps.copy(), result.tracks.vy_mps.copy()
    vx[r, ci + 3:ci + 8] = vy[r, ci + 3:ci + 8] = 0.0  # stops for five steps, then drives on
    stopped = _with_states(result, vx_mps=vx, vy_mps=vy)
    events = yield_events(stopped)
    assert [(step, kind) for step, kind, _ in events] == [(ci + 3, "yield"), (ci + 8, "resume")]
    assert "from oncoming's path" in events[0][2]
    far = _with_states(stopped, x_m=result.tracks.x_m + np.where(np.arange(result.tracks.num_agents) == r, 500.0, 0.0)[:, None])
    assert yield_events(far) == []  # stopping far from the influencer's path is not yielding
    assert yield_events(result) == []


def test_fallback_events(m2i_run):
    reactor_replans = [i for i, rp in enumerate(m2i_run.replans) if rp.agent == m2i_run.reactor]
    assert len(reactor_replans) >= 3
    assert fallback_events(m2i_run) == []  # every replan of this short run drives a predicted mode
    marked = list(m2i_run.replans)
    for i, fallback in zip(reactor_replans[1:3], ("stop", "stop")):
        marked[i] = dataclasses.replace(marked[i], debug={**marked[i].debug, "fallback": fallback})
    marked_run = dataclasses.replace(m2i_run, replans=tuple(marked))
    events = fallback_events(marked_run)
    steps = [m2i_run.replans[i].step for i in reactor_replans]
    assert [(step, kind) for step, kind, _ in events] == [(steps[1], "fallback"), (steps[3], "learned")]
    assert events[0][2] == "no predicted mode of left-turner stays clear of oncoming's plan: it brakes to a stop"
    assert (steps[1], "fallback", events[0][2]) in events_of(marked_run)


def test_odd_variant_labels_are_escaped(tmp_path, left_turn, runs):
    label = "speed x0.8 / late"
    content = recording_content(write_recording(tmp_path / "odd.rrd", left_turn.context.road, {label: runs["cv"]}))
    assert f"/world/{part(label)}/agents/oncoming" in content
    assert f"/events/{part(label)}" in content


def test_a_failed_write_leaves_nothing(tmp_path, left_turn, runs, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(recording, "log_events", broken)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_recording(tmp_path / "broken.rrd", left_turn.context.road, runs)
    assert list(tmp_path.iterdir()) == []


def test_view_command_binds_to_localhost_and_reports_a_missing_file(tmp_path, capsys):
    for web in (False, True):
        command = viewer_command(tmp_path / "x.rrd", web=web, port=9999, web_port=9998)
        assert command[command.index("--bind") + 1] == BIND == "127.0.0.1"
        assert ("--web-viewer" in command) is web
    assert main(["view", str(tmp_path / "missing.rrd")]) == 2
    assert "no such recording" in capsys.readouterr().err


def _sweep_of(runs, n: int) -> dict:
    """n variants (cv and oracle rollouts in turn) and their oracle references."""
    out = {}
    for k in range(n):
        out[f"v{k}"] = runs["cv" if k % 2 else "oracle"]
        out[f"v{k}-oracle"] = runs["oracle"]
    return out


def test_a_sweep_overview_colours_every_variant_by_its_swept_value(tmp_path, left_turn, runs):
    sweep = _sweep_of(runs, 3)
    delays = {"v0": -1.0, "v1": 0.5, "v2": 2.0}
    points = {}
    for v, d in delays.items():
        points[v] = SweepPoint(d, "cv", f"{v}: delay {d:g}")
        points[f"{v}-oracle"] = SweepPoint(d, "oracle", f"{v}: delay {d:g}, oracle", reference=True)
    overview = SweepOverview("delay (s)", points)
    content = recording_content(write_recording(tmp_path / "sweep.rrd", left_turn.context.road, sweep, overview=overview))
    fan = [e for e in content if e.startswith("/overview/reactor/")]
    assert sorted(fan) == ["/overview/reactor/v0", "/overview/reactor/v1", "/overview/reactor/v2"]  # no references
    colours = [content[f"/overview/reactor/{v}"][0]["LineStrips2D:colors"][0] for v in delays]
    assert colours[0] != colours[1] != colours[2]
    rgba = [((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255) for c in colours]
    assert rgba[0] == scale_colour(-1.0, -1.0, 2.0) and rgba[2] == scale_colour(2.0, -1.0, 2.0)
    assert rgba[0][2] > rgba[0][0] and rgba[2][0] > rgba[2][2]  # smallest delay blue, largest red
    result = sweep["v1"]
    progress = content["/overview/progress/v1"]
    assert [row["step"] for row in progress] == list(range(result.current_index, result.tracks.num_steps))
    np.testing.assert_allclose([row["Scalars:scalars"][0] for row in progress], driven_since_now_m(result), rtol=1e-6)
    assert progress[0]["Scalars:scalars"][0] == 0.0 and np.all(np.diff(driven_since_now_m(result)) >= 0)
    for entity in ("/overview/response/pet_s", "/overview/response/min_gap_m", "/overview/colour_key",
                   "/overview/reactor_path/v0"):
        assert len(content[entity]) == 1 and "step" not in content[entity][0]  # static, logged once
    assert "/world/v2-oracle/agents/oncoming" in content  # each variant keeps its own part of the tree


def test_pair_response_is_the_pet_and_gap_of_the_driven_future(four_way_cv):
    result = four_way_cv
    response = pair_response(result)
    assert set(response) == {"pet_s", "min_gap_m"}
    assert response["min_gap_m"] >= 0.0
    shifted = _with_states(result, x_m=result.tracks.x_m + np.where(np.arange(result.tracks.num_agents) == result.reactor,
                                                                    300.0, 0.0)[:, None])
    far = pair_response(shifted)
    assert far["min_gap_m"] > response["min_gap_m"] + 250.0  # the reactor 300 m away
    assert np.isnan(far["pet_s"])  # no shared conflict area


@pytest.fixture(scope="module")
def four_way_cv():
    scene = load_spec(SCENARIOS / "four_way_crossing.toml")
    return rollout(scene, make_policies(scene, PolicyKind.CV), RolloutConfig(horizon_steps=10))


def test_many_variants_without_sweep_values_get_an_overview_in_recording_order(tmp_path, left_turn, runs):
    many = {f"run {k}": runs["cv" if k % 2 else "oracle"] for k in range(MAX_OVERLAID + 1)}
    content = recording_content(write_recording(tmp_path / "many.rrd", left_turn.context.road, many))
    assert sorted(e for e in content if e.startswith("/overview/reactor/")) == sorted(
        f"/overview/reactor/{part(v)}" for v in many)


def test_sweep_overview_from_rows_and_axes():
    delay = types.SimpleNamespace(name="delay", values=(-1.0, 0.0, 1.0), label="delay (s)", categorical=False)
    speed = types.SimpleNamespace(name="speed", values=(0.7, 1.3), label="speed (x)", categorical=False)
    route = types.SimpleNamespace(name="route", values=("a",), label="route", categorical=True)
    rows = [{"variant": f"v{k}", "status": "ok", "delay": d, "speed": s, "route": "a"}
            for k, (d, s) in enumerate((d, s) for d in delay.values for s in speed.values)]
    rows[1]["status"] = "infeasible"
    overview = sweep_overview(rows, [delay, speed, route], "m2i")
    assert overview.axis_label == "delay (s)"
    assert "v1" not in overview.points and "v1-oracle" not in overview.points
    assert overview.points["v3"] == SweepPoint(0.0, "m2i speed=1.3", "v3: delay 0, speed 1.3")
    assert overview.points["v3-oracle"].reference and overview.points["v3-oracle"].series == "oracle speed=1.3"
    assert overview.fan == ["v0", "v2", "v3", "v4", "v5"]
    assert sweep_overview(rows, [route], "m2i") is None  # nothing swept
    categorical = types.SimpleNamespace(name="route", values=("left", "straight"), label="route", categorical=True)
    cat_rows = [{"variant": "v0", "status": "ok", "route": "straight"}]
    cat = sweep_overview(cat_rows, [categorical], "cv")
    assert cat.points["v0"].value == 1.0 and cat.x_ticks == ((0.0, "left"), (1.0, "straight"))


def test_response_plots_show_the_values_the_sweep_scored(monkeypatch, runs):
    """A sweep's rows carry each variant's PET and gap and its oracle reference's (`oracle_`): the plots
    read them (None in a row, inf or nan, draws no point) and score no rollout again; without the
    reference's columns every run is scored by `pair_response`, as before."""
    delay = types.SimpleNamespace(name="delay", values=(0.0, 1.0), label="delay (s)", categorical=False)
    rows = [{"variant": "v0", "status": "ok", "delay": 0.0, "pet_s": 1.5, "min_gap_m": 2.0, "oracle_pet_s": None,
             "oracle_min_gap_m": 0.5},
            {"variant": "v1", "status": "ok", "delay": 1.0, "pet_s": -0.2, "min_gap_m": 0.0, "oracle_pet_s": 2.5,
             "oracle_min_gap_m": 3.0}]
    overview = sweep_overview(rows, [delay], "cv")
    assert (overview.points["v1"].pet_s, overview.points["v1-oracle"].min_gap_m) == (-0.2, 3.0)
    assert math.isnan(overview.points["v0-oracle"].pet_s)
    sweep = {**{v: runs["cv"] for v in ("v0", "v1")}, **{f"{v}-oracle": runs["oracle"] for v in ("v0", "v1")}}
    scored_again = []

    def counted(result):
        scored_again.append(result)
        return {"pet_s": 1.0, "min_gap_m": 1.0}

    monkeypatch.setattr(overview_module, "pair_response", counted)
    images = response_images(sweep, overview)
    assert set(images) == {"pet_s", "min_gap_m"} and not scored_again
    other = response_images(sweep, sweep_overview([dict(rows[0], pet_s=3.0), rows[1]], [delay], "cv"))
    assert not np.array_equal(other["pet_s"], images["pet_s"])  # the plotted PET is the row's
    assert np.array_equal(other["min_gap_m"], images["min_gap_m"])
    bare = [{k: v for k, v in row.items() if not k.startswith("oracle_")} for row in rows]
    response_images(sweep, sweep_overview(bare, [delay], "cv"))
    assert len(scored_again) == 4


def test_colour_key_and_bad_overviews():
    overview = SweepOverview("delay (s)", {"a": SweepPoint(0.0, "s", "a"), "b": SweepPoint(3.0, "s", "b")})
    key = colour_key_image(overview)
    assert key.shape == (80, 560, 3) and key.dtype == np.uint8
    bar = key[40, 30:531]  # (W, 3) along the scale
    assert tuple(bar[0]) == scale_colour(0.0, 0.0, 3.0) and tuple(bar[-1]) == scale_colour(3.0, 0.0, 3.0)
    with pytest.raises(SpecError, match="value must be finite"):
        SweepPoint(float("nan"), "s", "a")
    with pytest.raises(SpecError, match="points is empty"):
        SweepOverview("delay (s)", {})


def _views(item) -> list:
    """The views under a blueprint container, depth first."""
    if isinstance(item, rrb.Container):
        return [view for child in item.contents for view in _views(child)]
    return [item]


def test_a_sweep_blueprint_is_the_overview_then_one_map_per_variant():
    variants = [f"v{k}" for k in range(MAX_OVERLAID + 3)]
    overview = order_overview(variants)
    root = recording.blueprint(variants, None, overview).root_container
    assert isinstance(root, rrb.Tabs)
    overview_tab, *variant_tabs = root.contents
    assert overview_tab.name == "overview" and len(_views(overview_tab)) == 5  # fan, key, progress, 2 responses
    assert [tab.name for tab in variant_tabs] == variants
    assert all(isinstance(tab, rrb.Spatial2DView) for tab in variant_tabs)  # one view a variant: the viewer copes
    many = [f"v{k}" for k in range(recording.MAX_VARIANT_TABS + 5)]
    assert len(recording.blueprint(many, None, order_overview(many)).root_container.contents) == \
        1 + recording.MAX_VARIANT_TABS
    few = _views(recording.blueprint(["cv", "oracle"]).root_container)
    assert [v.name for v in few][0] == "map: cv blue, oracle green (reactors and the lines below)"
