"""What a learned replan costs before its features: the observation the closed loop hands the policy and
the policy's 11-step window from it, by scene and step, one thread.

    python benchmarks/bench_replan_overhead.py [--repeats 3000] [--specs unprotected_left womd/pedestrian_crossing]

For each spec it rolls the scene out once (constant-velocity reactor) to fill the loop's buffers, then
times, at the first replan, the middle step and the last step, `sim.rollout._observation` (views of the
buffers up to the step) followed by `LearnedPolicy.window` (`features.window_from_states`: the last 11
steps to float32, validated): the median over `--repeats` calls, microseconds. The cost should not grow
with the step: a replan copies no history.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from m2i_sim.policies.learned import LearnedPolicyConfig, M2IReactorPolicy  # noqa: E402
from m2i_sim.predict.m2i import M2IPredictor  # noqa: E402
from m2i_sim.sim.rollout import _observation, rollout  # noqa: E402
from m2i_sim.sim.scene import PolicyKind  # noqa: E402
from m2i_sim.sim.scene_policies import make_policies  # noqa: E402
from m2i_sim.sim.spec import load_spec  # noqa: E402
from timing import timed  # noqa: E402  (benchmarks/timing.py)

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def overhead_us(spec: str, predictor: M2IPredictor, repeats: int) -> tuple[int, list[tuple[int, float]]]:
    """(agents, [(step, median microseconds of observation + window)]) at three steps of the spec."""
    scene = load_spec(SCENARIOS / f"{spec}.toml")
    result = rollout(scene, make_policies(scene, PolicyKind.CV))
    arc_length = np.full(result.tracking_error_m.shape, np.nan)
    policy = M2IReactorPolicy(predictor, LearnedPolicyConfig())
    policy.reset(scene.context, scene.reactor)
    plans = {scene.influencer: scene.influencer_plan}
    last = result.tracks.num_steps - 2
    out = []
    for step in (scene.current_index, (scene.current_index + last) // 2, last):
        def replan_prefix(step: int = step) -> object:
            obs = _observation(step, 0.0, result.tracks, arc_length, plans, scene.influencer)
            return policy.window(obs, scene.influencer)

        out.append((step, 1e6 * statistics.median(timed(replan_prefix, repeats, warmup=50))))
    return scene.num_agents, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3000)
    parser.add_argument("--specs", nargs="+", default=["unprotected_left", "womd/pedestrian_crossing"])
    args = parser.parse_args()
    predictor = M2IPredictor.from_checkpoints()
    print(f"observation + window, median us over {args.repeats} calls")
    for spec in args.specs:
        agents, steps = overhead_us(spec, predictor, args.repeats)
        print(f"  {spec:28s} A={agents:3d}  " + "  ".join(f"step {s:3d}: {us:6.1f} us" for s, us in steps))


if __name__ == "__main__":
    main()
