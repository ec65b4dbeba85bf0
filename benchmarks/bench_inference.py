"""M2I inference speed on one CPU thread, on real (synthetic) scenes with random-init models.

    python benchmarks/bench_inference.py [--preset cpu|paper] [--scenes 4] [--repeats 30] [--pairs 16]
        [--replan-repeats 50] [--checkpoints DIR | --random-replan]

First, what the closed loop pays per replan (medians over `--replan-repeats` calls, milliseconds):
  plan-aware reactor, batch 1 (`Reactor.PLAN_AWARE`, `--reactor plan_aware`): features (`build_sample`
      with the reactor's conditional feature config and the plan as the influencer future), model
      (`reactor_model.respond` on the collated batch: samples and relation in one forward), total
      (`M2IPredictor.responses([query])`: features, collate, respond, back to the scene frame), and
      policy: the whole replan of a plan-aware `M2IReactorPolicy` through `act_batched` (window,
      query, the forward, the mode check and the plan; spec scenes only, at their first step);
  conditional / marginal query, batch 1: `M2IPredictor.conditionals([query])` / `marginals([query])` on a
      live window (`window_from_scenario`; the influencer's true future is the plan), split into
      features (`build_sample`), model (`predict` on the collated batch) and the whole call (features,
      collate, predict, back to the scene frame); and gated, the paper reactor's replan
      (`Reactor.PAPER`, as `act_batched` makes it): one `prepare_sample` of the reactor, the relation call
      and the conditional call finished from it. The shipped checkpoints by default (their goal NMS is
      that of a trained model); `--checkpoints DIR` for others (the plan-aware columns need its
      reactor.pt, else they show "-"), `--random-replan` for random weights (a random plan-aware reactor
      of the conditional model's size included; the only choice with `--preset paper`). Scenes: the
      specs in scenarios/ when the sim layer loads them, plus `--scenes` synthetic ones.
Then (p50 / p90 over repeats, milliseconds, random-init models):
  relation+conditional, with features: build the relation sample and the reactor's conditional sample
      (true influencer future), collate, both `predict` calls, batch 1 each.
  relation+conditional, model only: the same two `predict` calls on pre-built batches.
  M2I predict_pair: relation -> influencer marginal -> N = 6 reactor conditionals in one batch ->
      selector (relation forced to non-NONE so the conditional branch always runs).
  predict_pairs throughput: `--pairs` pairs in one call (one forward per model), pairs per second.
Random weights give the same cost as trained ones (goal NMS aside), so those need no checkpoint.
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import statistics
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from m2i_sim.features import (FeatureConfig, build_sample, collate, prepare_sample,  # noqa: E402
                              window_from_scenario)
from m2i_sim.features.training import ground_truth_future  # noqa: E402
from m2i_sim.features.vectors import NUM_CHANNELS  # noqa: E402
from m2i_sim.models import ModelConfig, ReactorPredictor, RelationPredictor, TrajectoryPredictor  # noqa: E402
from m2i_sim.policies.learned import LearnedPolicyConfig, M2IReactorPolicy, Reactor, act_batched  # noqa: E402
from m2i_sim.policies.types import Observation  # noqa: E402
from m2i_sim.predict import M2IPredictor  # noqa: E402
from m2i_sim.predict.m2i import ConditionalQuery, MarginalQuery  # noqa: E402
from m2i_sim.scenario.synthetic.generator import generate_episode  # noqa: E402
from m2i_sim.scenario.types import NUM_FUTURE_STEPS, Relation  # noqa: E402
from m2i_sim.training.torch_threads import one_torch_thread  # noqa: E402
from timing import p50_p90_ms, timed  # noqa: E402  (benchmarks/timing.py)


def percentiles_ms(samples_s: list[float]) -> str:
    p50, p90 = p50_p90_ms(samples_s)
    return f"p50 {p50:7.2f} ms   p90 {p90:7.2f} ms"


def median_ms(samples_s: list[float]) -> float:
    return 1000.0 * statistics.median(samples_s)


def policy_replan(predictor: M2IPredictor, spec: object) -> Callable[[], object]:
    """One replan of a plan-aware m2i policy at the spec's first step, as the
    closed loop makes it (`act_batched`); the observation holds the spec's history and influencer plan."""
    h = spec.history
    obs = Observation(spec.current_index, 0.0, h.upto(spec.current_index),
                      {spec.influencer: spec.influencer_plan}, spec.influencer)
    policy = M2IReactorPolicy(predictor, LearnedPolicyConfig(reactor=Reactor.PLAN_AWARE))
    policy.reset(spec.context, spec.reactor)
    return lambda: act_batched([(policy, obs)])


