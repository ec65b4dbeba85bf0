"""The gymnasium environment: API conformance, determinism, the reactor reacting to the caller's
actions, collisions terminating, the info metrics, the same generator as `rollout`, clear errors."""

from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import m2i_sim
from m2i_sim.errors import SpecError
from m2i_sim.gym.env import CounterfactualEnv
from m2i_sim.policies.external import ExternalPolicy
from m2i_sim.policies.plan import Plan
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies

SCENARIOS = Path(__file__).parents[1] / "scenarios"
LEFT_TURN = SCENARIOS / "unprotected_left.toml"
INFO_KEYS = {"step", "t_s", "collided", "collisions", "reactor_collided", "num_colliding_pairs", "gap_m",
             "min_gap_m", "ttc_s", "min_ttc_s", "progress_m", "reactor_plan"}


def _make(**kwargs) -> gymnasium.Env:
    return gymnasium.make(m2i_sim.ENV_ID, spec=str(LEFT_TURN), **kwargs)


def _episode(env: gymnasium.Env, actions: np.ndarray, seed: int = 0):
    """Observations, rewards and infos of an episode under fixed actions (stops when it ends)."""
    obs, info = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], [info]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            break
    return observations, rewards, infos, terminated, truncated


def test_registered_and_passes_the_gymnasium_checker():
    env = _make(reactor_policy="oracle")
    assert isinstance(env.unwrapped, CounterfactualEnv)
    assert env.observation_space.shape == (3, 7) and env.observation_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low, np.float32([-8.0, -0.6]))
    np.testing.assert_array_equal(env.action_space.high, np.float32([4.0, 0.6]))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")  # the brief's action units
        check_env(env.unwrapped)
    obs, info = env.reset(seed=1)
    assert obs in env.observation_space
    assert set(info) == INFO_KEYS
    # The controlled agent (the influencer by default) sits at the origin of its own frame.
    c = env.unwrapped.controlled
    assert c == env.unwrapped.scene.influencer
    np.testing.assert_allclose(obs[c], [0.0, 0.0, 11.0, 0.0, 1.0, 0.0, 1.0], atol=1e-5)
    env.close()


def test_same_seed_and_actions_give_identical_episodes():
    env = _make(reactor_policy="oracle")
    actions = np.random.default_rng(7).uniform(env.action_space.low, env.action_space.high, (30, 2)).astype(np.float32)
    first = _episode(env, actions, seed=3)
    second = _episode(env, actions, seed=3)
    assert len(first[0]) == len(second[0]) == 31
    for a, b in zip(first[0], second[0]):
        np.testing.assert_array_equal(a, b)
    assert first[1] == second[1]
    for a, b in zip(first[2], second[2]):
        assert a["gap_m"].tobytes() == b["gap_m"].tobytes()
        np.testing.assert_array_equal(a["reactor_plan"]["x_m"], b["reactor_plan"]["x_m"])
    assert env.unwrapped.np_random_seed == 3


def test_the_oracle_reactor_reacts_to_the_callers_actions():
    env = _make(reactor_policy="oracle")
    horizon = env.unwrapped.horizon_steps
    paths = []
    for accel in (-8.0, 4.0):
        *_, terminated, truncated = _episode(env, np.tile([accel, 0.0], (horizon, 1)).astype(np.float32))
        assert truncated and not terminated
        result = env.unwrapped.rollout
        assert result is not None and result.policies[env.unwrapped.controlled] == "external"
        paths.append(result.tracks.xy_m[result.reactor, result.current_index:])
    # Braking (the oncoming car stops) vs full throttle (it clears the junction early): the left
    # turner's closed-loop trajectory differs.
    assert np.abs(paths[0] - paths[1]).max() > 1.0


def test_collision_terminates_with_the_penalty():
    env = _make(reactor_policy="oracle", controlled="follower")  # rear-ends the left turner
    assert env.unwrapped.controlled == env.unwrapped.agent_names.index("follower")
    _, rewards, infos, terminated, truncated = _episode(env, np.tile([4.0, 0.0], (80, 1)).astype(np.float32))
    info = infos[-1]
    assert terminated and not truncated and len(rewards) < 80
    assert info["collided"] and info["collisions"][env.unwrapped.scene.reactor]
    assert info["reactor_collided"] and info["num_colliding_pairs"] == 1
    assert info["gap_m"][env.unwrapped.scene.reactor] == 0.0 and info["min_ttc_s"] == 0.0
    assert rewards[-1] < -env.unwrapped.collision_penalty + 5.0
    assert all(not i["collided"] for i in infos[:-1])
    with pytest.raises(SpecError, match="call reset"):
        env.unwrapped.step(np.zeros(2, np.float32))


