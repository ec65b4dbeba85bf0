"""The closed-loop suite over several seeds: the issue targets' mean and worst, and where the error is.

    python benchmarks/suite_seeds.py --seeds 1 2 3 4 5 6 7 --out runs/suite_pa [--reactor paper]
        [--checkpoints DIR] [--mode most_likely] [--workers 2]

runs `m2i-sim suite --seed S --policies m2i marginal --json OUT/seed_S.json` for each seed (a seed whose JSON
is already in OUT is read back, not re-run), then prints, for the m2i policy, each target key's value per
seed with its mean and worst, fidelity ADE as a multiple of the marginal policy's, and the per-spec means
over all seeds (fidelity ADE, order agreement, collisions, fallback share, feasibility), and writes them to
OUT/summary.json.
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

from m2i_sim.cli import main as cli

# key -> True where larger is better (the worst seed is the smallest)
TARGET_KEYS = {"order_agreement": True, "fidelity_ade": False, "collision_rate": False, "fallback_share": False,
               "feasible_rate": True}
ROLLOUT_KEYS = ("fidelity_ade_m", "order_agrees", "reactor_collided", "reactor_fallback_share", "reactor_feasible")


def run_seed(seed: int, out: Path, args: argparse.Namespace) -> dict:
    path = out / f"seed_{seed}.json"
    if not path.exists():
        command = ["suite", "--seed", str(seed), "--policies", "m2i", "marginal", "--json", str(path),
                   "--reactor", args.reactor, "--mode", args.mode, "--workers", str(args.workers)]
        if args.checkpoints is not None:
            command += ["--checkpoints", str(args.checkpoints)]
        if cli(command) != 0:
            raise SystemExit(f"suite --seed {seed} failed")
    return json.loads(path.read_text())


def summarise(results: dict[int, dict]) -> dict:
    by_seed = {seed: r["policies"]["m2i"] for seed, r in results.items()}
    summary: dict = {"seeds": sorted(results), "keys": {}, "by_spec": {}}
    for key, larger_is_better in TARGET_KEYS.items():
        values = [float(by_seed[s][key]) for s in sorted(by_seed)]
        worst = min(values) if larger_is_better else max(values)
        summary["keys"][key] = {"per_seed": values, "mean": sum(values) / len(values), "worst": worst}
    ratios = [float(by_seed[s]["fidelity_ade"]) / float(results[s]["policies"]["marginal"]["fidelity_ade"])
              for s in sorted(by_seed)]
    summary["keys"]["fidelity_ade_over_marginal"] = {"per_seed": ratios, "mean": sum(ratios) / len(ratios),
                                                    "worst": max(ratios)}
    rows: dict[str, list[dict]] = collections.defaultdict(list)
    for r in results.values():
        for rollout in r["rollouts"]:
            if rollout["policy"] == "m2i":
                rows[rollout["spec"]].append(rollout)
    for spec, rollouts in sorted(rows.items()):
        summary["by_spec"][spec] = {k: sum(float(x[k]) for x in rollouts) / len(rollouts) for k in ROLLOUT_KEYS}
    return summary


def show(summary: dict) -> None:
    print(f"m2i policy, seeds {summary['seeds']}")
    for key, value in summary["keys"].items():
        seeds = " ".join(f"{v:.3f}" for v in value["per_seed"])
        print(f"  {key:28s} mean {value['mean']:.3f}  worst {value['worst']:.3f}   ({seeds})")
    print(f"  {'spec':20s} " + " ".join(f"{k:>22s}" for k in ROLLOUT_KEYS))
    for spec, values in summary["by_spec"].items():
        print(f"  {spec:20s} " + " ".join(f"{values[k]:22.3f}" for k in ROLLOUT_KEYS))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7])
    parser.add_argument("--out", type=Path, required=True, help="directory for the suite JSONs and summary.json")
    parser.add_argument("--reactor", default="plan_aware", choices=("paper", "plan_aware"))
    parser.add_argument("--mode", default="clear_of_plans", choices=("clear_of_plans", "most_likely", "sample"))
    parser.add_argument("--checkpoints", type=Path, help="model directory (default: the shipped checkpoints)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    summary = summarise({seed: run_seed(seed, args.out, args) for seed in args.seeds})
    summary["command"] = {"reactor": args.reactor, "mode": args.mode,
                          "checkpoints": None if args.checkpoints is None else str(args.checkpoints)}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    show(summary)


if __name__ == "__main__":
    main()