Query = tuple[str, ConditionalQuery, MarginalQuery, object]  # (name, conditional, marginal, the spec or None)


def spec_queries() -> list[Query]:
    """Live-window queries of the specs in scenarios/ (the reactor given the influencer's plan), with the
    spec; [] when the sim layer cannot load them here."""
    try:
        from m2i_sim.sim.spec import load_spec
    except Exception as error:  # noqa: BLE001 (the sim layer is optional for this benchmark)
        print(f"(no spec scenes: {type(error).__name__}: {error})")
        return []
    from m2i_sim.features import window_from_states

    out = []
    root = Path(__file__).resolve().parent.parent / "scenarios"
    for path in sorted(glob.glob(str(root / "*.toml"))):
        try:
            spec = load_spec(path)
        except Exception as error:  # noqa: BLE001
            print(f"(skipping {Path(path).name}: {type(error).__name__}: {error})")
            continue
        h = spec.history
        window = window_from_states(h, spec.context.road, interacting=(spec.reactor, spec.influencer))
        future, covered = spec.influencer_plan.positions_at(0.1 * np.arange(1, NUM_FUTURE_STEPS + 1))
        out.append((Path(path).stem, ConditionalQuery(window, spec.reactor, spec.influencer, future, covered),
                    MarginalQuery(window, spec.reactor, spec.influencer), spec))
    return out


