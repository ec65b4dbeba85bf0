"""Counterfactual variants of a synthetic scene: the same history, one agent's plan changed from
"now" on, and the oracle's answer to it.

A log shows one future; the oracle driver can give any number. For a scene of the generator, a
variant keeps everyone's 1.1 s of history, picks one agent of the interacting pair as the one
whose plan changes (the *condition agent*), replaces its future with a perturbed one and lets the
oracle drive everybody else from the current step on, so the other agent of the pair (the
*responder*) answers the changed plan as a reactive driver would. Training a plan-aware reactor on
these variants teaches it the very question users ask: "what would the other car do if this one
braked later, stopped, hesitated or went bolder?".

The perturbations mirror the closed-loop suite's (`studies/suite.py`), here on arc length along the
route: a delay or advance (the same time warp as `policies.perturbations.TimeShift`), a speed scale,
a stop at a distance ahead with a wait, a hard brake down to a speed with a hold, and a bolder or more
timid gap acceptance (the condition agent stays an oracle driver, with its critical gap scaled); with
`combined`, a delay and a speed scale at once, as a sweep's grid composes them (a late and slow oncoming
car crawls where neither alone takes it). The
scripted speed profiles are followed through a rate limit (braking at most `MAX_DECEL_MPS2`,
accelerating at most `MAX_ACCEL_MPS2`), so every variant is physically drivable. A variant whose
tracks are not clean (overlap, running off a route) is redrawn; after `MAX_DRAWS` the base scene's
own future is used (perturbation "none").

A variant `Scenario` has `interacting` = (responder, condition agent) and `tracks_to_predict` =
(responder,): only the responder reacted, so only it is a training target of the reactor model
(`features.training.reactor_samples`).

**Recovery variants** (`CounterfactualEpisodes(recovery=True)`, `generate --counterfactual K --recovery`) change
the responder's own recent past instead: from a drawn step up to 2 s before now it drives at a drawn offset
acceleration from its oracle speeds (`draw_recovery`: slower, as a hesitating learned reactor does, or faster),
everybody else answering it, and from now on the oracle drives it again; in half of them the condition agent's
future is also perturbed as above. A learned reactor in closed loop sees histories of its own making, off the
oracle's; these teach it the oracle's answer from such a state (it may still go first after slowing), so that a
hesitation does not read as the decision to yield.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from m2i_sim.errors import ScenarioError
from m2i_sim.scenario.relation_labels import label_pair
from m2i_sim.scenario.synthetic.generator import (DEFAULT_FAMILIES, WARMUP_STEPS, SceneSetup, Simulation,
                                                  episode_rng, generate_scene, physics_problem, simulate,
                                                  tracks_from_simulation)
from m2i_sim.scenario.synthetic.layouts import Family
from m2i_sim.scenario.synthetic.routes import RouteTables, route_tables
from m2i_sim.scenario.types import CURRENT_INDEX, DT_S, NUM_STEPS, Scenario

NOW_STEP = WARMUP_STEPS + CURRENT_INDEX  # the simulation step that is "now" in the recorded window
MAX_DECEL_MPS2 = 7.5  # the scripted profiles brake at most this hard (the oracle's limit is 8) ...
MAX_ACCEL_MPS2 = 3.0  # ... and accelerate at most this hard
RESUME_ACCEL_MPS2 = 2.5  # back to the original speeds after a stop or a brake
MAX_DRAWS = 12  # perturbations tried per variant before the base future is used
COUNTERFACTUAL_STREAM = 0xCF  # keeps a variant's random stream apart from its base scene's
RECOVERY_STREAM = 0xDA  # a recovery variant's stream, apart from both
RECOVERY_START_STEPS = (NOW_STEP - 20, NOW_STEP - 5)  # the responder's deviation starts 2 s to 0.5 s before now
RECOVERY_ACCEL_MPS2 = (-4.0, 2.0)  # its offset from the oracle's acceleration over that time


class PerturbationKind(enum.Enum):
    NONE = "none"  # the base scene's own future (every draw failed)
    DELAY = "delay"  # arrive `value` s later everywhere (negative: earlier), after a smooth transition
    SPEED_SCALE = "speed_scale"  # drive at `value` x the original speeds
    STOP = "stop"  # stop `value` m ahead, wait `extra` s, go on
    HARD_BRAKE = "hard_brake"  # from `start_s` after now, brake at `value` m/s^2 to `extra` m/s, hold 1 s, go on
    GAP_ACCEPTANCE = "gap_acceptance"  # an oracle driver whose critical gap is `value` x its own
    DELAY_AND_SPEED = "delay_and_speed"  # a delay of `value` s and `extra` x the speeds at once (a sweep's grid)


@dataclasses.dataclass(frozen=True)
class CounterfactualPerturbation:
    """One change of the condition agent's future (see `PerturbationKind` for the fields' meaning)."""

    kind: PerturbationKind
    value: float = 0.0
    extra: float = 0.0
    start_s: float = 0.0

    @property
    def name(self) -> str:
        if self.kind is PerturbationKind.NONE:
            return "none"
        return f"{self.kind.value}({self.value:g},{self.extra:g},{self.start_s:g})"


def draw_perturbation(rng: np.random.Generator) -> CounterfactualPerturbation:
    """A random perturbation, with the suite's ranges where it has the same kind."""
    kinds = (PerturbationKind.DELAY, PerturbationKind.SPEED_SCALE, PerturbationKind.STOP,
             PerturbationKind.HARD_BRAKE, PerturbationKind.GAP_ACCEPTANCE)
    kind = kinds[int(rng.integers(len(kinds)))]
    if kind is PerturbationKind.DELAY:
        return CounterfactualPerturbation(kind, value=float(rng.uniform(-1.5, 2.5)))
    if kind is PerturbationKind.SPEED_SCALE:
        return CounterfactualPerturbation(kind, value=float(rng.uniform(0.5, 1.4)))
    if kind is PerturbationKind.STOP:
        return CounterfactualPerturbation(kind, value=float(rng.uniform(5.0, 40.0)), extra=float(rng.uniform(0.5, 4.0)))
    if kind is PerturbationKind.HARD_BRAKE:
        return CounterfactualPerturbation(kind, value=float(rng.uniform(4.0, 7.0)), extra=float(rng.uniform(0.0, 5.0)),
                                          start_s=float(rng.uniform(0.0, 3.0)))
    bold = rng.uniform() < 0.5
    return CounterfactualPerturbation(kind, value=float(rng.uniform(0.2, 0.6) if bold else rng.uniform(1.5, 3.0)))


