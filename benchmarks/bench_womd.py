"""WOMD reading speed and memory: records decoded per second, scenes per second, peak RSS.

    python benchmarks/bench_womd.py [--size-mb 1024] [--workdir DIR] [--data-dir DIR] [--gzip]

1. Per layout (Scenario proto, tf.Example): `decode_record` on the in-memory shared test records,
   records -> `Scenario` per second (median of --repeats passes), and CRC32C throughput.
2. A shard of about --size-mb MB, made by repeating the three test records round-robin, is written
   to a temporary directory under --workdir; a child process streams it twice: the TFRecord framing
   alone (read + both CRCs), then `iter_womd` end to end (framing, detection, decoding, validation).
   The child reports its peak RSS (`resource.getrusage`) before and after streaming, so the growth
   shows whether memory stays constant. The shard is deleted afterwards.
3. Conversion (`convert_womd`, what `m2i-sim convert-womd` runs): --convert-copies copies of each
   of the three test files (separate files) are converted into a dataset directory, end to end
   (sha256 of the inputs, framing, decoding, objects_of_interest, relation labels, shards,
   manifest), with duplicates kept; records read per second and scenes written per second, for
   each --convert-workers count, then once with --interactive-only (a third of the records kept).
   Copies of one scene share one road map, which a shard stores once, so shard writing is
   cheaper here than for distinct real scenes.
Steps 1 and 2 run in one process with one thread (one core); step 3 with workers = 1 too, unless
--convert-workers asks for more.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from m2i_sim.scenario.womd import decode_record, iter_womd  # noqa: E402
from m2i_sim.scenario.womd.convert import convert_womd  # noqa: E402
from m2i_sim.scenario.womd.crc32c import crc32c  # noqa: E402
from m2i_sim.scenario.womd.tf_example import looks_like_example  # noqa: E402
from m2i_sim.scenario.womd.tfrecord import iter_tfrecord, write_tfrecord  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "womd"
FILES = ("motion_data_one_scenario.tfrecord", "womd_scenario_input.tfrecord", "motion_data_one_example.tfrecord")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def stream_child(path: Path) -> None:
    """Child mode: stream `path` (framing only, then full decode) and print one JSON line."""
    before = peak_rss_mb()
    start = time.perf_counter()
    records = 0
    total_bytes = 0
    for payload in iter_tfrecord(path):
        records += 1
        total_bytes += len(payload)
    framing_s = time.perf_counter() - start
    after_framing = peak_rss_mb()
    start = time.perf_counter()
    scenes = sum(1 for _ in iter_womd(path))
    decode_s = time.perf_counter() - start
    print(json.dumps({"records": records, "payload_bytes": total_bytes, "framing_s": framing_s,
                      "scenes": scenes, "decode_s": decode_s, "rss_before_mb": before,
                      "rss_after_framing_mb": after_framing, "rss_after_decode_mb": peak_rss_mb()}))


def per_layout_rates(payloads: dict[str, bytes], repeats: int, rounds: int) -> None:
    print(f"{'record':<36} {'layout':<15} {'MB':>6} {'records/s':>10} {'ms/record':>10}")
    for name, payload in payloads.items():
        layout = "tf.Example" if looks_like_example(payload) else "Scenario proto"
        decode_record(payload, "womd/bench")  # warm caches (CRC tables, imports)
        rates = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(rounds):
                decode_record(payload, "womd/bench")
            rates.append(rounds / (time.perf_counter() - start))
        rate = statistics.median(rates)
        print(f"{name:<36} {layout:<15} {len(payload) / 1e6:>6.2f} {rate:>10.1f} {1e3 / rate:>10.1f}")
    blob = b"".join(payloads.values())
    crc32c(blob)
    start = time.perf_counter()
    for _ in range(rounds):
        crc32c(blob)
    print(f"CRC32C: {rounds * len(blob) / 1e6 / (time.perf_counter() - start):.0f} MB/s "
          f"(records of ~1 MB, numpy lanes)")


def streaming(cycle: list[bytes], size_mb_target: float, compress: bool, workdir: Path | None) -> None:
    """Step 2: stream a shard of about `size_mb_target` MB in a child process."""
    cycle_bytes = sum(len(p) + 16 for p in cycle)
    count = max(1, round(size_mb_target * 1e6 / cycle_bytes * len(cycle)))
    with tempfile.TemporaryDirectory(prefix="bench_womd_", dir=workdir) as tmp:
        shard = Path(tmp) / ("shard.tfrecord.gz" if compress else "shard.tfrecord")
        start = time.perf_counter()
        write_tfrecord(shard, (cycle[i % len(cycle)] for i in range(count)), compress=compress)
        size_mb = shard.stat().st_size / 1e6
        print(f"shard: {count} records, {size_mb:.0f} MB on disk{' (GZIP)' if compress else ''}, "
              f"written in {time.perf_counter() - start:.1f} s")
        child = subprocess.run([sys.executable, __file__, "--stream-child", str(shard)], check=True,
                               capture_output=True, text=True)
        result = json.loads(child.stdout.strip().splitlines()[-1])
    payload_mb = result["payload_bytes"] / 1e6
    print(f"framing (read + CRC32C x2): {result['records'] / result['framing_s']:.1f} records/s, "
          f"{payload_mb / result['framing_s']:.0f} MB/s")
    print(f"end to end (iter_womd -> Scenario): {result['scenes'] / result['decode_s']:.1f} scenes/s, "
          f"{payload_mb / result['decode_s']:.1f} MB/s, {result['scenes']} scenes in {result['decode_s']:.1f} s")
    print(f"peak RSS of the streaming process: {result['rss_before_mb']:.0f} MB after imports, "
          f"{result['rss_after_framing_mb']:.0f} MB after framing, {result['rss_after_decode_mb']:.0f} MB after "
          f"decoding all {result['scenes']} scenes ({size_mb:.0f} MB shard)")


def conversion_rates(data_dir: Path, copies: int, workers: list[int], workdir: Path | None) -> None:
    """Step 3: convert `copies` copies of each test file; print records/s and scenes/s per run."""
    with tempfile.TemporaryDirectory(prefix="bench_womd_convert_", dir=workdir) as tmp:
        inputs = []
        for k in range(copies):
            for name in FILES:
                copy = Path(tmp) / "in" / f"{k:04d}-{name}"
                copy.parent.mkdir(exist_ok=True)
                shutil.copyfile(data_dir / name, copy)
                inputs.append(copy)
        input_mb = sum(p.stat().st_size for p in inputs) / 1e6
        print(f"conversion: {len(inputs)} input files ({copies} copies of each test file), {input_mb:.0f} MB")
        print(f"{'run':<28} {'records':>8} {'scenes':>7} {'s':>7} {'records/s':>10} {'scenes/s':>9} {'MB/s':>6} "
              f"{'dataset MB':>10}")
        runs = [(f"workers {w}", w, False) for w in workers] + [("workers 1, interactive only", 1, True)]
        for number, (label, count, interactive_only) in enumerate(runs):
            out = Path(tmp) / f"out-{number}"
            start = time.perf_counter()
            manifest = convert_womd(inputs, out, keep_duplicates=True, interactive_only=interactive_only,
                                    workers=count, progress=False)
            seconds = time.perf_counter() - start
            records, scenes = manifest.config["num_records"], manifest.num_scenes
            out_mb = sum(p.stat().st_size for p in out.iterdir()) / 1e6
            print(f"{label:<28} {records:>8} {scenes:>7} {seconds:>7.2f} {records / seconds:>10.1f} "
                  f"{scenes / seconds:>9.1f} {input_mb / seconds:>6.1f} {out_mb:>10.1f}")
            shutil.rmtree(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-mb", type=float, default=1024.0, help="approximate shard size")
    parser.add_argument("--workdir", type=Path, default=None, help="where the temporary shard goes")
    parser.add_argument("--data-dir", type=Path, default=DEFAULT_DATA, help="the shared WOMD test files")
    parser.add_argument("--gzip", action="store_true", help="write the shard GZIP-compressed")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=10, help="decodes per repeat in step 1")
    parser.add_argument("--convert-copies", type=int, default=20, help="copies of each test file in step 3")
    parser.add_argument("--convert-workers", default="1,2", help="comma-separated worker counts for step 3")
    parser.add_argument("--skip-stream", action="store_true", help="skip step 2 (the large shard)")
    parser.add_argument("--stream-child", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.stream_child is not None:
        stream_child(args.stream_child)
        return

    payloads = {name: next(iter(iter_tfrecord(args.data_dir / name))) for name in FILES}
    per_layout_rates(payloads, args.repeats, args.rounds)

    if not args.skip_stream:
        streaming(list(payloads.values()), args.size_mb, args.gzip, args.workdir)
    workers = [int(w) for w in args.convert_workers.split(",") if w.strip()]
    conversion_rates(args.data_dir, args.convert_copies, workers, args.workdir)

if __name__ == "__main__":
    main()
