"""LeRobot's own evaluator against ours, side by side (run by `nox -s bench`; not a test).

One LeRobot policy, trained here by LeRobot's own `lerobot-train` on oracle demonstrations that
`evalharness export --lerobot` wrote, is evaluated on the same Meta-World tasks twice, at the
same parallelism (2 cores):

* `lerobot-eval --env.type=metaworld` (LeRobot's env, its vector env of `--batch-size` envs,
  one process, asynchronous envs off as by default), and
* `evalharness run --policy lerobot:DIR --suite metaworld-lerobot` (our Meta-World adapter in
  LeRobot's image convention, 2 simulator workers, the policy served batched by the LeRobot
  runtime).

Printed: per task the successes under each, Fisher's exact test of "the same success rate"
(two-sided; the episodes are different draws of the same scene distribution, so the test is
unpaired), and both wall times. Per-episode agreement is not available on Meta-World: see the
README ("Evaluating a LeRobot policy") for why lerobot-eval's episodes cannot be aligned with
any seed. Training dominates: lerobot-train took 3.2 s a step here on an idle machine (2 cores,
480-pixel frames, batch 16), ~2.2 h for the default 2,500 steps; --quick is a smoke run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from scipy.stats import fisher_exact

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from evalharness.runtime import get_runtime  # noqa: E402

RUNTIME = get_runtime("lerobot")
TASKS = ("drawer-close-v3", "button-press-topdown-v3")


def evalharness(*args: str, cwd: Path) -> None:
    subprocess.run([sys.executable, "-m", "evalharness", *args], cwd=cwd, check=True)


def lerobot(tool: str, *args: str, cwd: Path) -> None:
    subprocess.run(
        [str(RUNTIME.path / "bin" / tool), *args], cwd=cwd, check=True, env=RUNTIME.environ()
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=25, help="oracle episodes per task")
    parser.add_argument("--steps", type=int, default=2500, help="lerobot-train steps")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes per task")
    parser.add_argument("--work", type=Path, default=None, help="keep everything here")
    parser.add_argument("--quick", action="store_true", help="a smoke run of this script")
    args = parser.parse_args()
    if args.quick:
        args.demos, args.steps, args.episodes = 2, 20, 2
    RUNTIME.require("this benchmark")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-lerobot-"))
    work.mkdir(parents=True, exist_ok=True)
    tasks = ",".join(TASKS)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    reuse = (work / "ds" / "meta" / "info.json").exists()  # --work of an earlier run: kept
    if not reuse:
        evalharness("run", "--policy", "plugin:oracle", "--suite", "metaworld-lerobot", "--tasks",
                tasks, "--episodes", str(args.demos), "--trials", "1", "--seed", "1",
                "-o", "demos.mcap", "--force", "--quiet", cwd=work)  # fmt: skip
        evalharness("export", "demos.mcap", "--lerobot", "ds", "--successes", "--force", cwd=work)
        timings["demonstrations + export"] = time.perf_counter() - t

    t = time.perf_counter()
    policy = work / "train" / "checkpoints" / "last" / "pretrained_model"
    if not policy.exists():
        lerobot("lerobot-train", "--dataset.repo_id=evalharness/ds", f"--dataset.root={work / 'ds'}",
            "--dataset.video_backend=pyav", "--policy.type=diffusion", "--policy.device=cpu",
            "--policy.push_to_hub=false", "--policy.resize_shape=[96,96]",
            "--policy.down_dims=[64,128,256]", "--policy.num_inference_steps=10",
            "--policy.noise_scheduler_type=DDIM", f"--output_dir={work / 'train'}",
            f"--steps={args.steps}", f"--save_freq={args.steps}", "--batch_size=16",
            "--eval_freq=0", "--num_workers=1", "--wandb.enable=false", "--seed=1",
            cwd=work)  # fmt: skip
        timings["lerobot-train"] = time.perf_counter() - t

    t = time.perf_counter()
    lerobot("lerobot-eval", f"--policy.path={policy}", "--policy.device=cpu",
            "--env.type=metaworld", f"--env.task={tasks}", f"--eval.n_episodes={args.episodes}",
            "--eval.batch_size=2", "--seed=1000", f"--output_dir={work / 'lerobot-eval'}",
            cwd=work)  # fmt: skip
    timings["lerobot-eval"] = time.perf_counter() - t
    info = json.loads((work / "lerobot-eval" / "eval_info.json").read_text())

    t = time.perf_counter()
    evalharness("run", "--policy", f"lerobot:{policy}", "--suite", "metaworld-lerobot",
                "--tasks", tasks, "--episodes", str(args.episodes), "--trials", "1",
                "--workers", "2", "-o", "ours.mcap", "--force",
                "--quiet", cwd=work)  # fmt: skip
    timings["evalharness run"] = time.perf_counter() - t

    from evalharness.record.reader import read_run

    ours = read_run(work / "ours.mcap").trials
    print(f"\nLeRobot diffusion policy ({args.steps} steps), {args.episodes} episodes per task")
    print("| task | lerobot-eval | evalharness | Fisher exact p |")
    print("|---|---|---|---|")
    for task in TASKS:
        theirs = per_task(info, task)
        mine = ours[ours["task"] == task]["success"].astype(bool).tolist()
        a, b = sum(theirs), sum(mine)
        p = fisher_exact([[a, len(theirs) - a], [b, len(mine) - b]]).pvalue
        print(f"| {task} | {a}/{len(theirs)} | {b}/{len(mine)} | {p:.2f} |")
    print("\n| step | wall time |")
    print("|---|---|")
    for name, seconds in timings.items():
        print(f"| {name} | {seconds / 60:.1f} min |")
    print(f"\n(everything in {work})")


def per_task(info: dict, task: str) -> list[bool]:
    """lerobot-eval's per-episode successes of one task (eval_info.json: `per_task`, one entry
    per (task_group, task_id); a Meta-World task named alone is its own group, task_id 0)."""
    for entry in info.get("per_task", []):
        if entry.get("task_group") == task:
            return [bool(s) for s in entry["metrics"]["successes"]]
    raise SystemExit(f"eval_info.json has no entry for {task}: {info.get('per_task')}")


if __name__ == "__main__":
    main()