def replan_costs(predictor: M2IPredictor, queries: list[Query], repeats: int) -> None:
    """Median ms per batch-1 call: the plan-aware reactor (features, model, whole call, policy replan), the
    paper's conditional and marginal (features, model, whole call) and its gated replan."""
    cf, mf, rf = predictor.conditional_features, predictor.marginal_features, predictor.reactor_features
    rows = []
    for name, cq, mq, spec in queries:
        def cond_features(q: ConditionalQuery = cq, config: FeatureConfig | None = cf) -> object:
            return build_sample(q.scene, q.reactor, config, influencer_future_xy_m=np.asarray(q.influencer_future_xy_m),
                                influencer_future_valid=q.influencer_future_valid, other=q.influencer)

        def marg_features(q: MarginalQuery = mq) -> object:
            return build_sample(q.scene, q.agent, mf, other=q.other)

        def gated(q: ConditionalQuery = cq) -> None:  # what the paper reactor's replan runs (act_batched)
            base = prepare_sample(q.scene, q.reactor, predictor.relation_features, other=q.influencer)
            predictor.relation_log_probs([(q.scene, (q.reactor, q.influencer))], [base])
            predictor.conditionals([q._replace(base=base)])

        plan_aware = [math.nan] * 4  # features, model, total, policy
        if predictor.has_reactor:
            reactor_batch = collate([cond_features(config=rf)], rf)
            plan_aware[:3] = [median_ms(timed(lambda: cond_features(config=rf), repeats)),
                              median_ms(timed(lambda b=reactor_batch: predictor.reactor_model.respond(b), repeats)),
                              median_ms(timed(lambda q=cq: predictor.responses([q]), repeats))]
            if spec is not None:
                plan_aware[3] = median_ms(timed(policy_replan(predictor, spec), repeats))
        cond_batch, marg_batch = collate([cond_features()], cf), collate([marg_features()], mf)
        goals = int(cond_batch.goal_mask.sum())
        rows.append((name, goals, *plan_aware,
                     median_ms(timed(cond_features, repeats)),
                     median_ms(timed(lambda b=cond_batch: predictor.conditional_model.predict(b), repeats)),
                     median_ms(timed(lambda q=cq: predictor.conditionals([q]), repeats)),
                     median_ms(timed(marg_features, repeats)),
                     median_ms(timed(lambda b=marg_batch: predictor.marginal_model.predict(b), repeats)),
                     median_ms(timed(lambda q=mq: predictor.marginals([q]), repeats)),
                     median_ms(timed(gated, repeats))))
    print(f"closed-loop replan, batch 1, median ms over {repeats} calls (features = build_sample, model = the"
          f" forward, total = the whole M2IPredictor call; plan-aware: model = reactor_model.respond, total ="
          f" responses, policy = a default m2i policy's replan through act_batched; gated = the paper reactor's"
          f" relation + conditional on one prepared sample):")
    if not predictor.has_reactor:
        print("  (no plan-aware reactor (reactor.pt) in these checkpoints: its columns show -)")

    def cells(ms: list[float]) -> str:
        widths = (20, 6, 6, 6, 21, 6, 6, 18, 6, 6, 6)  # under the headers below
        c = [f"{v:{w}.2f}" if not math.isnan(v) else f"{'-':>{w}s}" for v, w in zip(ms, widths)]
        return f"{' '.join(c[:4])} | {' '.join(c[4:7])} | {' '.join(c[7:10])} | {c[10]}"

    print(f"  {'scene':30s} {'goals':>5s} | {'plan-aware: features':>20s} {'model':>6s} {'total':>6s} {'policy':>6s} | "
          f"{'conditional: features':>21s} {'model':>6s} {'total':>6s} | "
          f"{'marginal: features':>18s} {'model':>6s} {'total':>6s} | {'gated':>6s}")
    for name, goals, *ms in rows:
        print(f"  {name:30s} {goals:5d} | {cells(ms)}")
    if len(rows) > 1:
        med = []
        for i in range(11):
            values = [r[2 + i] for r in rows if not math.isnan(r[2 + i])]
            med.append(statistics.median(values) if values else math.nan)
        print(f"  {'median over scenes':30s} {'':5s} | {cells(med)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--pairs", type=int, default=16)
    parser.add_argument("--replan-repeats", type=int, default=50)
    parser.add_argument("--checkpoints", type=Path, default=None,
                        help="checkpoint directory for the replan costs (default: the shipped checkpoints)")
    parser.add_argument("--random-replan", action="store_true", help="random-init models for the replan costs")
    args = parser.parse_args()
    one_torch_thread()
    torch.manual_seed(0)

    make_features = FeatureConfig.paper if args.preset == "paper" else FeatureConfig.cpu
    make_model = ModelConfig.paper if args.preset == "paper" else ModelConfig.cpu
    marginal_f, conditional_f = make_features(conditional=False), make_features(conditional=True)
    marginal_c = make_model(vector_channels=NUM_CHANNELS, raster_channels=marginal_f.raster_channels)
    conditional_c = make_model(vector_channels=NUM_CHANNELS, raster_channels=conditional_f.raster_channels)
    relation = RelationPredictor(marginal_c).eval()
    marginal = TrajectoryPredictor(marginal_c).eval()
    conditional = TrajectoryPredictor(conditional_c).eval()
    reactor = ReactorPredictor(conditional_c).eval()  # the plan-aware reactor: the conditional model's size
    predictor = M2IPredictor(relation, marginal, conditional, marginal_f, marginal_f, conditional_f,
                             reactor_model=reactor, reactor_features=conditional_f)
    params = sum(p.numel() for p in conditional.parameters())
    scenes = [generate_episode(seed) for seed in range(args.scenes)]
    print(f"preset {args.preset}: {params / 1e3:.0f}k parameters per trajectory model, {args.scenes} scenes, "
          f"{args.repeats} repeats, torch threads {torch.get_num_threads()}")

    # pairs as (scene, influencer, reactor): the true relation when interactive, else interacting order
    pairs = []
    for scene in scenes:
        rel = scene.relation
        a, b = scene.interacting.tolist()
        pairs.append((scene, *((rel.influencer, rel.reactor) if rel is not None and not rel.is_none else (a, b))))

    # --- what one closed-loop replan costs (batch 1)
    replan_predictor = predictor
    if not args.random_replan and args.preset == "cpu":
        replan_predictor = M2IPredictor.from_checkpoints(args.checkpoints)
    print(f"replan models: {'random init' if replan_predictor is predictor else replan_predictor.checkpoint_dir}")
    queries = spec_queries()
    for scene, inf, rea in pairs:
        future, valid = ground_truth_future(scene, inf)
        window = window_from_scenario(scene)
        queries.append((scene.source, ConditionalQuery(window, rea, inf, future, valid),
                        MarginalQuery(window, rea, inf), None))
    replan_costs(replan_predictor, queries, args.replan_repeats)
    print()
    counter = iter(range(10**9))

    def with_features() -> None:
        scene, inf, rea = pairs[next(counter) % len(pairs)]
        future, valid = ground_truth_future(scene, inf)
        a, b = scene.interacting.tolist()
        relation.predict(collate([build_sample(scene, a, marginal_f, other=b)], marginal_f))
        conditional.predict(collate([build_sample(scene, rea, conditional_f, influencer_future_xy_m=future,
                                                  influencer_future_valid=valid, other=inf)], conditional_f))

    prebuilt = []
    for scene, inf, rea in pairs:
        future, valid = ground_truth_future(scene, inf)
        a, b = scene.interacting.tolist()
        prebuilt.append((collate([build_sample(scene, a, marginal_f, other=b)], marginal_f),
                         collate([build_sample(scene, rea, conditional_f, influencer_future_xy_m=future,
                                               influencer_future_valid=valid, other=inf)], conditional_f)))

    def model_only() -> None:
        rel_batch, cond_batch = prebuilt[next(counter) % len(prebuilt)]
        relation.predict(rel_batch)
        conditional.predict(cond_batch)

    def build_only() -> None:
        scene, inf, rea = pairs[next(counter) % len(pairs)]
        future, valid = ground_truth_future(scene, inf)
        build_sample(scene, rea, conditional_f, influencer_future_xy_m=future, influencer_future_valid=valid, other=inf)

    def m2i_pair() -> None:
        scene, inf, rea = pairs[next(counter) % len(pairs)]
        predictor.predict_pair(scene, relation_override=Relation(inf, rea))

    def m2i_pair_predicted() -> None:
        scene, _, _ = pairs[next(counter) % len(pairs)]
        predictor.predict_pair(scene)

    cond6 = collate([build_sample(pairs[0][0], pairs[0][2], conditional_f,
                                  influencer_future_xy_m=ground_truth_future(pairs[0][0], pairs[0][1])[0],
                                  other=pairs[0][1])] * 6, conditional_f)

    print(f"relation+conditional, with features, batch 1:  {percentiles_ms(timed(with_features, args.repeats))}")
    print(f"relation+conditional, model only, batch 1:     {percentiles_ms(timed(model_only, args.repeats))}")
    print(f"one conditional sample build:                  {percentiles_ms(timed(build_only, args.repeats))}")
    print(f"conditional forward, batch 6 (model only):     "
          f"{percentiles_ms(timed(lambda: conditional.predict(cond6), args.repeats))}")
    print(f"M2I predict_pair (influencer given, N=6):      {percentiles_ms(timed(m2i_pair, args.repeats))}")
    print(f"M2I predict_pair (relation predicted):         {percentiles_ms(timed(m2i_pair_predicted, args.repeats))}")

    items = [(pairs[i % len(pairs)][0], None) for i in range(args.pairs)]
    overrides = [Relation(*pairs[i % len(pairs)][1:]) for i in range(args.pairs)]
    runs = timed(lambda: predictor.predict_pairs(items, relation_override=overrides), max(3, args.repeats // 10))
    print(f"predict_pairs, {args.pairs} pairs in one call:          "
          f"{args.pairs / statistics.median(runs):7.1f} pairs/s ({1000 * statistics.median(runs):.0f} ms per call)")


if __name__ == "__main__":
    main()
