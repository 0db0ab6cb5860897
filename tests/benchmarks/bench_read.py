"""Reading and comparing large run files (run by `nox -s bench`; not part of the test suite).

Writes two run files of N trials (default 10^6: a LIBERO-90 x 500 x checkpoints study's size)
with the real writer (one chunk per trial, flushed), then measures, side by side in this run:

* `evalharness compare A B --format json` as a subprocess (wall time, peak RSS): the table
  path (records=False: data-section CRC over the whole file, then the columnar trial table);
* reading one file with every message decoded (records=True, the path of a file without its
  table, e.g. an interrupted one), extrapolated from a 10^5-trial prefix file.

Usage: python tests/benchmarks/bench_read.py [--trials N] [--repeats R] [--dir DIR [--reuse]]
(without --dir the files are written to a temporary directory, removed at the end)
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evalharness import SCHEMA_VERSION
from evalharness.record.reader import read_run
from evalharness.record.writer import RunWriter
from evalharness.rollout import TrialRecord
from evalharness.scenarios import parse_scenario
from evalharness.seeding import generator


def scenario_text(n: int) -> str:
    tasks = 90
    episodes = max(1, n // (tasks * 10))
    body = "\n".join(f'[[tasks]]\nname = "task-{i:02d}"' for i in range(tasks))
    return (
        f'name = "bench"\nadapter = "metaworld"\nseed = 7\nepisodes = {episodes}\n'
        f"trials = 10\nhorizon = 500\n{body}\n"
    )


def write(path: Path, text: str, rate: float, seed: int) -> int:
    sc = parse_scenario(text, "bench.toml")
    info = {
        "schema_version": SCHEMA_VERSION,
        "harness_version": "bench",
        "policy": {"spec": f"bench:{seed}", "args": {}, "checkpoint": None},
        "suite": {
            "name": sc.name,
            "adapter": sc.adapter,
            "source": "bench.toml",
            "manifest_digest": sc.manifest_digest,
            "file_digest": sc.file_digest,
            "overrides": {},
            "tasks": sc.task_names,
            "n_trials": sc.n_trials,
        },
        "seed": sc.seed,
        "repeat": 0,
        "command": "bench",
        "versions": {},
        "host": "bench",
        "started_at": "bench",
    }
    rng = generator(seed)
    with RunWriter(path, info, sc.source_text, sc.manifest()) as writer:
        for trial in sc.trials():
            u = float(rng.random())
            ok = u < rate
            writer.write(
                TrialRecord.of(
                    trial,
                    "ok",
                    ok,
                    stages={"approach": u < rate + 0.2, "grasp": u < rate + 0.1, "place": ok},
                    metrics={"final_distance": u},
                    steps=100 + int(400 * u),
                    duration_s=round(u, 3),
                )
            )
    return sc.n_trials


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=1_000_000)
    parser.add_argument("--dir", type=Path, default=None)
    parser.add_argument("--reuse", action="store_true", help="keep the files of an earlier run")
    parser.add_argument("--repeats", type=int, default=3, help="compare runs (median reported)")
    args = parser.parse_args()
    tmp = args.dir or Path(tempfile.mkdtemp(prefix="evalharness-bench-read-"))
    tmp.mkdir(parents=True, exist_ok=True)
    text = scenario_text(args.trials)
    a, b = tmp / "a.mcap", tmp / "b.mcap"
    n = parse_scenario(text, "bench.toml").n_trials
    if args.reuse and all(p.exists() and read_run(p, records=False).complete for p in (a, b)):
        print(f"reusing {a} and {b}")
    else:
        start = time.perf_counter()
        write(a, text, 0.60, 1)
        write(b, text, 0.62, 2)
        took = time.perf_counter() - start
        print(f"wrote 2 x {n} trials in {took:.0f} s ({a.stat().st_size >> 20} MiB each)")

    os.sync()  # the files written: their write-back does not compete with the reads below
    walls = []
    for _ in range(args.repeats):  # the median of several: the shared machine is noisy
        start = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "evalharness", "compare", str(a), str(b), "--format", "json"],
            capture_output=True,
            text=True,
        )
        walls.append(time.perf_counter() - start)
        if proc.returncode != 0:
            sys.exit(f"compare failed: {proc.stderr}")
    wall = statistics.median(walls)
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # the largest child

    small = tmp / "small.mcap"
    m = parse_scenario(scenario_text(min(n, 100_000)), "bench.toml").n_trials
    if not (args.reuse and small.exists()):
        write(small, scenario_text(min(n, 100_000)), 0.6, 3)
    start = time.perf_counter()
    read_run(small)
    decoded = (time.perf_counter() - start) * n / m
    start = time.perf_counter()
    read_run(a, records=False)
    table = time.perf_counter() - start

    print()
    print(f"| {n:,} trials per file | wall time | peak RSS |")
    print("|---|---|---|")
    spread = f"{min(walls):.2f}-{max(walls):.2f}"
    print(
        f"| `compare A B` (2 files, subprocess, incl. start-up; median of {len(walls)},"
        f" {spread} s) | {wall:.2f} s | {rss:.0f} MiB |"
    )
    print(f"| read one file, table path (records=False) | {table:.2f} s | |")
    print(
        f"| read one file, every message decoded (records=True, extrapolated) | {decoded:.1f} s | |"
    )
    print(f"\ntable path vs decoding: {decoded / table:.1f}x faster; goal: compare < 5 s, < 1.5 GB")
    if args.dir is None:
        shutil.rmtree(tmp)  # 1.4 GB of run files


if __name__ == "__main__":
    main()
