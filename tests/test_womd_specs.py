"""The shipped real-scene spec, scenarios/womd/pedestrian_crossing.toml: it loads the shared WOMD scene
it names (a path relative to the spec), and `m2i-sim rollout` runs it as the README shows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from m2i_sim.cli import main
from m2i_sim.scenario.types import AgentType
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "scenarios" / "womd" / "pedestrian_crossing.toml"
WOMD_FILE = ROOT.parent / "shared" / "data" / "womd" / "womd_scenario_input.tfrecord"

pytestmark = pytest.mark.skipif(not WOMD_FILE.exists(), reason=f"shared WOMD file not found at {WOMD_FILE}")


@pytest.fixture(scope="module")
def scene():
    return load_spec(SPEC)


def test_the_shipped_spec_loads_its_scene_from_the_relative_path(scene, monkeypatch, tmp_path):
    assert scene.name == "womd-pedestrian-crossing"
    assert "ee519cf571686d19" in scene.source and "womd_scenario_input.tfrecord" in scene.source
    assert scene.horizon_steps == 80 and scene.dt_s == pytest.approx(0.1)  # horizon_s = 8.0 at 10 Hz
    # The interacting pair of that scene: the pedestrian (2694) influences, the vehicle (625) reacts.
    types = scene.context.agent_type
    assert int(scene.log.track_id[scene.influencer]) == 2694 and types[scene.influencer] == AgentType.PEDESTRIAN
    assert int(scene.log.track_id[scene.reactor]) == 625 and types[scene.reactor] == AgentType.VEHICLE
    assert scene.policies[scene.reactor] is PolicyKind.M2I
    assert all(kind is PolicyKind.LOG for a, kind in enumerate(scene.policies) if a != scene.reactor)
    assert scene.num_agents > 100  # the whole logged scene, not only the pair
    # The influencer's plan is its logged future.
    t = np.arange(1, scene.horizon_steps + 1) * scene.dt_s
    plan_xy, _ = scene.influencer_plan.positions_at(t)
    ci = scene.current_index
    logged = np.stack([scene.log.x_m[scene.influencer, ci + 1:], scene.log.y_m[scene.influencer, ci + 1:]], -1)
    valid = scene.log.valid[scene.influencer, ci + 1:]
    np.testing.assert_allclose(plan_xy[valid], logged[valid], atol=1e-3)
    # The file is found relative to the spec, whatever the working directory.
    monkeypatch.chdir(tmp_path)
    assert load_spec(SPEC).num_agents == scene.num_agents


def test_rollout_command_on_the_shipped_spec(scene, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["rollout", str(SPEC), "--policy", "cv", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "womd-pedestrian-crossing" in printed and "(reactor, cv); 80 steps" in printed
    assert "fidelity vs the log" in printed
    data = json.loads(out.read_text())
    metrics = data["metrics"]
    assert metrics["fidelity_ade_m"] > 0.0 and metrics["reactor_offroad"] is not None
    # README: the cv reactor keeps its speed and hits the pedestrian.
    pair = {scene.influencer, scene.reactor}
    hits = [e for e in data["events"] if e["kind"] == "collision" and set(e["agents"]) == pair]
    assert hits and metrics["reactor_collided"] is True
