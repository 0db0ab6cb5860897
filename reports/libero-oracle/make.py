"""The LIBERO oracle table: the scripted pick-and-place expert on every task it covers, per
suite, at action noise 0 and 0.1, with throughput. Run from the repository's root (after
`evalharness runtime install libero`):

    python reports/libero-oracle/make.py [SUITE:NOISE ...]

Writes reports/libero-oracle/oracle.md, oracle.json and one run file per (suite, noise); with
arguments (e.g. libero-90:0.1) only those are run again, the others kept from oracle.json."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from evalharness.record.reader import read_run
from evalharness.suites.libero import pick_and_place, task_table

OUT = Path("reports/libero-oracle")
EPISODES = {
    "libero-spatial": 5,
    "libero-object": 5,
    "libero-goal": 5,
    "libero-10": 5,
    "libero-90": 1,
}
NOISE = (0.0, 0.1)


def main() -> None:
    only = set(sys.argv[1:])
    previous = {}
    if only and (OUT / "oracle.json").exists():
        previous = {
            f"{r['suite']}:{r['noise_std']:g}": r
            for r in json.loads((OUT / "oracle.json").read_text())
        }
    rows = []
    for suite, episodes in EPISODES.items():
        folder = suite.replace("-", "_")
        tasks = [t for t, i in task_table().items() if i["suite"] == folder]
        covered = [t for t in tasks if pick_and_place(t) is not None]
        for noise in NOISE:
            if only and f"{suite}:{noise:g}" not in only:
                rows.append(previous[f"{suite}:{noise:g}"])
                continue
            out = OUT / f"{suite}-noise{noise:g}.mcap"
            cmd = [
                "evalharness",
                "run",
                "--policy",
                "plugin:oracle",
                "--policy-arg",
                f"noise_std={noise:g}",
                "--suite",
                suite,
                "--tasks",
                ",".join(covered),
                "--episodes",
                str(episodes),
                "--trials",
                "1",
                "--workers",
                "2",
                "-o",
                str(out),
                "--force",
                "--quiet",
            ]
            begin = time.monotonic()
            subprocess.run(cmd, check=True)
            wall = time.monotonic() - begin
            frame = read_run(out).trials
            rows.append(
                {
                    "suite": suite,
                    "noise_std": noise,
                    "tasks": f"{len(covered)} of {len(tasks)}",
                    "trials": len(frame),
                    "successes": int(frame["success"].sum()),
                    "success_pct": round(100 * float(frame["success"].mean()), 1),
                    "errors": int((frame["status"] != "ok").sum()),
                    "wall_s": round(wall, 1),
                    "trials_per_s": round(len(frame) / wall, 3),
                    "steps_per_s": round(float(frame["steps"].sum()) / wall, 1),
                }
            )
            print(rows[-1], file=sys.stderr)
    (OUT / "oracle.json").write_text(json.dumps(rows, indent=1) + "\n")
    lines = [
        "# LIBERO: the scripted pick-and-place oracle, per suite",
        "",
        "Made by `python reports/libero-oracle/make.py` on the 2-core development machine (2",
        "runtime workers, cameras off: the oracle reads the simulator state; wall time includes",
        "starting the workers and the policy service). Tasks: those whose goal puts one object",
        "in or on another (the others have no scripted expert).",
        "",
        "| suite | noise_std | tasks covered | trials | success | rate % | errors | trials/s"
        " | steps/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['suite']} | {r['noise_std']:g} | {r['tasks']} | {r['trials']} |"
            f" {r['successes']}/{r['trials']} | {r['success_pct']} | {r['errors']} |"
            f" {r['trials_per_s']} | {r['steps_per_s']} |"
        )
    (OUT / "oracle.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
