"""The `m2i-sim` command: argument parsing only; the work is done by the library."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from m2i_sim import __version__
from m2i_sim.errors import M2ISimError, SpecError


def _generate(args: argparse.Namespace) -> int:
    from m2i_sim.scenario.dataset import describe, generate_dataset
    from m2i_sim.scenario.synthetic.generator import (
        DEFAULT_FAMILIES,
        GENERATOR_VERSION,
        SyntheticEpisodes,
    )
    from m2i_sim.scenario.synthetic.layouts import Family

    families = tuple(Family.parse(name) for name in args.families) if args.families else DEFAULT_FAMILIES
    maker = SyntheticEpisodes(families)
    if args.counterfactual is not None:
        from m2i_sim.scenario.synthetic.counterfactual import CounterfactualEpisodes

        maker = CounterfactualEpisodes(families, variant=args.counterfactual, recovery=args.recovery,
                                       combined=args.combined)
    elif args.recovery or args.combined:
        raise SpecError(f"{'--recovery' if args.recovery else '--combined'}: only with --counterfactual K")
    manifest = generate_dataset(
        args.out, args.episodes, args.seed, maker, shard_size=args.shard_size, workers=args.workers,
        resume=args.resume, config=maker.config(), generator_version=GENERATOR_VERSION,
        progress=not args.quiet)
    print(describe(manifest))
    print(f"dataset written to {args.out}")
    return 0


def _convert_womd(args: argparse.Namespace) -> int:
    from m2i_sim.scenario.dataset import describe
    from m2i_sim.scenario.womd.convert import convert_womd

    try:
        manifest = convert_womd(args.inputs, args.out, interactive_only=args.interactive_only,
                                shard_size=args.shard_size, split=args.split, keep_duplicates=args.keep_duplicates,
                                workers=args.workers, progress=not args.quiet)
    except KeyboardInterrupt:
        print(f"m2i-sim: interrupted; nothing was written to {args.out} (a conversion does not resume)",
              file=sys.stderr)
        return 130
    print(describe(manifest))
    print(f"dataset written to {args.out}")
    return 0


def _describe(args: argparse.Namespace) -> int:
    from m2i_sim.scenario.dataset import describe, read_manifest

    print(describe(read_manifest(args.data)))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from m2i_sim.studies.evaluation import evaluate, format_tables, write_json_atomic

    result = evaluate(args.data, None if args.split == "all" else args.split, checkpoints=args.checkpoints, limit=args.limit, progress=not args.quiet)
    print(format_tables(result))
    write_json_atomic(args.json, result)
    print(f"metrics written to {args.json}")
    return 0


def _learned_config(args: argparse.Namespace):
    from m2i_sim.policies.learned import LearnedPolicyConfig, ModeChoice, Reactor, RouteChoice

    return LearnedPolicyConfig(replan_hz=getattr(args, "replan_hz", 2.0), seed=getattr(args, "seed_modes", 0),
                               mode=ModeChoice(args.mode), gate_by_relation=not args.no_relation_gate,
                               reactor=Reactor(args.reactor), route_choice=RouteChoice(args.route_choice),
                               clear_of_leaders=not args.no_leader_guard)


def _add_learned_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mode", default="clear_of_plans", choices=("clear_of_plans", "most_likely", "sample"),
                        help="which predicted mode a learned reactor drives: the most likely one clear of the "
                             "influencer's plan (default), the most likely, or one sampled (seeded)")
    parser.add_argument("--reactor", default="plan_aware", choices=("paper", "plan_aware"),
                        help="m2i: the plan-aware reactor model (reactor.pt), one forward per replan (default), or "
                             "the paper's relation gate + conditional predictor")
    parser.add_argument("--no-relation-gate", action="store_true",
                        help="m2i --reactor paper: always condition on the influencer (skip the relation gate)")
    parser.add_argument("--no-leader-guard", action="store_true",
                        help="--mode clear_of_plans: do not keep the plan behind the agents ahead on the route "
                             "(only clear of the influencer's plan)")
    parser.add_argument("--route-choice", default="given", choices=("given", "by_modes"),
                        help="a learned reactor drives its given route (default; on a real scene the one its log "
                             "follows), or, where the scene offers candidate routes (a real scene: the lane graph's "
                             "branches from the reactor's lane), the one its chosen mode follows")


def _rollout(args: argparse.Namespace) -> int:
    from m2i_sim.atomic_write import write_json_atomically
    from m2i_sim.sim.scene import PolicyKind
    from m2i_sim.sim.spec import load_spec
    from m2i_sim.sim.types import RolloutConfig, Tracking
    from m2i_sim.studies.report import ROLLOUT_COLUMNS, table
    from m2i_sim.studies.single_rollout import rollout_with_reference

    scene = load_spec(args.spec)
    kind = PolicyKind.parse(args.policy)
    predictor = None
    if kind in (PolicyKind.M2I, PolicyKind.MARGINAL):
        from m2i_sim.predict.m2i import M2IPredictor
        from m2i_sim.training.torch_threads import one_torch_thread

        one_torch_thread()  # batch-1 replanning: threads cost more than they bring

        predictor = M2IPredictor.from_checkpoints(args.checkpoints)
    config = RolloutConfig(tracking=Tracking.PERFECT if args.perfect_tracking else Tracking.CONTROLLER)
    run = rollout_with_reference(scene, kind, config, predictor=predictor, learned=_learned_config(args))
    result, score = run.result, run.score.as_dict()
    steps = result.tracks.num_steps - result.current_index - 1
    print(f"{scene.name}: {scene.names[scene.influencer]} (influencer, scripted) -> "
          f"{scene.names[scene.reactor]} (reactor, {kind.value}); {steps} steps "
          f"in {result.wall_time_s:.2f} s ({score['real_time_factor']:.0f}x real time)")
    if run.reference_kind is PolicyKind.LOG:
        print("fidelity vs the log: on a real scene the reference (the 'oracle' columns) is the reactor's logged "
              "track (the oracle on a real map is a model; `sweep --oracle` uses it and checks it against the log)")
    print(table([{"policy": kind.value, **score}], ROLLOUT_COLUMNS))
    for step, kind_name, text in run.timeline():
        print(f"  t = {result.t_s[step]:5.1f} s  {kind_name}: {text}")
    hidden = len(result.events) - len(run.shown_events)
    if hidden:
        print(f"  (+{hidden} events among log-replayed agents only, as in the log; all are in --json)")
    if args.json:
        write_json_atomically(args.json, {"spec": str(args.spec), "scene": scene.name, "policy": kind.value,
                                          "metrics": score, "events": [vars(e) | {"kind": e.kind.value}
                                                                       for e in result.events]})
        print(f"metrics written to {args.json}")
    if args.rrd:
        from m2i_sim.viz.recording import write_recording

        write_recording(args.rrd, scene.context.road, run.runs, traffic_lights=scene.context.traffic_lights)
        print(f"recording written to {args.rrd} (open it with: m2i-sim view {args.rrd})")
    return 0


def _suite(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from m2i_sim.atomic_write import write_json_atomically
    from m2i_sim.sim.scene import PolicyKind
    from m2i_sim.studies.report import suite_table
    from m2i_sim.studies.suite import SuiteConfig, default_scenarios_dir, run_suite

    directory = Path(args.scenarios) if args.scenarios else default_scenarios_dir()
    policies = tuple(PolicyKind.parse(p) for p in args.policies)
    config = SuiteConfig(seed=args.seed, variants_per_spec=args.variants, policies=policies, workers=args.workers,
                         checkpoints=args.checkpoints, learned=_learned_config(args))
    with tqdm(total=0, desc="suite", unit="rollout", disable=args.quiet) as bar:
        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        result = run_suite(directory, config, progress)
    print(f"{len(result['specs'])} specs x {args.variants} influencer plans, seed {args.seed}: "
          f"{result['num_rollouts']} rollouts")
    print(suite_table(result["policies"]))
    write_json_atomically(args.json, result)
    print(f"results written to {args.json}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from m2i_sim.sim.scene import PolicyKind
    from m2i_sim.studies.sweep import Backend, SweepConfig, run_sweep

    config = SweepConfig(policy=PolicyKind.parse(args.policy), oracle=args.oracle,
                         learned=_learned_config(args),
                         checkpoints=args.checkpoints, backend=Backend.parse(args.backend), workers=args.workers,
                         batch_size=args.batch_size, recording=not args.no_rrd)
    result = run_sweep(args.spec, args.grid, config, args.out, resume=args.resume, progress=not args.quiet)
    summary = result.summary
    counts = summary["status_counts"]
    print(f"{summary['scene']}: {summary['num_variants']} variants ({counts['ok']} ok, {counts['infeasible']} "
          f"infeasible, {counts['error']} error); computed {len(result.computed)}, reused {len(result.reused)}")
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["outcome_counts"].items())))
    if "fidelity" in summary:
        fidelity = summary["fidelity"]
        shown = {k: "-" if v is None else f"{v:.3f}" for k, v in fidelity.items()}
        print(f"against the oracle: order agreement {shown['order_agreement']}, mean ADE {shown['mean_ade_m']} m")
    check = summary.get("oracle_check")
    if check is not None:
        print(f"the oracle on this real map {'reproduces' if check['reproduces_log'] else 'does NOT reproduce'} the "
              f"log's outcome under the logged plan (logged order: {check['order_agrees']}, collided: "
              f"{check['collided']}, ADE vs the log {check['ade_m']:.2f} m)")
    print(f"results written to {result.out_dir} (report.md, results.csv, results.parquet, summary.json, plots/"
          f"{', sweep.rrd' if 'sweep.rrd' in summary['files'] else ''})")
    return 0


DEMO_COLUMNS = (("delay", "delay s"), ("speed", "speed x"), ("status", "status"), ("passed_first", "M2I: first"),
                ("oracle_passed_first", "oracle: first"), ("reactor_entry_s", "M2I enters s"),
                ("oracle_reactor_entry_s", "oracle enters s"), ("pet_s", "PET s"), ("min_gap_m", "min gap m"),
                ("reactor_collided", "collided"), ("oracle_reactor_collided", "oracle collided"),
                ("collision_unavoidable", "unavoidable"), ("fidelity_ade_m", "ADE vs oracle m"))


def _demo(args: argparse.Namespace) -> int:
    from m2i_sim.studies import demo
    from m2i_sim.studies.report import table

    spec, config = demo.demo_spec(), demo.demo_config(workers=args.workers)
    print(f"m2i-sim demo: {spec.name}, the oncoming car's plan swept over {' x '.join(demo.DEMO_GRID)}; the M2I reactor "
          f"(shipped checkpoints) beside the oracle reactor (the true counterfactual response)")
    result = demo.run_demo(args.out, config, progress=not args.quiet)
    print(table(sorted(result.rows, key=lambda r: r["index"]), DEMO_COLUMNS))
    fidelity = result.summary.get("fidelity", {})
    if fidelity:
        agreement, ade = fidelity.get("order_agreement"), fidelity.get("mean_ade_m")
        print(f"M2I against the oracle over {len(result.rows)} variants: who passes first agrees in "
              f"{'-' if agreement is None else f'{agreement:.0%}'}, mean distance "
              f"{'-' if ade is None else f'{ade:.2f}'} m")
    print(f"report, tables and plots in {result.out_dir} (report.md: what each column means, and why each "
          f"collision happened; results.csv, plots/)")
    if (Path(result.out_dir) / "sweep.rrd").is_file():
        print(f"open the recording with: m2i-sim view {Path(result.out_dir) / 'sweep.rrd'}   (add --web for a browser)")
    return 0


def _train_config(args: argparse.Namespace):
    from m2i_sim.training.config import TrainConfig

    overrides = {name: getattr(args, name) for name in ("epochs", "num_workers", "max_samples", "seed", "lr",
                                                         "goal_conflict_weight", "relation_future_weight")
                 if getattr(args, name, None) is not None}
    for flag in ("relation_both_orders", "relation_pair_features", "goal_plan_features", "speed_anchored_completion",
                 "signal_features"):
        if getattr(args, flag, False):
            overrides[flag] = True
    return TrainConfig.preset(args.preset, **overrides)


def _train(args: argparse.Namespace) -> int:
    import os

    from m2i_sim.training.train import train_kind

    result = train_kind(args.kind, args.data, args.out, preset=args.preset, train_config=_train_config(args),
                        resume=args.resume, progress=not args.quiet, feature_cache=args.feature_cache,
                        counterfactual_data=args.counterfactual_data, init_from=args.init_from)
    if result.history and os.environ.get("RANK", "0") == "0":
        last = result.history[-1]
        shown = ", ".join(f"{k} {v:.3f}" for k, v in last["val"].items())
        print(f"{args.kind}: epoch {last['epoch']}, val {shown or '(no samples)'}")
        print(f"checkpoint written to {result.checkpoint}")
    return 0


def _train_all(args: argparse.Namespace) -> int:
    from m2i_sim.training.train_all import train_all

    train_all(args.out, episodes=args.episodes, seed=args.seed, workers=args.workers, epochs=args.epochs,
              preset=args.preset, max_samples=args.max_samples, ship=args.ship, progress=not args.quiet,
              counterfactual_variants=args.counterfactual_variants)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="m2i-sim", description="Closed-loop, counterfactual driving simulation with learned M2I predictors.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    gen = commands.add_parser("generate", help="generate a synthetic interactive dataset (oracle-driven scenes)")
    gen.add_argument("--episodes", type=int, required=True, help="number of scenes")
    gen.add_argument("--seed", type=int, required=True, help="first episode seed; scenes use seeds [seed, seed + episodes)")
    gen.add_argument("--out", type=Path, required=True, help="dataset directory (new or empty, or one to --resume)")
    gen.add_argument("--families", nargs="+", metavar="FAMILY",
                     help="scene families (default: intersection roundabout merge cut_in; arterial, an urban "
                          "two-way road with a T-junction, is opt-in)")
    gen.add_argument("--counterfactual", type=int, metavar="K",
                     help="write the K-th (>= 1) counterfactual variant of each scene instead: the same history, one "
                          "of the pair's plans changed from now on, the oracle's response (training data of the "
                          "plan-aware reactor; use the base dataset's --episodes and --seed)")
    gen.add_argument("--recovery", action="store_true",
                     help="with --counterfactual: change the responder's own last 0.5-2 s instead (slower or faster "
                          "than the oracle drove it; half of them also change the other's plan), the oracle's "
                          "answer from there (what a learned reactor's closed-loop histories look like)")
    gen.add_argument("--combined", action="store_true",
                     help="with --counterfactual: the changed plan is a delay and a speed scale at once (as a "
                          "sweep's delay x speed grid composes them), not one of the five single perturbations")
    gen.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    gen.add_argument("--shard-size", type=int, default=256, help="scenes per shard (default 256)")
    gen.add_argument("--resume", action="store_true", help="finish an interrupted run in --out")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(handler=_generate)

    conv = commands.add_parser("convert-womd",
                               help="convert WOMD files (Scenario protos or tf.Examples) into a dataset")
    conv.add_argument("inputs", nargs="+", type=Path, metavar="INPUT",
                      help="TFRecord files (plain or GZIP), directories of them, or glob patterns")
    conv.add_argument("--out", type=Path, required=True, help="dataset directory (new or empty)")
    conv.add_argument("--split", default="test",
                      help="the split that holds every scene (default test, what `evaluate` reads; "
                           "train to train on it)")
    conv.add_argument("--interactive-only", action="store_true",
                      help="keep only scenes whose objects_of_interest holds exactly two agents")
    conv.add_argument("--shard-size", type=int, default=64, help="scenes per shard (default 64)")
    conv.add_argument("--workers", type=int, default=1, help="decoding processes (default 1)")
    conv.add_argument("--keep-duplicates", action="store_true", help="keep scenes whose scenario id was already kept")
    conv.add_argument("--quiet", action="store_true", help="no progress bar")
    conv.set_defaults(handler=_convert_womd)

    desc = commands.add_parser("describe", help="print the summary of a dataset")
    desc.add_argument("data", type=Path, help="dataset directory")
    desc.set_defaults(handler=_describe)

    train = commands.add_parser("train", help="train one model (relation, marginal, conditional, joint or reactor) on a dataset")
    train.add_argument("kind", choices=("relation", "marginal", "conditional", "joint", "reactor"),
                       help="which model (reactor: the plan-aware reactor)")
    train.add_argument("--data", type=Path, required=True, help="dataset directory (from `generate`)")
    train.add_argument("--out", type=Path, required=True, help="run directory: last.pt, <kind>.pt, history.json")
    train.add_argument("--preset", choices=("cpu", "paper"), default="cpu", help="model, feature and schedule sizes")
    train.add_argument("--epochs", type=int, help="epochs (default: the preset's)")
    train.add_argument("--seed", type=int, help="initialisation and shuffle seed (default 0)")
    train.add_argument("--workers", dest="num_workers", type=int, metavar="W",
                       help="feature-building processes (default 2)")
    train.add_argument("--max-samples", type=int, help="use only the first N training samples")
    train.add_argument("--relation-both-orders", action="store_true",
                       help="relation: each labelled pair in both orders, its label swapped (twice the samples)")
    train.add_argument("--relation-pair-features", action="store_true",
                       help="relation: the model also reads the pair's hand-made geometry (lane paths, where they "
                            "meet, time to get there; features/pair_geometry.py), issue 14's experiment")
    train.add_argument("--goal-plan-features", action="store_true",
                       help="reactor: every goal candidate also reads where it lies relative to the other agent's "
                            "plan (its offset from the plan's end, its distance to the plan and when)")
    train.add_argument("--speed-anchored-completion", action="store_true",
                       help="reactor: complete each mode's trajectory from the agent's current speed (constant "
                            "acceleration to the goal) instead of from uniform progress")
    train.add_argument("--signal-features", action="store_true",
                       help="one more raster channel: the stop points of the traffic signals that are red or amber "
                            "now (the signalised family's, a WOMD scene's); from a checkpoint without it, its "
                            "weights start at zero")
    train.add_argument("--goal-conflict-weight", type=float, metavar="W",
                       help="reactor: weight of the loss term that keeps the goal scorer's probability off goals "
                            "whose trajectories run into the other agent's plan (default 0: none)")
    train.add_argument("--relation-future-weight", type=float, metavar="W",
                       help="relation: weight of an auxiliary loss that regresses both agents' positions at 1 .. 8 s "
                            "from the relation head (the ingredients of the label; training only; default 0: none)")
    train.add_argument("--feature-cache", type=Path, metavar="DIR",
                       help="read the samples from memory-mapped caches in DIR (built there on first use, reused "
                            "after; a cache of another dataset or feature config is an error)")
    train.add_argument("--counterfactual-data", type=Path, nargs="+", metavar="DIR", default=(),
                       help="reactor: also train on these counterfactual-variant datasets (`m2i-sim generate "
                            "--counterfactual K` with the same --episodes and --seed as --data)")
    train.add_argument("--init-from", type=Path, metavar="CHECKPOINT",
                       help="start from this checkpoint's weights instead of a fresh initialisation (same model "
                            "config; e.g. the reactor from conditional.pt: its relation head starts fresh)")
    train.add_argument("--lr", type=float, help="Adam's initial learning rate (default: the preset's, 1e-3)")
    train.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.set_defaults(handler=_train)

    train_all = commands.add_parser("train-all", help="generate the default dataset and train every model (the paper's three, Baseline Joint, the plan-aware reactor)")
    train_all.add_argument("--out", type=Path, default=Path("runs/train-all"), help="default runs/train-all")
    train_all.add_argument("--episodes", type=int, default=4000, help="scenes to generate (default 4000)")
    train_all.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    train_all.add_argument("--workers", type=int, default=2, help="processes for generation and features (default 2)")
    train_all.add_argument("--epochs", type=int, help="epochs per model (default: the preset's)")
    train_all.add_argument("--preset", choices=("cpu", "paper"), default="cpu", help="sizes (default cpu)")
    train_all.add_argument("--max-samples", type=int, help="use only the first N training samples per model")
    train_all.add_argument("--counterfactual-variants", type=int, default=1, metavar="K",
                           help="counterfactual variants per scene generated for the reactor model (default 1)")
    train_all.add_argument("--ship", action="store_true",
                           help="copy the checkpoints into the package (m2i_sim/checkpoints/, at most 25 MB)")
    train_all.add_argument("--quiet", action="store_true", help="no progress bars")
    train_all.set_defaults(handler=_train_all)

    ev = commands.add_parser("evaluate", help="evaluate M2I and baselines on a dataset split (paper Tables 1 and 3)")
    ev.add_argument("--data", type=Path, required=True, help="dataset directory (from `m2i-sim generate`)")
    ev.add_argument("--checkpoints", type=Path, default=None,
                    help="directory with relation.pt, marginal.pt, conditional.pt [, joint.pt, reactor.pt] "
                         "(default: the shipped m2i_sim/checkpoints/)")
    ev.add_argument("--json", type=Path, required=True, help="where to write the metrics (JSON, written atomically)")
    ev.add_argument("--split", default="test", help="dataset split, or all (default test)")
    ev.add_argument("--limit", type=int, default=None, help="evaluate at most N scenes")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(handler=_evaluate)
    _add_sim_commands(commands)
    _add_sweep_command(commands)
    _add_view_command(commands)
    demo = commands.add_parser("demo", help="the main job: a counterfactual sweep on embedded defaults (< 2 min)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory (default runs/demo)")
    demo.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(handler=_demo)
    return parser


def _add_sim_commands(commands) -> None:
    roll = commands.add_parser("rollout", help="run one what-if scene in closed loop and score it")
    roll.add_argument("spec", type=Path, help="a scene spec (TOML), e.g. scenarios/unprotected_left.toml")
    roll.add_argument("--policy", default="m2i", help="reactor policy: m2i, marginal, oracle, idm or cv (default m2i)")
    roll.add_argument("--json", type=Path, help="write the metrics and events here")
    roll.add_argument("--rrd", type=Path, help="write a rerun recording here (with the oracle reactor alongside)")
    roll.add_argument("--checkpoints", type=Path, help="model directory (default: the shipped checkpoints)")
    roll.add_argument("--replan-hz", type=float, default=2.0, help="learned policies' replanning rate, 1-10 Hz")
    roll.add_argument("--seed", dest="seed_modes", type=int, default=0, help="seed of sampled modes")
    _add_learned_arguments(roll)
    roll.add_argument("--perfect-tracking", action="store_true", help="place agents on their plans (debugging)")
    roll.set_defaults(handler=_rollout)

    suite = commands.add_parser("suite", help="closed-loop suite: every spec under seeded influencer perturbations")
    suite.add_argument("--seed", type=int, default=0, help="seed of the perturbations (default 0)")
    suite.add_argument("--json", type=Path, required=True, help="write per-policy summary and per-rollout rows here")
    suite.add_argument("--scenarios", type=Path, help="directory of specs (default: scenarios/)")
    suite.add_argument("--variants", type=int, default=8, help="influencer plans per spec, the spec's own first (8)")
    suite.add_argument("--policies", nargs="+", default=["m2i", "marginal", "cv", "idm", "oracle"],
                       help="reactor policies to compare (the oracle is always run as the reference)")
    suite.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes")
    suite.add_argument("--checkpoints", type=Path, help="model directory (default: the shipped checkpoints)")
    suite.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_learned_arguments(suite)
    suite.set_defaults(handler=_suite)


def _view(args: argparse.Namespace) -> int:
    from m2i_sim.viz.viewer import view

    return view(args.recording, web=args.web, port=args.port, web_port=args.web_port)


def _add_view_command(commands) -> None:
    view = commands.add_parser("view", help="open a recording (.rrd) in the rerun viewer")
    view.add_argument("recording", type=Path, help="an .rrd file, e.g. from `m2i-sim rollout --rrd`")
    view.add_argument("--web", action="store_true",
                      help="serve the web viewer instead, on 127.0.0.1 only (forward the ports to watch remotely)")
    view.add_argument("--port", type=int, help="the viewer's gRPC port (default 9876)")
    view.add_argument("--web-port", type=int, help="with --web: the web viewer's HTTP port (default 9090)")
    view.set_defaults(handler=_view)


def _add_sweep_command(commands) -> None:
    sweep = commands.add_parser("sweep", help="counterfactual sweep: one spec under a grid of influencer perturbations",
                                description="Run every variant of the grid (the cartesian product of the --grid "
                                            "axes) in closed loop and write a results table, summary, report, plots "
                                            "and one recording to --out.")
    sweep.add_argument("spec", type=Path, help="a scene spec (TOML), e.g. scenarios/unprotected_left.toml")
    sweep.add_argument("--grid", action="append", required=True, metavar="AXIS=VALUES",
                       help="a swept influencer parameter (repeat for more axes): start:stop:step (inclusive) or "
                            "a comma list; axes: delay (s), speed (factor), stop_at (m), stop_wait (s), brake_at (s), "
                            "brake_decel (m/s^2), brake_to (m/s), brake_hold (s), offset (m), gap (factor), route "
                            "(names, e.g. route=arm2-left,arm2-straight)")
    sweep.add_argument("--policy", default="m2i", help="reactor policy: m2i, marginal, oracle, idm or cv (default m2i)")
    sweep.add_argument("--oracle", action="store_true",
                       help="also run the oracle reactor under every variant and score fidelity against it")
    sweep.add_argument("--out", type=Path, required=True, help="output directory (new or empty, or one to --resume)")
    sweep.add_argument("--resume", action="store_true", help="finish an interrupted sweep in --out")
    sweep.add_argument("--backend", default="local", choices=("local", "ray"),
                       help="where variants run (default local); ray: a local Ray instance, or the cluster "
                            "that RAY_ADDRESS names")
    sweep.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes")
    sweep.add_argument("--batch-size", type=int, default=16,
                       help="variants replanned in lockstep, one batched model forward per round (default 16)")
    sweep.add_argument("--checkpoints", type=Path, help="model directory (default: the shipped checkpoints)")
    sweep.add_argument("--replan-hz", type=float, default=2.0, help="learned policies' replanning rate, 1-10 Hz")
    sweep.add_argument("--seed", dest="seed_modes", type=int, default=0, help="seed of sampled modes")
    _add_learned_arguments(sweep)
    sweep.add_argument("--no-rrd", action="store_true", help="skip sweep.rrd (the recording of every rollout)")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(handler=_sweep)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except M2ISimError as error:
        print(f"m2i-sim: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into e.g. `head`, which stopped reading: not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("m2i-sim: interrupted; finished shards are kept, rerun with --resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
