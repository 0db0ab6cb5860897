"""Throughput benchmark (run by `nox -s bench`; not part of the test suite).

Measured side by side in one run, interleaved so that machine load hits both sides alike:

1. trials/s of `evalharness run` (one worker, the whole CLI in a subprocess: start-up, worker
   spawn, run-file writing) versus a plain hand-written loop over the same Meta-World envs,
   the same scripted experts and the same seeded action noise, also in a fresh subprocess;
2. `evalharness run --workers 2` versus `--workers 1`.

Targets (DESIGN): ratio >= 0.95 for (1), >= 1.8x for (2) on 2 cores.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evalharness.scenarios import load_scenario

HAND_LOOP = r"""
import sys, warnings
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.policies import ENV_POLICY_MAP
from evalharness.seeding import trial_seeds  # the same scenes and noise as the harness run
warnings.simplefilter("ignore")
tasks, episodes, trials, horizon, seed = sys.argv[1].split(","), *map(int, sys.argv[2:6])
noise = float(sys.argv[6])
done = 0
for task in tasks:
    env = ALL_V3_ENVIRONMENTS[task]()
    env._partially_observable = False
    del env.sawyer_observation_space
    env._set_task_called = True
    expert = ENV_POLICY_MAP[task]()
    for e in range(episodes):
        for t in range(trials):
            env.max_path_length = horizon
            env._freeze_rand_vec = False
            env.seeded_rand_vec = True
            seeds = trial_seeds(seed, task, e, t)
            env.np_random = np.random.Generator(np.random.PCG64(seeds.scene))
            obs, _ = env.reset()
            env._freeze_rand_vec = True
            rng = np.random.Generator(np.random.PCG64(seeds.noise))
            for step in range(horizon):
                a = np.clip(expert.get_action(obs) + rng.normal(0, noise, 4), -1, 1)
                obs, _, _, _, info = env.step(a.astype(np.float32))
                if info["success"]:
                    break
            done += 1
print(done)
"""


def timed(cmd: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--noise", type=float, default=0.3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--tasks", default=",".join(load_scenario("metaworld-mt10").task_names))
    args = parser.parse_args()
    n = len(args.tasks.split(",")) * args.episodes * args.trials
    tmp = Path(tempfile.mkdtemp(prefix="evalharness-bench-"))

    def harness(workers: int, tag: str) -> list[str]:
        return [
            sys.executable,
            "-m",
            "evalharness",
            "run",
            "--policy",
            "plugin:oracle",
            "--policy-arg",
            f"noise_std={args.noise}",
            "--suite",
            "metaworld-mt10",
            "--tasks",
            args.tasks,
            "--episodes",
            str(args.episodes),
            "--trials",
            str(args.trials),
            "--workers",
            str(workers),
            "--quiet",
            "--force",
            "--out",
            str(tmp / f"{tag}.mcap"),
        ]

    hand = [
        sys.executable,
        "-c",
        HAND_LOOP,
        args.tasks,
        str(args.episodes),
        str(args.trials),
        "500",
        "42",
        str(args.noise),
    ]
    times: dict[str, list[float]] = {"hand": [], "w1": [], "w2": []}
    for _ in range(args.repeats):
        times["hand"].append(timed(hand))
        times["w1"].append(timed(harness(1, "w1")))
        times["w2"].append(timed(harness(2, "w2")))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{n} trials per run, {args.repeats} interleaved repeats, medians:")
    for name, label in (
        ("hand", "hand-written loop"),
        ("w1", "evalharness run --workers 1"),
        ("w2", "evalharness run --workers 2"),
    ):
        print(f"  {label:30s} {med[name]:7.2f} s  {n / med[name]:6.2f} trials/s")
    print(
        f"ratio evalharness(1 worker) / hand loop: {med['hand'] / med['w1']:.3f}  (target >= 0.95)"
    )
    print(f"speed-up 2 workers / 1 worker:           {med['w1'] / med['w2']:.3f}  (target >= 1.8)")


if __name__ == "__main__":
    main()
