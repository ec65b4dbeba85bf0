"""The policies of a scene's agents, from their `PolicyKind`s."""

from __future__ import annotations

from m2i_sim.errors import SpecError
from m2i_sim.policies.idm import IdmPolicy
from m2i_sim.policies.learned import (
    LearnedPolicyConfig,
    M2IReactorPolicy,
    MarginalPolicy,
)
from m2i_sim.policies.oracle import OraclePolicy, OracleTraffic
from m2i_sim.policies.scripted import ConstantVelocityPolicy, LogPolicy
from m2i_sim.policies.types import Policy
from m2i_sim.predict.m2i import M2IPredictor
from m2i_sim.sim.scene import PolicyKind, SimScene


def make_policies(scene: SimScene, reactor: PolicyKind | None = None, *, predictor: M2IPredictor | None = None,
                  learned: LearnedPolicyConfig | None = None) -> dict[int, Policy]:
    """A fresh policy per agent (policies keep per-rollout state: make new ones for each rollout).

    `reactor` overrides the reactor's policy from the scene; the influencer is left out (the
    rollout scripts it). Learned policies need `predictor`; all oracle agents share one
    `OracleTraffic`.
    """
    kinds = list(scene.policies)
    if reactor is not None:
        kinds[scene.reactor] = reactor
    drivers = tuple(a for a, kind in enumerate(kinds) if kind is PolicyKind.ORACLE and a != scene.influencer)
    traffic = OracleTraffic(scene.context, drivers) if drivers else None
    out: dict[int, Policy] = {}
    for agent, kind in enumerate(kinds):
        if agent == scene.influencer:
            continue
        if kind in (PolicyKind.M2I, PolicyKind.MARGINAL) and predictor is None:
            raise SpecError(f"policy: {kind.value} for {scene.names[agent]} needs a predictor (checkpoints)")
        if kind is PolicyKind.M2I:
            out[agent] = M2IReactorPolicy(predictor, learned)  # type: ignore[arg-type]
        elif kind is PolicyKind.MARGINAL:
            out[agent] = MarginalPolicy(predictor, learned)  # type: ignore[arg-type]
        elif kind is PolicyKind.ORACLE:
            out[agent] = OraclePolicy(traffic)
        elif kind is PolicyKind.IDM:
            desired = (float(scene.context.synthetic.setup.driver.desired_speed_mps[agent])
                       if scene.context.synthetic is not None else None)
            out[agent] = IdmPolicy(desired)
        elif kind is PolicyKind.CV:
            out[agent] = ConstantVelocityPolicy()
        elif kind is PolicyKind.LOG:
            if scene.log is None:
                raise SpecError(f"policy: log for {scene.names[agent]} needs a recorded scene")
            out[agent] = LogPolicy(scene.log, agent, scene.current_index, scene.dt_s)
    return out
