"""Policy-service benchmark (run by `nox -s bench`; not part of the test suite).

The reference `early_fusion` policy on Meta-World, side by side in one run, at 2 and 4 simulator
workers: in-process (one model per worker), `--policy-service` (one model in a policy process,
batched) and `remote:` against `evalharness serve` on loopback. Reported: trials/s, act latency
p50/p99 as the worker sees it, the achieved mean batch size, and the peak total RSS of every
process of the run (parent, workers, policy process or server). Each configuration runs
`--repeats` times, interleaved; medians are printed. Target: the policy service is not slower
than in-process by more than 10 % at 2 workers; the model is in memory once.

A second table serves a policy without act_batch (the same model behind `act` only): in-process,
`--policy-service` (one instance: one trial at a time, whatever the workers) and
`--policy-service --policy-instances W` (one instance per worker), trials/s side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

TIMED = '''
import os, time
from evalharness.policies.loader import build_policy
class Timed:
    """early_fusion in-process, logging each act's duration (what a worker waits for)."""
    def __init__(self, checkpoint=None):
        self.inner = build_policy("plugin:early_fusion", checkpoint, {})
        self.times = []
    def validate(self, adapter, tasks): self.inner.validate(adapter, tasks)
    def reset(self, ctx): self.inner.reset(ctx)
    def act(self, obs):
        t = time.perf_counter(); a = self.inner.act(obs); self.times.append(time.perf_counter() - t)
        return a
    def trial_metrics(self): return self.inner.trial_metrics()
    def close(self):
        if self.times:
            with open(os.environ["EVALHARNESS_LATENCY_LOG"], "a") as fh:
                fh.write("".join(f"{x:.7f}\\n" for x in self.times))
