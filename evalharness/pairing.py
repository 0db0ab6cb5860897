"""Pairing two runs by trial key (what `compare`, `report`, `gate` and `plan --pilot` test).

Two runs are comparable trial for trial only if they come from the same suite, master seed and
manifest (the exact trial set): then trial k saw the same scene in both. `allow_partial` pairs
the keys the runs share (e.g. one run was interrupted), provided the shared tasks are defined
identically; a different seed or suite is never pairable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from evalharness.errors import EvalHarnessError
from evalharness.record.reader import Run


@dataclass(frozen=True)
class Pairing:
    """Paired outcomes of two runs.

    frame: one row per paired trial: key, task, episode, trial, ok_base, ok_other (status ok),
        success_base, success_other (bool; errors/timeouts are failures), stage columns
        ``stage.<name>_base`` / ``_other``.
    dropped_base / dropped_other: keys only in that run (dropped by --allow-partial).
    errors_base / errors_other: trials with status error or timeout on each side.
    excluded: pairs removed by errors='exclude'.
    vanished: (task, pairs) of the tasks that errors='exclude' emptied: every pair of the task
        had an error or timeout on a side, so it has no table and is not tested.
    """

    frame: pd.DataFrame
    task_order: tuple[str, ...]
    dropped_base: int = 0
    dropped_other: int = 0
    errors_base: int = 0
    errors_other: int = 0
    excluded: int = 0
    vanished: tuple[tuple[str, int], ...] = ()


def _differences(base: Run, other: Run) -> list[str]:
    diffs = []
    sb, so = base.info["suite"], other.info["suite"]
    if sb["name"] != so["name"]:
        diffs.append(f"suite {sb['name']!r} vs {so['name']!r}")
    if base.info["seed"] != other.info["seed"]:
        diffs.append(f"seed {base.info['seed']} vs {other.info['seed']}")
    if base.info.get("repeat", 0) != other.info.get("repeat", 0):
        diffs.append(f"noise repeat {base.info.get('repeat', 0)} vs {other.info.get('repeat', 0)}")
    return diffs


def _manifest_differences(base: Run, other: Run) -> list[str]:
    sb, so = base.info["suite"], other.info["suite"]
    if sb["manifest_digest"] == so["manifest_digest"]:
        return []
    out = [f"manifest {sb['manifest_digest'][:19]}... vs {so['manifest_digest'][:19]}..."]
    if sb.get("overrides") != so.get("overrides"):
        out.append(
            f"overrides {json.dumps(sb.get('overrides'))} vs {json.dumps(so.get('overrides'))}"
        )
    return out


def _task_specs(run: Run) -> dict[str, dict[str, Any]]:
    return {
        t["name"]: {"horizon": t["horizon"], "options": t["options"]}
        for t in run.manifest.get("tasks", [])
    }


def _pair_ids(fb: pd.DataFrame, fo: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """An integer per trial key (suite, task, episode, trial, repeat), the same in both frames:
    merging on it is much faster than on the key strings."""
    parts = []
    for name in ("suite", "task"):
        codes, _ = pd.factorize(pd.concat([fb[name], fo[name]], ignore_index=True))
        parts.append(codes.astype(np.int64))
    for name in ("episode", "trial", "repeat"):
        parts.append(np.concatenate([fb[name].to_numpy(np.int64), fo[name].to_numpy(np.int64)]))
    ids = np.zeros(len(fb) + len(fo), dtype=np.int64)
    for part in parts:  # mixed radix: injective while the product of the ranges fits
        ids = ids * (int(part.max()) + 1) + part
    if np.prod([float(p.max()) + 1 for p in parts]) >= 2.0**62:
        ids = pd.factorize(pd.concat([fb["key"], fo["key"]], ignore_index=True))[0]
    return ids[: len(fb)], ids[len(fb) :]


def pair_runs(base: Run, other: Run, allow_partial: bool = False, errors: str = "fail") -> Pairing:
    """Pair two runs by trial key. Raises EvalHarnessError (exit 2) saying what differs."""
    if errors not in ("fail", "exclude"):
        raise EvalHarnessError(f"--errors must be 'fail' or 'exclude', got {errors!r}")
    label = f"{base.path} and {other.path}"
    hard = _differences(base, other)
    if hard:
        raise EvalHarnessError(f"cannot pair {label}: {'; '.join(hard)}")
    soft = _manifest_differences(base, other)
    if soft and not allow_partial:
        raise EvalHarnessError(
            f"cannot pair {label}: different trial sets ({'; '.join(soft)});"
            " pass --allow-partial to compare the trials they share"
        )
    spec_b, spec_o = _task_specs(base), _task_specs(other)
    for task in set(spec_b) & set(spec_o):
        if spec_b[task] != spec_o[task]:
            raise EvalHarnessError(
                f"cannot pair {label}: task {task!r} is defined differently"
                f" ({spec_b[task]} vs {spec_o[task]})"
            )
    fb, fo = base.trials, other.trials
    if len(fb) == 0 or len(fo) == 0:
        raise EvalHarnessError(f"cannot pair {label}: a run has no trials")
    cols = ["status", "success"]
    stage_cols = sorted({c for c in [*fb.columns, *fo.columns] if c.startswith("stage.")})
    left = fb.reindex(columns=["key", "task", "episode", "trial", *cols, *stage_cols])
    right = fo.reindex(columns=[*cols, *stage_cols])
    left["_id"], right["_id"] = _pair_ids(fb, fo)
    merged = pd.merge(left, right, on="_id", suffixes=("_base", "_other")).drop(columns="_id")
    # keys are unique within a run (the reader drops duplicates)
    only_b, only_o = len(fb) - len(merged), len(fo) - len(merged)
    if (only_b or only_o) and not allow_partial:
        raise EvalHarnessError(
            f"cannot pair {label}: {only_b} trials only in the first, {only_o} only in"
            " the second (an incomplete run?); pass --allow-partial to compare the shared ones"
        )
    if len(merged) == 0:
        raise EvalHarnessError(f"cannot pair {label}: no trial keys in common")
    merged["ok_base"] = merged["status_base"] == "ok"
    merged["ok_other"] = merged["status_other"] == "ok"
    errors_b = int((~merged["ok_base"]).sum())
    errors_o = int((~merged["ok_other"]).sum())
    excluded = 0
    before = merged["task"].value_counts()
    if errors == "exclude":
        keep = merged["ok_base"] & merged["ok_other"]
        excluded = int((~keep).sum())
        merged = merged[keep]
        if len(merged) == 0:
            raise EvalHarnessError(
                f"cannot compare {label} with --errors exclude: every one of the {excluded}"
                " paired trials has an error or timeout on at least one side (use --errors fail,"
                " or fix the errors and rerun the runs with --retry-errors)"
            )
    for side in ("base", "other"):
        merged[f"success_{side}"] = merged[f"success_{side}"].astype(bool) & merged[f"ok_{side}"]
    present = set(merged["task"].unique())
    order = [t for t in base.info["suite"].get("tasks", []) if t in present]
    order += sorted(present - set(order))
    merged = merged.sort_values(["episode", "trial"]).reset_index(drop=True)
    gone = [t for t in base.info["suite"].get("tasks", []) if t in before and t not in order]
    gone += sorted(set(before.index) - set(order) - set(gone))
    return Pairing(
        merged,
        tuple(order),
        only_b,
        only_o,
        errors_b,
        errors_o,
        excluded,
        tuple((t, int(before[t])) for t in gone),
    )
