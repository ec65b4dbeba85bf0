"""The oracle driver on real maps: its world from a WOMD scene's routes and logs, reactive traffic, the
presence and red-light inputs of the driver, and a counterfactual sweep on a real scene that checks the
oracle against the log (on the shared WOMD files, never copied here)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from m2i_sim.errors import SpecError
from m2i_sim.policies.oracle import OracleTraffic
from m2i_sim.scenario.synthetic.layouts import Family
from m2i_sim.scenario.synthetic.oracle import BehaviourSpec, DriverParams, OracleDriver
from m2i_sim.scenario.synthetic.routes import route_tables, tables_for
from m2i_sim.scenario.types import AgentType
from m2i_sim.scenario.womd import iter_womd
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.sim.womd_scene import scene_from_womd, womd_scenario
from m2i_sim.studies.oracle_check import oracle_log_check
from m2i_sim.studies.sweep import SweepConfig, run_sweep

WOMD_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
SCENARIO_FILE = WOMD_DIR / "womd_scenario_input.tfrecord"
SCENARIO_ID = "ee519cf571686d19"
FILES = ("motion_data_one_scenario.tfrecord", "womd_scenario_input.tfrecord", "motion_data_one_example.tfrecord")

pytestmark = pytest.mark.skipif(not SCENARIO_FILE.exists(), reason=f"shared WOMD files not found at {WOMD_DIR}")


@pytest.fixture(scope="module")
def scenario():
    return womd_scenario(SCENARIO_FILE, SCENARIO_ID)


# ------------------------------------------------------------------------------- the driver's inputs


def _driver(num: int, family: Family = Family.CUT_IN):
    tables = route_tables(family)
    route = np.zeros(num, np.int64)  # everybody on route 0 (a straight lane), one behind the other
    params = DriverParams(desired_speed_mps=np.full(num, 12.0), max_accel_mps2=np.full(num, 1.5),
                          comfort_decel_mps2=np.full(num, 2.5), headway_s=np.full(num, 1.5),
                          min_gap_m=np.full(num, 2.5), critical_gap_s=np.full(num, 1.5),
                          reaction_steps=np.ones(num, np.int64))
    return OracleDriver(tables, route, np.full(num, 4.5), np.full(num, 1.9), params, BehaviourSpec(), 0.1)


def test_an_absent_leader_is_not_followed_and_a_present_one_is():
    driver = _driver(2)
    s = np.array([[10.0, 22.0]] * 3)  # (steps, A): the leader 12 m ahead, stopped
    v = np.array([[10.0, 0.0]] * 3)
    state = driver.initial_state()
    free, _ = driver.accelerations(2, s, v, state, present_hist=np.array([[True, False]] * 3))
    followed, _ = driver.accelerations(2, s, v, state, present_hist=np.ones((3, 2), bool))
    default, _ = driver.accelerations(2, s, v, state)
    assert followed[0] < -2.0 < free[0]  # it brakes hard for a stopped car 12 m ahead, and not for nobody
    assert default[0] == followed[0]  # without presence every agent is always there


def test_a_red_light_stops_a_driver_that_can_still_stop_and_not_one_that_cannot():
    driver = _driver(1)
    state = driver.initial_state()
    s, v = np.array([[0.0]] * 2), np.array([[10.0]] * 2)
    plain, _ = driver.accelerations(1, s, v, state)
    none, _ = driver.accelerations(1, s, v, state, stop_line_m=np.array([np.inf]))
    far, _ = driver.accelerations(1, s, v, state, stop_line_m=np.array([40.0]))
    late, _ = driver.accelerations(1, s, v, state, stop_line_m=np.array([8.0]))  # 10 m/s, 5.8 m to the line
    assert none[0] == plain[0] and far[0] < 0.0 < plain[0]
    assert late[0] == plain[0]  # too close to stop comfortably: it goes on, as at an amber light


def test_tables_for_drivers_compute_only_their_pairs_and_compute_them_alike():
    routes = route_tables(Family.INTERSECTION).routes[:4]  # arm 0 straight, right, left; arm 1 straight
    priority = np.arange(4)
    full = tables_for(routes, priority)
    some = tables_for(routes, priority, drivers=(3,))
    for a in range(4):
        for b in range(4):
            if 3 in (a, b) and np.isfinite(some.proj_dist_m[a, b]).any():
                assert np.array_equal(some.proj_index[a, b], full.proj_index[a, b])
                assert np.array_equal(some.zone_kind[a, b], full.zone_kind[a, b])
            elif 3 not in (a, b):
                assert np.isinf(some.proj_dist_m[a, b]).all() and not some.zone_kind[a, b].any()
    assert (some.zone_kind[3] != 0).any()  # arm 1's straight route does cross arm 0's
    still = tables_for(routes, priority, drivers=(3,), still=(0, 1, 2))
    assert not still.zone_kind.any()  # no gaps to accept with agents that never move


# ------------------------------------------------------------------------------- real scenes


def test_the_oracle_drives_the_reactor_of_a_real_scene_and_yields_to_the_crossing_pedestrian(scenario):
    scene = scene_from_womd(scenario, reactor_policy=PolicyKind.ORACLE)
    result = rollout(scene, make_policies(scene))
    assert result.policies[scene.reactor] == "oracle"
    check = oracle_log_check(scene, RolloutConfig())
    assert check is not None and check["reproduces_log"] and not check["collided"]  # the pedestrian first, as logged
    speed = result.tracks.speed_mps[scene.reactor, scene.current_index:]
    assert speed.min() < 1.0 and speed[-1] > 1.5  # it waits for the pedestrian, then drives on
    traffic = make_policies(scene)[scene.reactor].traffic
    assert isinstance(traffic, OracleTraffic)
    members = set(traffic.world.members.tolist())
    assert scene.influencer in members and scene.reactor in members
    assert len(members) < scene.log.num_agents  # the world holds who can come near, not all 254


@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("traffic", [PolicyKind.ORACLE, PolicyKind.IDM])
def test_reactive_traffic_drives_every_moving_vehicle_of_every_shared_scene(name, traffic):
    for scenario in iter_womd(WOMD_DIR / name):
        scene = scene_from_womd(scenario, reactor_policy=traffic, traffic=traffic, horizon_s=3.0)
        driven = [a for a, kind in enumerate(scene.policies) if kind is traffic]
        assert scene.reactor in driven and len(driven) >= 2, name
        result = rollout(scene, make_policies(scene))
        after = result.tracks.xy_m[:, scene.current_index:]
        assert np.isfinite(after[driven]).all()
        for agent in driven:
            assert agent == scene.reactor or scene.log.agent_type[agent] in (AgentType.VEHICLE, AgentType.CYCLIST)
            moved = np.linalg.norm(after[agent, -1] - after[agent, 0])
            logged = scene.log.valid[agent, scene.current_index:]
            assert moved > 0.0 or not logged.any() or np.ptp(scene.log.x_m[agent][scene.log.valid[agent]]) < 5.0


def test_the_oracle_needs_a_route_and_names_the_agent_that_has_none(scenario):
    scene = scene_from_womd(scenario)
    absent = scene.names.index("vehicle-630")  # not valid now: no route
    with pytest.raises(SpecError, match=r"the oracle needs a route for vehicle-630;.*not valid now"):
        OracleTraffic(scene.context, (absent,))


def test_a_pedestrian_reactor_walks_its_logged_path_under_idm_and_the_oracle(scenario):
    for kind in (PolicyKind.IDM, PolicyKind.ORACLE):  # the pair reversed: the vehicle leads, the pedestrian reacts
        scene = scene_from_womd(scenario, influencer=625, reactor=2694, reactor_policy=kind, horizon_s=4.0)
        assert scene.context.routes[scene.reactor].spec.origin == "log"
        result = rollout(scene, make_policies(scene))
        walked = result.tracks.xy_m[scene.reactor, scene.current_index:]
        assert np.isfinite(walked).all()
        off_path = scene.context.routes[scene.reactor].project(walked)[1]
        assert off_path.max() < 1.0, kind  # on the path it walked in the log


def test_a_bad_traffic_field_is_named(tmp_path):
    spec = tmp_path / "real.toml"
    spec.write_text(f'[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "{SCENARIO_ID}"\ntraffic = "m2i"\n')
    with pytest.raises(SpecError, match=r"womd.traffic: expected one of log, idm, oracle, got 'm2i'"):
        load_spec(spec)


def test_a_sweep_on_a_real_scene_with_the_oracle_writes_its_outputs_and_checks_the_oracle(tmp_path):
    spec = tmp_path / "real.toml"
    spec.write_text(f'name = "real"\n[womd]\nfile = "{SCENARIO_FILE}"\nscenario_id = "{SCENARIO_ID}"\n'
                    f'horizon_s = 4.0\n')
    result = run_sweep(spec, ["delay=0,1.5"], SweepConfig(policy=PolicyKind.CV, oracle=True), tmp_path / "out")
    assert [row["status"] for row in result.rows] == ["ok", "ok"]
    assert all(row["oracle_passed_first"] is not None for row in result.rows)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["oracle_check"]["reproduces_log"] is True
    assert "fidelity" in summary and summary["fidelity"]["order_agreement"] is not None
    for name in ("report.md", "results.csv", "sweep.rrd"):
        assert (tmp_path / "out" / name).is_file(), name
    assert list((tmp_path / "out" / "plots").glob("*.png"))
    assert "the oracle on this real map, under the logged plan, reproduces the log's outcome" in \
        (tmp_path / "out" / "report.md").read_text()


@pytest.mark.parametrize("family", list(Family))
def test_idm_and_the_oracle_drive_every_layout_read_as_a_real_scene(family):
    """A generated scene of each synthetic family read the way a WOMD scene is (its map's lanes and edges,
    its tracks as the log): routes come from the lane graph, and IDM and the oracle drive the reactor
    with reactive traffic around it, on a roundabout and a ramp as on the shared files' junctions."""
    from m2i_sim.scenario.synthetic.generator import generate_scene

    scenario, _ = generate_scene(family, np.random.default_rng(7), scene_seed=7)
    scene = scene_from_womd(scenario, horizon_s=4.0, traffic=PolicyKind.ORACLE)
    assert scene.context.routes[scene.reactor] is not None
    for kind in (PolicyKind.IDM, PolicyKind.ORACLE):
        result = rollout(scene, make_policies(scene, kind))
        assert result.policies[scene.reactor] == kind.value
        future = result.tracks.since(result.current_index)
        assert np.isfinite(future.xy_m[future.valid]).all()
        moved_m = np.linalg.norm(future.xy_m[scene.reactor, -1] - future.xy_m[scene.reactor, 0])
        logged_m = np.linalg.norm(scene.log.xy_m[scene.reactor, scene.current_index + 40]
                                  - scene.log.xy_m[scene.reactor, scene.current_index])
        assert moved_m >= 0.3 * logged_m - 1.0  # it drives on (it does not stall where the log drove)