'''

SCENARIO = """
name = "bench-service"
adapter = "metaworld"
seed = 5
episodes = {episodes}
trials = 2
horizon = 150
[[tasks]]
name = "reach-v3"
[[tasks]]
name = "button-press-topdown-v3"
"""


def _tree_rss(root: int) -> int:
    """Resident set size (bytes) of `root` and all its descendants, from /proc."""
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        try:
            status = Path(f"/proc/{pid}/status").read_text()
            total += int(next(x for x in status.splitlines() if x.startswith("VmRSS")).split()[1])
            for task in Path(f"/proc/{pid}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, StopIteration):
            continue
    return total * 1024


class PeakRSS(threading.Thread):
    def __init__(self, pids: list[int]) -> None:
        super().__init__(daemon=True)
        self.pids, self.peak, self.stop = pids, 0, threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.peak = max(self.peak, sum(_tree_rss(p) for p in self.pids))
            time.sleep(0.05)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_once(mode: str, workers: int, ckpt: str, scenario: Path, tmp: Path) -> dict[str, float]:
    latency, stats = tmp / f"lat-{mode}-{workers}", tmp / f"stats-{mode}-{workers}.json"
    latency.unlink(missing_ok=True)
    stats.unlink(missing_ok=True)
    env = {
        **os.environ,
        "EVALHARNESS_LATENCY_LOG": str(latency),
        "EVALHARNESS_SERVICE_STATS": str(stats),
        "EVALHARNESS_TOKEN": "bench-token-0123456789",  # serve wants 16+ characters
    }
    out = tmp / f"{mode}-{workers}.mcap"
    base = [sys.executable, "-m", "evalharness", "run", "--suite", str(scenario), "--quiet"]
    base += ["--workers", str(workers), "-o", str(out), "--force"]
    server = None
    if mode == "in-process":
        command = [*base, "--policy", f"{tmp / 'timed.py'}:Timed", "--checkpoint", ckpt]
    elif mode == "policy-service":
        command = [*base, "--policy", "plugin:early_fusion", "--checkpoint", ckpt]
        command.append("--policy-service")
    elif mode.startswith("unbatched"):  # Timed has act only: served one trial per instance
        command = [*base, "--policy", f"{tmp / 'timed.py'}:Timed", "--checkpoint", ckpt]
        command += ["--policy-service", "--policy-instances"]
        command.append(str(workers if mode.endswith("instances") else 1))
    else:
        port = _free_port()
        server = subprocess.Popen(
            [sys.executable, "-m", "evalharness", "serve", "--policy", "plugin:early_fusion",
             "--checkpoint", ckpt, "--port", str(port), "--stats-file", str(stats)],
            stdout=subprocess.PIPE, env=env, text=True,
        )  # fmt: skip
        assert server.stdout is not None and server.stdout.readline().startswith("serving")
        command = [*base, "--policy", f"remote:127.0.0.1:{port}"]
    started = time.perf_counter()
    proc = subprocess.Popen(command, env=env)
    rss = PeakRSS([proc.pid, *([server.pid] if server else [])])
    rss.start()
    proc.wait()
    wall = time.perf_counter() - started
    rss.stop.set()
    rss.join()
    if server is not None:
        server.terminate()
        server.wait(timeout=30)
    assert proc.returncode == 0, f"{mode} exited {proc.returncode}"
    lat = sorted(float(x) for x in latency.read_text().split()) or [float("nan")]
    batch = json.loads(stats.read_text())["mean_batch"] if stats.exists() else 1.0
    from evalharness.record.reader import read_run

    n = len(read_run(out).trials)
    return {
        "trials/s": n / wall,
        "p50 ms": 1000 * lat[len(lat) // 2],
        "p99 ms": 1000 * lat[min(len(lat) - 1, int(0.99 * len(lat)))],
        "mean batch": batch,
        "RSS MB": rss.peak / 2**20,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        (tmp / "timed.py").write_text(TIMED)
        scenario = tmp / "bench.toml"
        scenario.write_text(SCENARIO.format(episodes=args.episodes))
        subprocess.run(
            [sys.executable, "-m", "evalharness", "train", "--policy", "early_fusion",
             "--tasks", "reach-v3,button-press-topdown-v3", "--demos", "10", "--epochs", "20",
             "--out-dir", str(tmp / "ck")],
            check=True, capture_output=True,
        )  # fmt: skip
        ckpt = str(tmp / "ck" / "early_fusion" / "epoch_20.pt")
        modes = ("in-process", "policy-service", "remote")
        results: dict[tuple[str, int], list[dict[str, float]]] = {}
        for _ in range(args.repeats):
            for workers in (2, 4):
                for mode in modes:
                    results.setdefault((mode, workers), []).append(
                        run_once(mode, workers, ckpt, scenario, tmp)
                    )
        keys = ["trials/s", "p50 ms", "p99 ms", "mean batch", "RSS MB"]
        print(f"| workers | mode | {' | '.join(keys)} | vs in-process |")
        print("|---|---|" + "---|" * (len(keys) + 1))
        for workers in (2, 4):
            reference = statistics.median(r["trials/s"] for r in results[("in-process", workers)])
            for mode in modes:
                rows = results[(mode, workers)]
                med = {k: statistics.median(r[k] for r in rows) for k in keys}
                cells = [f"{med[k]:.2f}" if k != "RSS MB" else f"{med[k]:.0f}" for k in keys]
                ratio = med["trials/s"] / reference
                print(f"| {workers} | {mode} | {' | '.join(cells)} | {ratio:.2f} |")
        unbatched = ("unbatched", "unbatched-instances")
        for _ in range(args.repeats):
            for workers in (2, 4):
                for mode in unbatched:
                    results.setdefault((mode, workers), []).append(
                        run_once(mode, workers, ckpt, scenario, tmp)
                    )
        print("\nA policy without act_batch (trials/s; vs the in-process run above):")
        print("| workers | --policy-service | --policy-instances W | in-process |")
        print("|---|---|---|---|")
        for workers in (2, 4):
            rate = {
                m: statistics.median(r["trials/s"] for r in results[(m, workers)])
                for m in ("in-process", *unbatched)
            }
            ref = rate["in-process"]
            print(
                f"| {workers} | {rate['unbatched']:.2f} ({rate['unbatched'] / ref:.2f}) |"
                f" {rate['unbatched-instances']:.2f} ({rate['unbatched-instances'] / ref:.2f}) |"
                f" {ref:.2f} |"
            )


if __name__ == "__main__":
    main()
