"""LIBERO benchmark (run by `nox -s bench`; not part of the test suite).

Measured side by side in one run, interleaved so that machine load hits both sides alike:

1. one LIBERO env in the runtime: steps/s and reset time without cameras and with the standard
   two 256 x 256 cameras (software EGL here);
2. `evalharness run --workers 1` (one runtime worker, the oracle served from the main
   environment, the whole CLI in a subprocess: start-up, service, run file) versus the same
   trials in a plain loop in one runtime process: trials/s and their ratio.

Needs `evalharness runtime install libero`.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evalharness.runtime import get_runtime

ROOT = Path(__file__).resolve().parents[2]
PROBE = str(ROOT / "tests" / "libero_probe.py")
TASKS = [
    "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
    "pick_up_the_butter_and_place_it_in_the_basket",
]


def probe(*args: str) -> dict:
    runtime = get_runtime("libero").require("the LIBERO benchmark")
    proc = subprocess.run(
        [str(runtime.python), "-I", PROBE, *args],
        capture_output=True,
        text=True,
        check=True,
        env=runtime.environ(),
    )
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def scenario(path: Path) -> Path:
    path.write_text(
        'name = "libero-bench"\nadapter = "libero"\nseed = 7\nepisodes = 3\ntrials = 1\n'
        "horizon = 280\n[options]\ncamera_obs = false\n"
        + "".join(f'[[tasks]]\nname = "{t}"\n' for t in TASKS)
    )
    return path


def main() -> None:
    rows = {"off": [], "default": []}
    for _ in range(2):
        for size in rows:
            rows[size].append(probe("cameras", TASKS[0], size, "100", "3"))
    for size, results in rows.items():
        label = "no cameras" if size == "off" else "2 cameras 256 x 256"
        best = max(results, key=lambda r: r["steps_per_s"])
        print(f"{label:>22}: {best['steps_per_s']:6.1f} steps/s, reset {best['reset_s']:.2f} s")
    ratio = max(r["steps_per_s"] for r in rows["off"]) / max(
        r["steps_per_s"] for r in rows["default"]
    )
    print(f"{'rendering costs':>22}: x{ratio:.1f} in steps/s")

    with tempfile.TemporaryDirectory() as tmp:
        suite = scenario(Path(tmp) / "bench.toml")
        loops, clis = [], []
        for _ in range(2):
            loops.append(probe("loop", str(suite), "0")["seconds"])
            begin = time.monotonic()
            cmd = [sys.executable, "-m", "evalharness", "run", "--policy", "plugin:oracle"]
            cmd += ["--suite", str(suite), "--workers", "1", "-o", str(Path(tmp) / "b.mcap")]
            subprocess.run([*cmd, "--quiet", "--force"], check=True)
            clis.append(time.monotonic() - begin)
    n = 3 * len(TASKS)
    loop_s, cli_s = min(loops), min(clis)
    print(f"{'plain loop (runtime)':>22}: {n / loop_s:.3f} trials/s")
    print(f"{'evalharness run -w 1':>22}: {n / cli_s:.3f} trials/s (served policy, run file)")
    print(f"{'ratio':>22}: {loop_s / cli_s:.2f}")


if __name__ == "__main__":
    main()
