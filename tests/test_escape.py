"""`studies.escape`: whether any reactor could escape the influencer's plan, on plans placed by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from m2i_sim.policies.plan import Plan
from m2i_sim.sim.spec import load_spec
from m2i_sim.studies.escape import ESCAPES, check_escapes

SPEC = Path(__file__).resolve().parents[1] / "scenarios" / "unprotected_left.toml"


@pytest.fixture(scope="module")
def scene():
    return load_spec(SPEC)


def _parked_at(scene, s_ahead_m: float) -> Plan:
    """An influencer plan standing still on the reactor's route, `s_ahead_m` ahead of the reactor,
    across the lane (so that no box can squeeze past)."""
    route = scene.context.routes[scene.reactor]
    h = scene.history
    s0 = float(route.project(np.array([h.x_m[scene.reactor, -1], h.y_m[scene.reactor, -1]]))[0])
    x, y, heading = route.pose_at(np.array([s0 + s_ahead_m]))
    t = np.linspace(0.0, scene.horizon_steps * scene.dt_s, scene.horizon_steps + 1)
    n = t.shape[0]
    return Plan(t, np.full(n, x[0]), np.full(n, y[0]), np.full(n, heading[0] + np.pi / 2), np.zeros(n))


def test_a_plan_standing_on_the_reactor_cannot_be_escaped(scene):
    check = check_escapes(scene.with_plan(_parked_at(scene, 0.0)))
    assert check is not None and check.hits == (True,) * len(ESCAPES)
    assert check.unavoidable and check.escape is None


def test_a_car_parked_ahead_is_escaped_by_stopping(scene):
    speed0 = float(np.hypot(scene.history.vx_mps[scene.reactor, -1], scene.history.vy_mps[scene.reactor, -1]))
    assert speed0 > 3.0  # the reactor is moving, so holding the speed or speeding up reaches the parked car
    # 8 m/s^2 stops within v^2 / 16 m; 15 m beyond that the parked car (box half lengths ~2.5 m each) is clear
    check = check_escapes(scene.with_plan(_parked_at(scene, speed0 ** 2 / 16.0 + 15.0)))
    assert check is not None
    assert check.hits == (False, True, True)
    assert not check.unavoidable and check.escape == "hard stop"


def test_a_plan_far_away_hits_no_escape(scene):
    far = _parked_at(scene, 0.0)
    plan = Plan(far.t_s, far.x_m + 500.0, far.y_m, far.heading_rad, far.speed_mps)
    check = check_escapes(scene.with_plan(plan))
    assert check is not None and check.hits == (False,) * len(ESCAPES) and check.escape == "hard stop"


def test_the_report_explains_its_columns_and_each_collision(tmp_path):
    from m2i_sim.studies.sweep import parse_grid
    from m2i_sim.studies.sweep_outputs import report_markdown

    axis = parse_grid("delay=0,1")
    base = {"status": "ok", "passed_first": "influencer", "pet_s": 1.0, "reactor_collided": False,
            "oracle_reactor_collided": False, "collision_unavoidable": None, "escape": None}
    rows = [dict(base, variant="v0000", index=0, delay=0.0),
            dict(base, variant="v0001", index=1, delay=1.0, oracle_reactor_collided=True, oracle_passed_first="reactor",
                 oracle_pet_s=-0.5, collision_unavoidable=False, escape="hard stop"),
            dict(base, variant="v0002", index=2, delay=1.0, reactor_collided=True, pet_s=-1.0,
                 collision_unavoidable=True)]
    summary = {"scene": "s", "policy": "m2i", "oracle": True, "num_variants": 3,
               "status_counts": {"ok": 3, "infeasible": 0, "error": 0}, "outcome_counts": {},
               "reactor": {"collision_rate": 1 / 3, "mean_pet_s": 0.3},
               "fidelity": {"order_agreement": 1.0, "mean_ade_m": 1.0, "mean_pet_abs_difference_s": 0.1}}
    text = report_markdown(rows, [axis], summary, [], tmp_path)
    assert "**PET s** (post-encroachment time)" in text and "**0 or negative** means both were inside" in text
    notes = text.split("## Collisions")[1].strip().splitlines()
    assert len(notes) == 2  # v0000 collided nowhere
    assert notes[0].startswith("- v0001 (delay 1): the oracle reactor collided (it went first, PET -0.500 s); "
                               "avoidable (a hard stop along the route")
    assert "the oracle driver keeps a choice to go first" in notes[0]
    assert notes[1].startswith("- v0002 (delay 1): the m2i reactor collided (it let the influencer go first, "
                               "PET -1.000 s); **unavoidable**")