def draw_combined(rng: np.random.Generator) -> CounterfactualPerturbation:
    """A delay (or advance) and a speed scale at once, as a sweep's delay x speed grid composes them:
    together they reach the crawling or rushing plans that neither reaches alone."""
    return CounterfactualPerturbation(PerturbationKind.DELAY_AND_SPEED, value=float(rng.uniform(-1.5, 3.0)),
                                      extra=float(rng.uniform(0.5, 1.4)))


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _target_speeds(perturbation: CounterfactualPerturbation, t_s: np.ndarray, s_m: np.ndarray,
                   v_mps: np.ndarray) -> np.ndarray:
    """(F,) the speeds the perturbed plan aims for at future times `t_s` (seconds after now), from the
    original future arc lengths `s_m` and speeds `v_mps` ((F + 1,), now first)."""
    kind, future_t = perturbation.kind, np.concatenate([[0.0], t_s])
    if kind in (PerturbationKind.DELAY, PerturbationKind.DELAY_AND_SPEED):
        span = max(3.0, 2.5 * abs(perturbation.value))
        warped = future_t - perturbation.value * _smoothstep(future_t / span)  # (F + 1,) original time reached
        # the original arc length at the warped times (an advance reads past the end: the last speed held)
        s_warped = np.interp(warped, future_t, s_m) + v_mps[-1] * np.maximum(warped - future_t[-1], 0.0)
        scale = perturbation.extra if kind is PerturbationKind.DELAY_AND_SPEED else 1.0
        return scale * np.diff(s_warped) / DT_S
    if kind is PerturbationKind.SPEED_SCALE:
        return perturbation.value * v_mps[1:]
    return v_mps[1:].copy()  # STOP and HARD_BRAKE: the original speeds wherever the event does not cap them


