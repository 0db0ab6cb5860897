"""`evalharness export RUN --lerobot DIR`: recorded trials out, as a LeRobot dataset.

Each chosen trial of the run is re-executed as `replay` re-executes it (the recorded scenario,
seeds, policy and checkpoint, through the same `rollout.run_trial`), with the suite rendering
what LeRobot's env of the benchmark shows a policy (Meta-World: the corner2 camera in LeRobot's
convention, `suites.metaworld`); rendering changes nothing the simulation computes, and every
re-executed outcome must be the recorded one (else nothing is written, exit 4). Each trial is one
episode: per step the observation before the action (``observation.image``,
``observation.state`` = the state's first 4 entries, as LeRobot's Meta-World env), the action
the env executed, the trial's language instruction as the episode's task, and
``next.success`` / ``next.done``. The dataset is written by LeRobot's own writer
(``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``) in the LeRobot
runtime (`lerobot_export.write_main`), so ``LeRobotDataset(repo_id, root=DIR)`` and
``lerobot-train --dataset.root=DIR`` read it.

The frames travel from the simulator to the writer as one ``.npz`` file per episode in a
temporary directory next to DIR (a 480 x 480 frame is 0.7 MB raw; a 100-step episode ~70 MB).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies.lerobot_dir import METAWORLD_STATE_DIM
from evalharness.scenarios import Trial

LEROBOT_FPS = 80  # lerobot/envs/configs.py: MetaworldEnv.fps (Meta-World's render_fps)
IMAGE_KEY = "observation.image"


def lerobot_options(options: Mapping[str, Any], camera_size: int) -> dict[str, Any]:
    """The trial's options with the images LeRobot's Meta-World env renders."""
    return {
        **options,
        "camera_obs": True,
        "cameras": ["corner2"],
        "camera_size": camera_size,
        "image_convention": "lerobot",
    }


class EpisodeRecorder:
    """A `run_trial` observer that keeps each step's observation and executed action."""

    def __init__(self) -> None:
        self.images: list[np.ndarray] = []
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.success: list[bool] = []
        self._obs: Any = None

    def reset(self, obs: Any) -> None:
        self._obs = obs

    def step(self, steps: int, action: np.ndarray, result: Any) -> None:
        obs = self._obs
        state = np.asarray(obs["state"] if isinstance(obs, Mapping) else obs, dtype=np.float64)
        self.states.append(state[:METAWORLD_STATE_DIM].astype(np.float32))
        self.images.append(np.asarray(obs["corner2_image"], dtype=np.uint8))
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.success.append(bool(result.success))
        self._obs = result.obs

    def save(self, path: Path, task: str, key: str) -> None:
        n = len(self.actions)
        done = np.zeros(n, dtype=bool)
        if n:
            done[-1] = True
        arrays: dict[str, Any] = {
            "state": np.stack(self.states) if n else np.zeros((0, METAWORLD_STATE_DIM)),
            "action": np.stack(self.actions) if n else np.zeros((0, 4)),
            "success": np.asarray(self.success, dtype=bool),
            "done": done,
            "meta": np.asarray(json.dumps({"task": task, "key": key})),
            "image": np.stack(self.images) if n else np.zeros((0, 1, 1, 3), np.uint8),
        }
        np.savez(path, **arrays)


def simulate(
    trials: Sequence[Trial],
    chosen: Sequence[Mapping[str, Any]],
    suite: Any,
    policy: Any,
    adapter: str,
    camera_size: int,
    workdir: Path,
    on_trial: Callable[[Any, list[Any], Mapping[str, Any]], None],
) -> list[Path]:
    """Re-execute `trials` (rendering LeRobot's images), one .npz per trial in `workdir`;
    raise ReplayMismatch (exit 4) on the first outcome that is not the recorded one."""
    from evalharness.replay import ReplayMismatch, compare_outcome, compared
    from evalharness.rollout import run_trial
    from evalharness.scenarios import key_string

    paths = []
    envs: dict[str, Any] = {}
    try:
        for i, (trial, recorded) in enumerate(zip(trials, chosen, strict=True)):
            options = lerobot_options(trial.options, camera_size)
            task = trial.key.task
            if task not in envs:
                for env in envs.values():
                    env.close()
                envs = {task: suite.make_env(task, options)}
            shown = replace(trial, options=options)
            recorder = EpisodeRecorder()
            record = run_trial(shown, envs[task], policy, adapter, observer=recorder)
            mismatches = compare_outcome(recorded, record) if compared(recorded, record) else []
            on_trial(record, mismatches, recorded)
            if mismatches or record.status != "ok":
                why = (
                    "; ".join(
                        f"{m.field} recorded {m.recorded!r}, exported {m.replayed!r}"
                        for m in mismatches
                    )
                    or f"it ended in {record.status}"
                )
                raise ReplayMismatch(
                    f"trial {key_string(trial.key, trial.repeat)} did not reproduce ({why}):"
                    " nothing written"
                )
            path = workdir / f"episode_{i:06d}.npz"
            recorder.save(path, trial.instruction or "", key_string(trial.key, trial.repeat))
            paths.append(path)
    finally:
        for env in envs.values():
            env.close()
    return paths


def write_dataset(runtime: Any, episodes: Sequence[Path], out: Path, repo_id: str) -> str:
    """Write `episodes` (the .npz files) as a LeRobot dataset at `out` with LeRobot's writer,
    in the LeRobot runtime; return what the writer printed (its summary line)."""
    from evalharness.runtime.base import module_command

    listing = out.parent / f".{out.name}.episodes.json"
    listing.write_text(json.dumps([str(p) for p in episodes]))
    try:
        proc = subprocess.run(
            module_command(
                runtime,
                "evalharness.lerobot_export:write_main",
                [str(listing), str(out), repo_id, str(LEROBOT_FPS)],
            ),
            env=runtime.environ(),
            capture_output=True,
            text=True,
        )
    finally:
        listing.unlink(missing_ok=True)
    if proc.returncode != 0:
        shutil.rmtree(out, ignore_errors=True)
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit code {proc.returncode}"
        raise EvalHarnessError(f"LeRobot's dataset writer failed: {last}")
    return proc.stdout.strip()


def export_lerobot(
    run: Any,
    chosen: Sequence[Mapping[str, Any]],
    policy: Any,
    suite: Any,
    out: Path,
    camera_size: int,
    runtime: Any,
    on_trial: Callable[[Any, list[Any], Mapping[str, Any]], None],
) -> str:
    from evalharness.replay import planned_trials

    plan = planned_trials(run)
    from evalharness.record.reader import trial_key_string

    trials = [plan[trial_key_string(r)] for r in chosen]
    workdir = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        episodes = simulate(
            trials,
            chosen,
            suite,
            policy,
            run.info["suite"]["adapter"],
            camera_size,
            workdir,
            on_trial,
        )
        return write_dataset(runtime, episodes, out, f"evalharness/{out.name}")
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
