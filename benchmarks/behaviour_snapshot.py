"""Write everything the product computes on a fixed set of inputs, to compare two commits exactly.

    python benchmarks/behaviour_snapshot.py write OUT_DIR        # run the commands, keep their outputs
    python benchmarks/behaviour_snapshot.py compare DIR_A DIR_B  # exit 1 on any difference

A refactor must not change behaviour (issue 17). `write` runs the product's own commands (the
`m2i-sim` next to this interpreter, so `PYTHONPATH=OTHER_CHECKOUT` snapshots another commit with the
same environment) on small fixed inputs:

- a generated dataset (24 scenes, seed 0) and a counterfactual variant of it: every file's sha256;
- `evaluate --split all` on that dataset with the shipped checkpoints: the JSON;
- `rollout` of every scene spec under scenarios/ (the WOMD one too, where ../shared has its file)
  with every reactor policy (oracle, idm, cv, marginal, m2i with either reactor and each mode): the JSON;
- `sweep --oracle` of two specs on a small grid, with either reactor: results.csv, summary.json, rows;
- `suite --seed 3` on both reactors: the JSON.

`compare` compares the two directories file by file: bytes, except for JSON where fields that time
the run (`TIMING_KEYS`, and keys ending in one of `TIMING_SUFFIXES`) and absolute paths are dropped
first. Floats must be equal exactly: both snapshots are meant to come
from the same machine.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TIMING_KEYS = frozenset({"wall_time_s", "real_time_factor", "elapsed_s", "simulate_s", "wall_s", "variants_per_s",
                         "seconds"})
TIMING_SUFFIXES = ("_wall_time_s", "_real_time_factor", "_seconds")
POLICIES = (("oracle",), ("idm",), ("cv",), ("marginal",), ("m2i",), ("m2i", "--mode", "most_likely"),
            ("m2i", "--reactor", "plan_aware"), ("m2i", "--reactor", "plan_aware", "--mode", "most_likely"))


def _cli() -> list[str]:
    return [str(Path(sys.executable).with_name("m2i-sim"))]


def _run(args: list[str], log: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with log.open("a") as out:
        out.write("$ m2i-sim " + " ".join(args) + "\n")
        out.flush()
        done = subprocess.run(_cli() + args, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(f"m2i-sim {' '.join(args)} failed ({done.returncode}); see {log}")


def _hash_tree(directory: Path) -> dict[str, str]:
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


def write(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=False)
    log = out / "commands.log"
    data = out / "work" / "data"
    _run(["generate", "--episodes", "24", "--seed", "0", "--out", str(data), "--quiet"], log)
    _run(["generate", "--episodes", "24", "--seed", "0", "--counterfactual", "1", "--out",
          str(out / "work" / "cf1"), "--quiet"], log)
    hashes = {"data": _hash_tree(data), "cf1": _hash_tree(out / "work" / "cf1")}
    (out / "dataset_hashes.json").write_text(json.dumps(hashes, indent=1, sort_keys=True))
    _run(["evaluate", "--data", str(data), "--split", "all", "--json", str(out / "evaluate.json")], log)
    specs = sorted((REPO / "scenarios").glob("*.toml")) + sorted((REPO / "scenarios" / "womd").glob("*.toml"))
    for spec in specs:
        for policy in POLICIES:
            name = f"rollout_{spec.stem}_{'_'.join(p.strip('-') for p in policy)}.json"
            if spec.parent.name == "womd" and policy[0] == "oracle":
                continue  # no oracle on real maps yet (issue 16)
            _run(["rollout", str(spec), "--policy", *policy, "--json", str(out / name)], log)
    for spec, grid in (("unprotected_left", ["delay=-1:2:1", "speed=0.8,1.2"]),
                       ("cut_in_ahead", ["brake_at=1,3", "brake_decel=3,6"])):
        for reactor in ("paper", "plan_aware"):
            sweep = out / "work" / f"sweep_{spec}_{reactor}"
            grid_args = [a for axis in grid for a in ("--grid", axis)]
            _run(["sweep", f"scenarios/{spec}.toml", *grid_args, "--oracle", "--out", str(sweep), "--no-rrd",
                  "--quiet", "--workers", "1", "--reactor", reactor], log)
            for file in sorted(sweep.iterdir()):
                if file.suffix in (".json", ".csv"):
                    (out / f"sweep_{spec}_{reactor}_{file.name}").write_bytes(file.read_bytes())
    for reactor in ("paper", "plan_aware"):
        _run(["suite", "--seed", "3", "--json", str(out / f"suite_{reactor}.json"), "--quiet", "--workers", "1",
              "--reactor", reactor], log)


def _is_timing(key: str) -> bool:
    return key in TIMING_KEYS or key.endswith(TIMING_SUFFIXES)


def _clean(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items() if not _is_timing(k)}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    if isinstance(value, str) and ("/tmp/" in value or "/work/" in value):
        return "<path>"
    return value


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in row.items() if not _is_timing(k)} for row in rows]


def _differs(a: Path, b: Path) -> str | None:
    if a.suffix == ".json":
        left, right = _clean(json.loads(a.read_text())), _clean(json.loads(b.read_text()))
        return None if left == right else "JSON content differs"
    if a.suffix == ".csv":
        return None if _csv_rows(a) == _csv_rows(b) else "CSV rows differ"
    return None if a.read_bytes() == b.read_bytes() else "bytes differ"


def compare(dir_a: Path, dir_b: Path) -> int:
    files_a = {p.name for p in dir_a.iterdir() if p.is_file() and p.name != "commands.log"}
    files_b = {p.name for p in dir_b.iterdir() if p.is_file() and p.name != "commands.log"}
    problems = [f"only in {dir_a}: {n}" for n in sorted(files_a - files_b)]
    problems += [f"only in {dir_b}: {n}" for n in sorted(files_b - files_a)]
    for name in sorted(files_a & files_b):
        why = _differs(dir_a / name, dir_b / name)
        if why:
            problems.append(f"{name}: {why}")
    for line in problems:
        print(line)
    print(f"{len(files_a & files_b)} files compared, {len(problems)} differences")
    return 1 if problems else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("write").add_argument("out", type=Path)
    cmp = sub.add_parser("compare")
    cmp.add_argument("a", type=Path)
    cmp.add_argument("b", type=Path)
    args = parser.parse_args()
    if args.command == "write":
        write(args.out)
    else:
        raise SystemExit(compare(args.a, args.b))


if __name__ == "__main__":
    main()
