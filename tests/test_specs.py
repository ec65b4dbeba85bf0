"""Scenario specs: the shipped ones load and make sense; a bad one names the file, the field and why."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from m2i_sim.errors import SpecError
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.spec import load_spec, scene_from_spec

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
SHIPPED = sorted(SCENARIOS.glob("*.toml"))


def test_at_least_six_canonical_specs_ship():
    names = {load_spec(p).name for p in SHIPPED}
    assert {"unprotected-left", "four-way-crossing", "roundabout-entry", "onramp-merge", "cut-in-ahead",
            "braking-lead"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_specs_are_consistent(path):
    scene = load_spec(path)
    assert scene.history.num_steps == 11 and scene.horizon_steps == 80
    assert scene.influencer != scene.reactor and scene.policies[scene.reactor] is PolicyKind.M2I
    assert scene.influencer_plan.end_s >= 8.0  # the plan covers the horizon
    # The history ends where the plan starts.
    start = scene.influencer_plan.xy_m[0]
    now = np.array([scene.history.x_m[scene.influencer, -1], scene.history.y_m[scene.influencer, -1]])
    assert np.linalg.norm(start - now) < 1e-6


def base_spec() -> dict:
    return {
        "name": "t", "family": "intersection",
        "agents": [
            {"name": "a", "route": "arm2-straight", "s_m": 80.0, "speed_mps": 10.0, "role": "influencer"},
            {"name": "b", "route": "arm0-left", "s_m": 80.0, "speed_mps": 8.0, "role": "reactor"},
        ],
    }


def edited(change) -> dict:
    spec = base_spec()
    change(spec)
    return spec


@pytest.mark.parametrize("change, field", [
    (lambda s: s.pop("family"), "family: missing"),
    (lambda s: s.update(family="moon"), "family: unknown family 'moon'"),
    (lambda s: s.update(colour="red"), "colour: unknown field"),
    (lambda s: s["agents"][1].update(route="arm9-left"), "agents[1].route: unknown route 'arm9-left'"),
    (lambda s: s["agents"][0].update(s_m=900.0), "agents[0].s_m: 900.0 is not on the route"),
    (lambda s: s["agents"][0].update(speed_mps="fast"), "agents[0].speed_mps: expected float"),
    (lambda s: s["agents"][1].update(role="boss"), "agents[1].role"),
    (lambda s: s["agents"][1].update(role="influencer"), "exactly one agent with role = 'influencer'"),
    (lambda s: s["agents"][1].update(policy="telepathy"), "agents[1].policy: unknown policy"),
    (lambda s: s["agents"][1].update(name="a"), "names must be unique"),
    (lambda s: s.update(plan={"kind": "teleport"}), "plan.kind"),
    (lambda s: s.update(plan={"kind": "profile", "times_s": [0.0, 1.0], "speeds_mps": [1.0]}), "speeds_mps"),
    (lambda s: s.update(plan={"kind": "profile", "times_s": [1.0, 2.0], "speeds_mps": [1.0, 2.0]}), "times_s"),
    (lambda s: s.update(relations=[{"influencer": "a", "reactor": "zed"}]), "relations[0].reactor: no agent named"),
    (lambda s: s.update(horizon_s=-1.0), "horizon_s: expected a positive value"),
])
def test_bad_specs_name_the_field(change, field):
    with pytest.raises(SpecError, match=field.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")):
        scene_from_spec(edited(change), "bad.toml")


def test_bad_files_name_the_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec(missing)
    broken = tmp_path / "broken.toml"
    broken.write_text("name = [unclosed\n")
    with pytest.raises(SpecError, match="broken.toml: not valid TOML"):
        load_spec(broken)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('family = "intersection"\n[[agents]]\nname = "x"\n[[agents]]\nname = "y"\n')
    with pytest.raises(SpecError, match=r"wrong.toml: agents\[0\].route: missing"):
        load_spec(wrong)


def test_profile_plans_follow_the_profile():
    spec = base_spec()
    spec["plan"] = {"kind": "profile", "times_s": [0.0, 2.0, 4.0], "speeds_mps": [10.0, 10.0, 0.0]}
    plan = scene_from_spec(spec).influencer_plan
    assert plan.speed_mps[int(1.0 / 0.1)] == pytest.approx(10.0)
    assert plan.speed_mps[int(6.0 / 0.1)] == pytest.approx(0.0)
    travelled = np.linalg.norm(np.diff(plan.xy_m, axis=0), axis=1).sum()
    assert travelled == pytest.approx(10.0 * 2.0 + 0.5 * 10.0 * 2.0, abs=0.3)


def test_the_seed_draws_undeclared_driver_parameters_only():
    a = scene_from_spec(dict(base_spec(), seed=1))
    b = scene_from_spec(dict(base_spec(), seed=2))
    da, db = a.context.synthetic.setup.driver, b.context.synthetic.setup.driver
    assert not np.allclose(da.critical_gap_s, db.critical_gap_s)
    spec = base_spec()
    spec["agents"][1]["critical_gap_s"] = 1.25
    for seed in (1, 2):
        driver = scene_from_spec(dict(spec, seed=seed)).context.synthetic.setup.driver
        assert driver.critical_gap_s[1] == 1.25