def test_info_holds_the_compliance_metrics():
    env = _make(reactor_policy="cv")
    _, _, infos, _, _ = _episode(env, np.tile([0.0, 0.0], (5, 1)).astype(np.float32))
    num = env.unwrapped.scene.num_agents
    c = env.unwrapped.controlled
    for step, info in enumerate(infos):
        assert set(info) == INFO_KEYS and info["step"] == step
        assert info["t_s"] == pytest.approx(0.1 * step)
        assert info["collisions"].shape == info["gap_m"].shape == info["ttc_s"].shape == (num,)
        assert np.isinf(info["gap_m"][c]) and (info["min_gap_m"] <= info["gap_m"]).all()
        assert info["min_ttc_s"] == info["ttc_s"].min()
        plan = Plan(**info["reactor_plan"])
        assert plan.start_s <= info["t_s"] + 1e-9
    assert infos[-1]["progress_m"] == pytest.approx(5 * 0.1 * 11.0, rel=0.02)  # 11 m/s along a straight


def test_env_drives_the_same_closed_loop_as_rollout():
    """Zero actions in the env == `rollout` with an external policy left at zero action."""
    env = _make(reactor_policy="oracle")
    horizon = env.unwrapped.horizon_steps
    _episode(env, np.zeros((horizon, 2), np.float32))
    scene = env.unwrapped.scene
    policies = make_policies(scene, PolicyKind.ORACLE)
    policies[scene.influencer] = ExternalPolicy()
    reference = rollout(scene, policies)
    result = env.unwrapped.rollout
    np.testing.assert_array_equal(result.tracks.x_m, reference.tracks.x_m)
    np.testing.assert_array_equal(result.tracks.y_m, reference.tracks.y_m)
    assert len(result.replans) == len(reference.replans)


def test_short_m2i_episode_loads_the_models_once(monkeypatch):
    loads = []
    original = M2IPredictor.from_checkpoints.__func__

    def counting(cls, *args, **kwargs):
        loads.append(args)
        return original(cls, *args, **kwargs)

    def no_copy(self, memo):
        raise AssertionError("the M2I predictor was deep-copied")

    monkeypatch.setattr(M2IPredictor, "from_checkpoints", classmethod(counting))
    monkeypatch.setattr(M2IPredictor, "__deepcopy__", no_copy, raising=False)
    env = _make(reactor_policy=PolicyKind.M2I, render_mode="rgb_array")
    predictor = env.unwrapped.predictor
    assert isinstance(predictor, M2IPredictor)
    plans = []
    for _ in range(2):
        _, rewards, infos, terminated, _ = _episode(env, np.tile([-2.0, 0.0], (8, 1)).astype(np.float32))
        assert not terminated and len(rewards) == 8
        plans.append([i["reactor_plan"]["x_m"] for i in infos])
    assert len(loads) == 1 and env.unwrapped.predictor is predictor
    for a, b in zip(*plans):  # the M2I reactor is deterministic across resets
        np.testing.assert_array_equal(a, b)
    assert plans[0][0].shape != plans[0][5].shape or not np.array_equal(plans[0][0], plans[0][5])  # it replanned
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"spec": "scenarios/no_such_scene.toml"}, "no_such_scene.toml"),
    ({"spec": str(LEFT_TURN), "controlled": "ghost"}, "controlled: no agent or role named 'ghost'"),
    ({"spec": str(LEFT_TURN), "reactor_policy": "teleport"}, "reactor_policy"),
    ({"spec": str(LEFT_TURN), "reactor_policy": "log"}, "reactor_policy"),
])
def test_bad_arguments_raise_spec_errors(kwargs, match):
    with pytest.raises(SpecError, match=match):
        gymnasium.make(m2i_sim.ENV_ID, **kwargs)


def test_bad_actions_and_order_raise_spec_errors():
    env = CounterfactualEnv(str(LEFT_TURN), reactor_policy="cv")
    with pytest.raises(SpecError, match="reset"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0)
    with pytest.raises(SpecError, match="action"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(SpecError, match="action"):
        env.step(np.array([np.nan, 0.0]))
