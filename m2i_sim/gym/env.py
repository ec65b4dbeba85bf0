"""`CounterfactualEnv`: a scene behind gymnasium's reset/step API, registered as
`"m2i_sim/Counterfactual-v0"` (`m2i_sim.ENV_ID`: `import m2i_sim`, then `gymnasium.make(m2i_sim.ENV_ID,
spec=...)`).

The caller drives one agent (the scene's influencer by default, or any agent by name); every other
agent is driven by its policy (the reactor by `reactor_policy`: M2I, marginal, oracle, IDM or
constant velocity), reacting to what the caller's agent actually does. The env drives the same
closed-loop generator as `sim.rollout` (through a `LoopView`, one 0.1 s step per `step`), so an
episode is a rollout: after truncation `env.rollout` holds the `Rollout`, ready for `score_rollout`.

Action: `Box([-8, -0.6], [4, 0.6])`, float32 = (acceleration m/s^2, front-wheel steering rad),
clipped to the box and applied for one step to the controlled agent's highway-env kinematic
bicycle model (speed never goes below 0: a braking action stops the car, it does not reverse).

Observation: (A, 7) float32, one row per agent (the scene's agent order, `env.agent_names`), in
the controlled agent's frame (origin at its centre, +x along its heading, +y to its left):
  0 x_m, 1 y_m:        position;
  2 vx_mps, 3 vy_mps:  velocity (over the ground, expressed in that frame);
  4 cos, 5 sin:        of the heading relative to the controlled agent's;
  6 valid:             1.0, or 0.0 for an agent not present now (its row is all zeros).
The controlled agent's own row is (0, 0, speed, 0, 1, 0, 1). Positions are clipped to
+-`OBS_POSITION_LIMIT_M`, velocities to +-`OBS_SPEED_LIMIT_MPS`.

Reward: metres of progress along the controlled agent's route during the step (arc length, negative
when it moves back; without a route, the displacement along its previous heading), minus
`collision_penalty` (default 100) on the step where it first overlaps another agent.

Termination: `terminated` when the controlled agent's footprint overlaps another agent's;
`truncated` when the scene's horizon (or `config.horizon_steps`) is reached.

`info` (compliance so far, from `metrics.compliance`; fresh objects every call; (A,) arrays are
indexed by agent, the controlled agent's own entry being False / inf):
  step, t_s:          steps since reset and scene time (0 at the scene's "now");
  collided:           the controlled agent overlaps some agent now;
  collisions:         (A,) bool: the controlled agent has overlapped that agent at some step so far;
  reactor_collided:   the scene's reactor has overlapped some agent so far;
  num_colliding_pairs: pairs of agents that have overlapped at some step so far;
  gap_m:              (A,) footprint gap from the controlled agent to each agent now (0 = touching);
  min_gap_m:          (A,) the smallest such gap so far;
  ttc_s:              (A,) time to collision now (constant velocities; inf = none within 5 s);
  min_ttc_s:          the smallest of `ttc_s`;
  progress_m:         the controlled agent's progress along its route so far;
  reactor_plan:       the reactor's current plan as arrays {t_s, x_m, y_m, heading_rad, speed_mps}
                      (`Plan(**info["reactor_plan"])` rebuilds it).

`reset(seed=...)` seeds `np_random`; the scene itself is deterministic, so equal seeds and equal
actions give equal episodes (the seed only matters for learned policies that sample their mode).
The M2I models are loaded once, in the constructor, and shared by every episode's policies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Generator
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from m2i_sim.errors import SpecError
from m2i_sim.metrics.compliance import min_gap_m, overlaps, time_to_collision_s
from m2i_sim.policies.external import ExternalPolicy
from m2i_sim.policies.learned import LearnedPolicyConfig, ModeChoice, act_batched
from m2i_sim.policies.route_tracking import RouteProgress
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.scenario.geometry import box_corners
from m2i_sim.scenario.types import RoadType, Tracks
from m2i_sim.sim.rollout import LoopView, closed_loop
from m2i_sim.sim.scene import REACTOR_POLICIES, PolicyKind, SimScene
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import Rollout, RolloutConfig

ACTION_LOW = np.array([-8.0, -0.6], np.float32)  # (acceleration m/s^2, front-wheel steering rad)
ACTION_HIGH = np.array([4.0, 0.6], np.float32)
OBS_FIELDS = ("x_m", "y_m", "vx_mps", "vy_mps", "cos_heading", "sin_heading", "valid")
OBS_POSITION_LIMIT_M = 1000.0
OBS_SPEED_LIMIT_MPS = 100.0
COLLISION_PENALTY = 100.0
TTC_HORIZON_S = 5.0
ROLES = ("influencer", "reactor")
LEARNED_KINDS = (PolicyKind.M2I, PolicyKind.MARGINAL)
RENDER_SIZE_PX = 480
RENDER_SCALE_PX_PER_M = 4.0


def _scene(spec: object) -> SimScene:
    if isinstance(spec, SimScene):
        return spec
    if isinstance(spec, (str, Path)):
        return load_spec(spec)
    raise SpecError(f"spec: expected a path to a TOML spec or a SimScene, got {type(spec).__name__}")


def _agent(scene: SimScene, controlled: object) -> int:
    """An agent by name, else by role."""
    if isinstance(controlled, str):
        if controlled in scene.names:
            return scene.names.index(controlled)
        if controlled in ROLES:
            return scene.influencer if controlled == "influencer" else scene.reactor
    raise SpecError(f"controlled: no agent or role named {controlled!r} in scene {scene.name!r} "
                    f"(agents: {', '.join(scene.names)}; roles: {', '.join(ROLES)})")


def _reactor_kind(kind: object) -> PolicyKind:
    if isinstance(kind, str):
        kind = PolicyKind.parse(kind, "reactor_policy")
    if kind not in REACTOR_POLICIES:
        known = ", ".join(k.value for k in REACTOR_POLICIES)
        raise SpecError(f"reactor_policy: expected one of {known}, got {kind!r}")
    return kind  # type: ignore[return-value]


class CounterfactualEnv(gymnasium.Env):
    """One agent driven by the caller, the others by their policies (see the module docstring).

    Args:
      spec: a TOML spec path (`scenarios/*.toml`) or a `SimScene`.
      controlled: the caller's agent: an agent name, or the role "influencer" / "reactor".
      reactor_policy: the reactor's policy (a `PolicyKind` or its name); ignored when the caller
        controls the reactor.
      checkpoints: the M2I checkpoint directory (default: the shipped ones); loaded only when some
        agent has a learned policy.
      render_mode: None or "rgb_array" (an OpenCV top-down view around the controlled agent).
      collision_penalty: subtracted from the reward on the step the controlled agent collides.
      config: the closed loop's `RolloutConfig` (horizon, tracking, relations of the other agents).
      learned: the learned policies' `LearnedPolicyConfig` (replanning rate, mode choice).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, spec: str | Path | SimScene, controlled: str = "influencer",
                 reactor_policy: PolicyKind | str = PolicyKind.M2I, checkpoints: str | Path | None = None,
                 render_mode: str | None = None, *, collision_penalty: float = COLLISION_PENALTY,
                 config: RolloutConfig | None = None, learned: LearnedPolicyConfig | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise SpecError(f"render_mode: expected None or one of {self.metadata['render_modes']}, "
                            f"got {render_mode!r}")
        if not np.isfinite(collision_penalty):
            raise SpecError(f"collision_penalty: expected a finite number, got {collision_penalty}")
        self.scene = _scene(spec)
        self.controlled = _agent(self.scene, controlled)
        self.reactor_policy = _reactor_kind(reactor_policy)
        self.render_mode = render_mode
        self.collision_penalty = float(collision_penalty)
        self.config = config or RolloutConfig()
        self.learned = learned or LearnedPolicyConfig()
        scene, a = self.scene, self.scene.num_agents

        # The other agents' policies come from the scene; the controlled agent's entry is a
        # placeholder (replaced by the ExternalPolicy) so that it never asks for a model.
        kinds = list(scene.policies)
        if self.controlled != scene.reactor:
            kinds[scene.reactor] = self.reactor_policy
        kinds[self.controlled] = PolicyKind.CV
        self._policy_scene = dataclasses.replace(scene, policies=tuple(kinds))
        self.predictor: M2IPredictor | None = None
        if any(kinds[k] in LEARNED_KINDS for k in range(a) if k != scene.influencer):
            self.predictor = M2IPredictor.from_checkpoints(checkpoints)

        self.agent_names = scene.names
        self.horizon_steps = self.config.horizon_steps or scene.horizon_steps
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        limits = np.array([OBS_POSITION_LIMIT_M] * 2 + [OBS_SPEED_LIMIT_MPS] * 2 + [1.0, 1.0, 1.0], np.float32)
        low = -limits.copy()
        low[6] = 0.0
        self.observation_space = spaces.Box(np.tile(low, (a, 1)), np.tile(limits, (a, 1)), dtype=np.float32)

        self._loop: Generator | None = None
        self._view = LoopView()
        self._external: ExternalPolicy | None = None
        self._rollout: Rollout | None = None
        self._done = True
        self._hits = np.zeros((a, a), bool)  # pairs that have overlapped so far
        self._min_gap = np.full(a, np.inf)
        self._progress: RouteProgress | None = None
        self._progress_m = 0.0
        self._step_count = 0

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options:
            raise SpecError(f"reset: options: no options are supported, got {sorted(options)}")
        self._close_loop()
        learned = self.learned
        if learned.mode is ModeChoice.SAMPLE:  # the episode's sampling follows the reset seed
            learned = dataclasses.replace(learned, seed=int(self.np_random.integers(2**31)))
        reactor = None if self.controlled == self.scene.reactor else self.reactor_policy
        policies = make_policies(self._policy_scene, reactor, predictor=self.predictor, learned=learned)
        self._external = ExternalPolicy()
        policies[self.controlled] = self._external
        self._view = LoopView()
        self._loop = closed_loop(self.scene, policies, self.config, self._view)
        self._rollout = None
        self._advance(None)
        self._done = self._rollout is not None
        a = self.scene.num_agents
        self._hits = np.zeros((a, a), bool)
        self._min_gap = np.full(a, np.inf)
        self._step_count = 0
        self._progress_m = 0.0
        k, c = self._view.step, self.controlled
        route = self.scene.context.routes[c]
        position = np.array([self._view.tracks.x_m[c, k], self._view.tracks.y_m[c, k]])
        self._progress = None if route is None else RouteProgress(route, float(route.project(position)[0]))
        info, _ = self._info()
        return self._observation(), info

    def step(self, action):
        if self._loop is None:
            raise SpecError("step: call reset() first")
        if self._done:
            raise SpecError("step: the episode has ended (terminated or truncated); call reset() first")
        act = np.asarray(action, np.float64)
        if act.shape != (2,):
            raise SpecError(f"action: expected shape (2,) = (acceleration_mps2, steering_rad), got {act.shape}")
        act = np.clip(act, ACTION_LOW, ACTION_HIGH)
        self._external.set_action(float(act[0]), float(act[1]))  # type: ignore[union-attr]
        before = self._pose(self._view.step)
        self._advance([])
        self._step_count += 1
        progress = self._progress_step(before)
        self._progress_m += progress
        info, collided = self._info()
        truncated = self._rollout is not None
        terminated = collided
        self._done = terminated or truncated
        reward = progress - (self.collision_penalty if collided else 0.0)
        return self._observation(), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._view.tracks is None:
            raise SpecError("render: call reset() first")
        return self._frame()

    def close(self) -> None:
        self._close_loop()

    # ------------------------------------------------------------------ results
    @property
    def rollout(self) -> Rollout | None:
        """The finished episode's `Rollout` (after truncation at the horizon), else None."""
        return self._rollout

    # ------------------------------------------------------------------ internals
    def _close_loop(self) -> None:
        if self._loop is not None:
            self._loop.close()
            self._loop = None

    def _advance(self, answer: list | None) -> None:
        """Run the loop to its next per-step pause (answering learned rounds), or to its end."""
        assert self._loop is not None
        try:
            requests = self._loop.send(answer)
            while requests:  # a learned round (never empty); `[]` is the per-step pause
                requests = self._loop.send(act_batched(requests))
        except StopIteration as done:
            self._rollout = done.value

    def _pose(self, k: int) -> tuple[float, float, float]:
        c, t = self.controlled, self._view.tracks
        return float(t.x_m[c, k]), float(t.y_m[c, k]), float(t.heading_rad[c, k])

    def _progress_step(self, before: tuple[float, float, float]) -> float:
        x, y, _ = self._pose(self._view.step)
        if self._progress is not None:
            s0 = self._progress.s_m
            return self._progress.update(x, y)[0] - s0
        x0, y0, h0 = before
        return float((x - x0) * np.cos(h0) + (y - y0) * np.sin(h0))

    def _now(self) -> Tracks:
        """(A, 1) every agent's state at the current step (views of the loop's buffers)."""
        return self._view.tracks.upto(self._view.step).window(1)

    def _observation(self) -> np.ndarray:
        v, k, c = self._view.tracks, self._view.step, self.controlled
        x0, y0, h0 = self._pose(k)
        cos, sin = np.cos(h0), np.sin(h0)
        dx, dy = v.x_m[:, k] - x0, v.y_m[:, k] - y0
        vx, vy = v.vx_mps[:, k], v.vy_mps[:, k]
        dh = v.heading_rad[:, k] - h0
        obs = np.stack([cos * dx + sin * dy, -sin * dx + cos * dy, cos * vx + sin * vy, -sin * vx + cos * vy,
                        np.cos(dh), np.sin(dh), np.ones_like(dx)], axis=-1)  # (A, 7)
        obs[c, :2], obs[c, 3], obs[c, 4:6] = 0.0, 0.0, (1.0, 0.0)  # exact, not rounding noise
        obs[~v.valid[:, k]] = 0.0
        return np.clip(obs, self.observation_space.low, self.observation_space.high).astype(np.float32)

    def _info(self) -> tuple[dict[str, Any], bool]:
        """The info dict and whether the controlled agent overlaps another agent now."""
        scene, c, k = self.scene, self.controlled, self._view.step
        now = self._now()
        xy, heading, velocity, valid = now.xy_m, now.heading_rad, now.velocity_mps, now.valid  # (A, 1, ...)
        length, width = now.length_m, now.width_m
        hit = overlaps(xy, heading, length, width, valid)[:, :, 0]  # (A, A)
        self._hits |= hit
        gap = min_gap_m(xy, heading, length, width, valid)[c]  # (A,)
        self._min_gap = np.minimum(self._min_gap, gap)
        ttc = time_to_collision_s(xy, heading, velocity, length, width, valid, horizon_s=TTC_HORIZON_S)[c, :, 0]
        plan = self._view.plans[scene.reactor]
        collided = bool(hit[c].any())
        info = {
            "step": int(self._step_count),
            "t_s": float(self._view.t_s[k]),
            "collided": collided,
            "collisions": self._hits[c].copy(),
            "reactor_collided": bool(self._hits[scene.reactor].any()),
            "num_colliding_pairs": int(np.triu(self._hits, 1).sum()),
            "gap_m": gap.copy(),
            "min_gap_m": self._min_gap.copy(),
            "ttc_s": ttc.copy(),
            "min_ttc_s": float(ttc.min(initial=np.inf)),
            "progress_m": float(self._progress_m),
            "reactor_plan": {name: getattr(plan, name).copy()
                             for name in ("t_s", "x_m", "y_m", "heading_rad", "speed_mps")},
        }
        return info, collided

    def _frame(self) -> np.ndarray:
        """An RGB top-down view (north up) centred on the controlled agent."""
        import cv2

        v, k, c, scene = self._view.tracks, self._view.step, self.controlled, self.scene
        size, scale = RENDER_SIZE_PX, RENDER_SCALE_PX_PER_M
        cx, cy, _ = self._pose(k)

        def px(points: np.ndarray) -> np.ndarray:
            out = np.stack([(points[..., 0] - cx) * scale + size / 2, size / 2 - (points[..., 1] - cy) * scale], -1)
            return np.round(out).astype(np.int32)

        frame = np.full((size, size, 3), 40, np.uint8)
        road = scene.context.road
        for road_type, colour in ((RoadType.ROAD_EDGE, (200, 200, 200)), (RoadType.LANE_CENTER, (90, 90, 90))):
            for line in road.polylines_of_type(road_type):
                cv2.polylines(frame, [px(line)], False, colour, 1, cv2.LINE_AA)
        plan = self._view.plans.get(scene.reactor)
        if plan is not None:
            cv2.polylines(frame, [px(plan.xy_m)], False, (255, 170, 60), 1, cv2.LINE_AA)
        corners = box_corners(v.x_m[:, k], v.y_m[:, k], v.heading_rad[:, k], v.length_m, v.width_m)  # (A, 4, 2)
        for agent in range(scene.num_agents):
            if not v.valid[agent, k]:
                continue
            colour = (60, 200, 90) if agent == c else (255, 140, 0) if agent == scene.reactor else (90, 140, 230)
            cv2.fillPoly(frame, [px(corners[agent])], colour, cv2.LINE_AA)
            if self._hits[agent].any():
                cv2.polylines(frame, [px(corners[agent])], True, (230, 40, 40), 2, cv2.LINE_AA)
        return frame
