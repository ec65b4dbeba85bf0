"""The `m2i-sim` command: argument parsing only; the work is done by the library."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from m2i_sim.errors import M2ISimError


def _generate(args: argparse.Namespace) -> int:
    from m2i_sim.scenario.dataset import describe, generate_dataset
    from m2i_sim.scenario.synthetic.generator import GENERATOR_VERSION, SyntheticEpisodes
    from m2i_sim.scenario.synthetic.layouts import Family

    families = tuple(Family.parse(name) for name in args.families) if args.families else tuple(Family)
    maker = SyntheticEpisodes(families)
    manifest = generate_dataset(
        args.out, args.episodes, args.seed, maker, shard_size=args.shard_size, workers=args.workers,
        resume=args.resume, config=maker.config(), generator_version=GENERATOR_VERSION,
        progress=not args.quiet)
    print(describe(manifest))
    print(f"dataset written to {args.out}")
    return 0


def _describe(args: argparse.Namespace) -> int:
    from m2i_sim.scenario.dataset import describe, read_manifest

    print(describe(read_manifest(args.data)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="m2i-sim", description=__doc__.splitlines()[0] if __doc__ else None)
    commands = parser.add_subparsers(dest="command", required=True)

    gen = commands.add_parser("generate", help="generate a synthetic interactive dataset (oracle-driven scenes)")
    gen.add_argument("--episodes", type=int, required=True, help="number of scenes")
    gen.add_argument("--seed", type=int, required=True, help="first episode seed; scenes use seeds [seed, seed + episodes)")
    gen.add_argument("--out", type=Path, required=True, help="dataset directory (new or empty, or one to --resume)")
    gen.add_argument("--families", nargs="+", metavar="FAMILY",
                     help="scene families (default: all of intersection roundabout merge cut_in)")
    gen.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    gen.add_argument("--shard-size", type=int, default=256, help="scenes per shard (default 256)")
    gen.add_argument("--resume", action="store_true", help="finish an interrupted run in --out")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(handler=_generate)

    desc = commands.add_parser("describe", help="print the summary of a dataset")
    desc.add_argument("data", type=Path, help="dataset directory")
    desc.set_defaults(handler=_describe)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except M2ISimError as error:
        print(f"m2i-sim: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("m2i-sim: interrupted; finished shards are kept, rerun with --resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
