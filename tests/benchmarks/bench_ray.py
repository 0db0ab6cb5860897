"""Ray executor vs local executor (run by `nox -s bench`; not part of the test suite).

The same Meta-World plan (oracle with noise 0.3) run side by side in this process with the local
executor and the Ray executor (a local Ray cluster started here), at 1 and 2 workers. Reports,
per configuration, the start-up (until the first trial is recorded: worker start, simulator
import and the first trial) and the throughput once started ((N - 1) trials over the time from
the first record to the last), and Ray's efficiency relative to local at equal workers.

Usage: python tests/benchmarks/bench_ray.py [--episodes N] [--repeats R]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import psutil

from evalharness.runner import RunConfig, execute, prepare
from evalharness.scenarios import load_scenario


def measure(executor: str, workers: int, episodes: int, out: Path) -> tuple[float, float]:
    scenario = load_scenario("metaworld-mt10").narrow(
        ["reach-v3", "push-v3", "drawer-close-v3", "button-press-topdown-v3"], episodes, 1, None
    )
    cfg = RunConfig(
        policy="plugin:oracle",
        policy_args={"noise_std": 0.3},
        scenario=scenario,
        out=out,
        workers=workers,
        force=True,
        executor=executor,
    )
    times: list[float] = []
    start = time.perf_counter()
    execute(prepare(cfg), on_record=lambda rec: times.append(time.perf_counter()))
    startup = times[0] - start
    rate = (len(times) - 1) / (times[-1] - times[0])
    return startup, rate


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    import ray

    def start_cluster() -> float:
        # a new cluster of this machine, whatever a killed one left in /tmp/ray
        begin = time.perf_counter()
        ray.init(
            address="local", include_dashboard=False, log_to_driver=False, logging_level="ERROR"
        )
        return time.perf_counter() - begin

    def stop_cluster() -> None:
        # up only for the Ray runs: an idle cluster's processes would slow the local baseline
        ray.shutdown()
        deadline = time.monotonic() + 30
        while ray_children() and time.monotonic() < deadline:
            time.sleep(0.2)

    def ray_children() -> list[psutil.Process]:
        out = []
        for child in psutil.Process().children(recursive=True):
            try:
                if "ray" in " ".join(child.cmdline()):
                    out.append(child)
            except psutil.Error:
                pass
        return out

    tmp = Path(tempfile.mkdtemp(prefix="evalharness-bench-ray-"))
    results: dict[tuple[str, int], list[tuple[float, float]]] = {}
    starts: list[float] = []
    for r in range(args.repeats):  # interleaved, so that machine noise hits every column
        for workers in (1, 2):
            for executor in ("local", "ray"):
                if executor == "ray":
                    starts.append(start_cluster())
                out = tmp / f"{executor}-{workers}-{r}.mcap"
                results.setdefault((executor, workers), []).append(
                    measure(executor, workers, args.episodes, out)
                )
                if executor == "ray":
                    stop_cluster()
    cluster_start = statistics.median(starts)
    shutil.rmtree(tmp, ignore_errors=True)
    n = 4 * args.episodes
    print(f"\n{n} Meta-World trials per run, medians of {args.repeats} interleaved repeats;")
    print(f"starting the local Ray cluster (median, not in the table): {cluster_start:.1f} s;")
    print("the cluster runs only during the Ray runs\n")
    print("| executor | workers | start-up to first trial | trials/s once started | vs local |")
    print("|---|---|---|---|---|")
    for workers in (1, 2):
        local_rate = statistics.median(r for _, r in results[("local", workers)])
        for executor in ("local", "ray"):
            startup = statistics.median(s for s, _ in results[(executor, workers)])
            rate = statistics.median(r for _, r in results[(executor, workers)])
            print(
                f"| {executor} | {workers} | {startup:.1f} s | {rate:.1f} |"
                f" {rate / local_rate:.2f} |"
            )


if __name__ == "__main__":
    main()