def _follow(perturbation: CounterfactualPerturbation, s_now_m: float, v_now_mps: float, target_mps: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Rate-limited speeds and arc lengths ((F,) each, after now) that track `target_mps` under the
    perturbation's events (a stop ahead, a brake), within MAX_DECEL_MPS2 / MAX_ACCEL_MPS2."""
    steps = len(target_mps)
    s, v = np.empty(steps), np.empty(steps)
    s_prev, v_prev = s_now_m, v_now_mps
    stop_at_m = s_now_m + perturbation.value if perturbation.kind is PerturbationKind.STOP else np.inf
    stopped_at_s = reached_at_s = None
    accel_limit = MAX_ACCEL_MPS2
    for k in range(steps):
        t = (k + 1) * DT_S
        want = float(target_mps[k])
        if perturbation.kind is PerturbationKind.STOP:
            if stopped_at_s is None and s_prev >= stop_at_m - 0.3 and v_prev < 0.05:
                stopped_at_s = t
            if stopped_at_s is None:  # braking profile one step ahead, at 90% of the limit
                want = min(want, float(np.sqrt(2.0 * 0.9 * MAX_DECEL_MPS2 * max(stop_at_m - s_prev - v_prev * DT_S, 0.0))))
            elif t < stopped_at_s + perturbation.extra:
                want = 0.0
            else:
                accel_limit = RESUME_ACCEL_MPS2
        if perturbation.kind is PerturbationKind.HARD_BRAKE and t >= perturbation.start_s:
            if reached_at_s is None and v_prev <= perturbation.extra + 0.05:
                reached_at_s = t
            if reached_at_s is None or t < reached_at_s + 1.0:
                want = min(want, perturbation.extra)
            else:
                accel_limit = RESUME_ACCEL_MPS2
        decel = perturbation.value if perturbation.kind is PerturbationKind.HARD_BRAKE else MAX_DECEL_MPS2
        a = float(np.clip((want - v_prev) / DT_S, -decel, accel_limit))
        v_next = max(v_prev + a * DT_S, 0.0)
        s_prev, v_prev = s_prev + 0.5 * (v_prev + v_next) * DT_S, v_next
        s[k], v[k] = s_prev, v_prev
    return s, v


def perturbed_simulation(setup: SceneSetup, tables: RouteTables, base: Simulation, condition: int,
                         perturbation: CounterfactualPerturbation) -> Simulation:
    """Re-simulate from the current step with `condition`'s future changed; everybody else (the
    responder included) is driven by the oracle from the shared history on."""
    if perturbation.kind is PerturbationKind.NONE:
        return base
    history = Simulation(base.s_m[:NOW_STEP + 1].copy(), base.v_mps[:NOW_STEP + 1].copy())
    if perturbation.kind is PerturbationKind.GAP_ACCEPTANCE:
        gaps = setup.driver.critical_gap_s.copy()
        gaps[condition] *= perturbation.value
        bolder = dataclasses.replace(setup, driver=dataclasses.replace(setup.driver, critical_gap_s=gaps))
        return simulate(bolder, tables, num_steps=base.s_m.shape[0], history=history)
    steps = base.s_m.shape[0] - 1 - NOW_STEP
    t_s = DT_S * np.arange(1, steps + 1)
    s_orig, v_orig = base.s_m[NOW_STEP:, condition], base.v_mps[NOW_STEP:, condition]  # (F + 1,) now first
    target = _target_speeds(perturbation, t_s, s_orig, v_orig)
    s_future, v_future = _follow(perturbation, float(s_orig[0]), float(v_orig[0]), target)
    forced_s = np.concatenate([base.s_m[:NOW_STEP + 1, condition], s_future])
    forced_v = np.concatenate([base.v_mps[:NOW_STEP + 1, condition], v_future])
    return simulate(setup, tables, num_steps=base.s_m.shape[0], forced_s_m={condition: forced_s},
                    history=history, forced_v_mps={condition: forced_v})


@dataclasses.dataclass(frozen=True)
class RecoveryPerturbation:
    """The responder's speeds from `start_step` to now: the oracle's plus `offset_mps2` x the time since then."""

    start_step: int
    offset_mps2: float

    @property
    def name(self) -> str:
        return f"recovery({self.offset_mps2:.2f},{self.start_step - NOW_STEP})"


def draw_recovery(rng: np.random.Generator) -> RecoveryPerturbation:
    return RecoveryPerturbation(int(rng.integers(RECOVERY_START_STEPS[0], RECOVERY_START_STEPS[1] + 1)),
                                float(rng.uniform(*RECOVERY_ACCEL_MPS2)))


def recovered_simulation(setup: SceneSetup, tables: RouteTables, base: Simulation, responder: int,
                         change: RecoveryPerturbation) -> Simulation:
    """Re-simulate from `change.start_step` with the responder's speeds offset up to now (everybody else
    answering), then let the oracle drive everyone, the responder included, from now on."""
    start = change.start_step
    t_s = DT_S * np.arange(1, NOW_STEP - start + 1)  # (W,) after the deviation's start
    v = np.maximum(base.v_mps[start + 1:NOW_STEP + 1, responder] + change.offset_mps2 * t_s, 0.0)  # (W,)
    v_prev = np.concatenate([[base.v_mps[start, responder]], v[:-1]])
    s = base.s_m[start, responder] + np.cumsum(0.5 * (v_prev + v) * DT_S)  # (W,) trapezoidal, as the oracle
    forced_s = np.concatenate([base.s_m[:start + 1, responder], s])  # (NOW_STEP + 1,)
    forced_v = np.concatenate([base.v_mps[:start + 1, responder], v])
    history = Simulation(base.s_m[:start + 1].copy(), base.v_mps[:start + 1].copy())
    past = simulate(setup, tables, num_steps=NOW_STEP + 1, forced_s_m={responder: forced_s}, history=history,
                    forced_v_mps={responder: forced_v})  # (NOW_STEP + 1, A): the changed past
    return simulate(setup, tables, num_steps=base.s_m.shape[0], history=past)


def counterfactual_scene(family: Family, rng: np.random.Generator, scene_seed: int, variant: int,
                         variant_rng: np.random.Generator, recovery: bool = False,
                         combined: bool = False) -> Scenario:
    """Variant `variant` (>= 1) of the scene `generate_scene(family, rng, scene_seed)` would make
    (`combined`: its perturbation a delay and a speed scale at once, `draw_combined`)."""
    draw_one = draw_combined if combined else draw_perturbation
    base_scene, setup = generate_scene(family, rng, scene_seed)
    tables = route_tables(family)
    base = simulate(setup, tables)  # the simulation behind base_scene (deterministic)
    route_end_m = np.array([tables.routes[r].length_m for r in setup.route_index]) - 1.0
    for draw in range(MAX_DRAWS + 1):
        condition = int(setup.pair[int(variant_rng.integers(2))])
        responder = setup.pair[0] if condition == setup.pair[1] else setup.pair[1]
        perturbation = (draw_one(variant_rng) if draw < MAX_DRAWS
                        else CounterfactualPerturbation(PerturbationKind.NONE))
        if recovery and draw < MAX_DRAWS:  # the responder's past changed; in half of them the condition's future too
            change = draw_recovery(variant_rng)
            if variant_rng.uniform() < 0.5:
                perturbation = CounterfactualPerturbation(PerturbationKind.NONE)
            start = recovered_simulation(setup, tables, base, responder, change)
            name = change.name if perturbation.kind is PerturbationKind.NONE else f"{change.name}+{perturbation.name}"
        else:
            start, name = base, perturbation.name
        sim = perturbed_simulation(setup, tables, start, condition, perturbation)
        if (sim.s_m.max(axis=0) > route_end_m).any():
            continue
        tracks = tracks_from_simulation(setup, tables, sim)
        if physics_problem(tracks) is not None:
            continue
        order = np.array([responder, condition], np.int64)
        return dataclasses.replace(
            base_scene, tracks=tracks, interacting=order, tracks_to_predict=order[:1],
            relation=label_pair(tracks, responder, condition, CURRENT_INDEX),
            scenario_id=f"{base_scene.scenario_id}-cf{variant}",
            source=f"{base_scene.source}/{'recovery' if recovery else 'counterfactual'}-{variant}/{name}")
    raise ScenarioError(f"counterfactual variant {variant} of seed {scene_seed}: even the base future is not clean")


def variant_rng(episode_seed: int, variant: int, recovery: bool = False) -> np.random.Generator:
    stream = RECOVERY_STREAM if recovery else COUNTERFACTUAL_STREAM
    return np.random.default_rng(np.random.SeedSequence([0x6D3269, episode_seed, stream, variant]))


@dataclasses.dataclass(frozen=True)
class CounterfactualEpisodes:
    """A picklable `episode seed -> Scenario` maker: variant `variant` of the scene that
    `SyntheticEpisodes(families)` makes for the same seed. A dataset of them with the same seed,
    episodes and splits as a base dataset pairs scene for scene with it (the same train / val
    membership), so `m2i-sim train reactor --counterfactual-data` can add it to the base's training."""

    families: tuple[Family, ...] = DEFAULT_FAMILIES
    variant: int = 1
    recovery: bool = False  # the responder's own recent past changed (see the module docstring)
    combined: bool = False  # the condition agent's future delayed and speed-scaled at once (`draw_combined`)

    def __post_init__(self) -> None:
        if isinstance(self.variant, bool) or not isinstance(self.variant, int) or self.variant < 1:
            raise ScenarioError(f"counterfactual variant: expected an int >= 1, got {self.variant!r}")
        if not self.families:
            raise ScenarioError("families: at least one family is needed")
        for name in ("recovery", "combined"):
            if not isinstance(getattr(self, name), bool):
                raise ScenarioError(f"{name}: expected a bool, got {getattr(self, name)!r}")

    def __call__(self, episode_seed: int) -> Scenario:
        rng = episode_rng(episode_seed)
        family = self.families[int(rng.integers(len(self.families)))]
        return counterfactual_scene(family, rng, episode_seed, self.variant,
                                    variant_rng(episode_seed, self.variant, self.recovery), self.recovery,
                                    self.combined)

    def config(self) -> dict[str, object]:
        config: dict[str, object] = {"families": [f.value for f in self.families], "warmup_steps": WARMUP_STEPS,
                                     "counterfactual_variant": self.variant, "num_steps": NUM_STEPS}
        if self.recovery:  # only when set: a plain variant dataset's config is as before
            config["counterfactual_recovery"] = True
        if self.combined:  # likewise
            config["counterfactual_combined"] = True
        return config
