"""The trial table in columns: how readers build `Run.trials`, and the ``trials.npz``
attachment that a closed version-2 run file carries (the fast path for large files).

Both paths build the frame with `Columns.frame()`, so a table read from the attachment and one
decoded message by message are the same DataFrame (a test holds this).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from evalharness.record.schema import STATUSES

BASE_COLUMNS = [
    "key",
    "suite",
    "task",
    "episode",
    "trial",
    "repeat",
    "scene_seed",
    "noise_seed",
    "status",
    "success",
    "steps",
    "duration_s",
    "error",
]
TABLE_VERSION = 1
_INT64 = (-(2**63), 2**63 - 1)


class Columns:
    """Decoded trials accumulated column by column, in file order."""

    def __init__(self) -> None:
        self.n = 0
        self.suite: list[str] = []
        self.task: list[str] = []
        self.ints: dict[str, list[int]] = {
            name: [] for name in ("episode", "trial", "repeat", "scene_seed", "noise_seed", "steps")
        }
        self.status: list[str] = []
        self.success: list[bool] = []
        self.duration_s: list[float] = []
        self.errors: dict[int, str] = {}
        self.stages: dict[str, list[bool | None]] = {}
        self.metrics: dict[str, list[float]] = {}

    def add(self, data: Mapping[str, Any]) -> None:
        """Append one decoded trial (schema.decode_trial's form, already checked)."""
        key = data["key"]
        self.suite.append(key["suite"])
        self.task.append(key["task"])
        ints = self.ints
        ints["episode"].append(key["episode"])
        ints["trial"].append(key["trial"])
        ints["repeat"].append(data.get("repeat", 0))
        ints["scene_seed"].append(data["scene_seed"])
        ints["noise_seed"].append(data["noise_seed"])
        ints["steps"].append(data["steps"])
        self.status.append(data["status"])
        self.success.append(data["success"])
        self.duration_s.append(float(data["duration_s"]))
        if data.get("error") is not None:
            self.errors[self.n] = data["error"]
        _append(self.stages, data["stages"], self.n, None)
        metrics = {k: (math.nan if v is None else float(v)) for k, v in data["metrics"].items()}
        _append(self.metrics, metrics, self.n, math.nan)
        self.n += 1

    def frame(self) -> pd.DataFrame:
        """The trials as a DataFrame sorted by (task, episode, trial, repeat): BASE_COLUMNS, then
        ``stage.<name>`` (bool, or object with NaN where a trial lacks the flag), then
        ``metric.<name>`` (float, NaN when missing or non-finite)."""
        if not self.n:
            return pd.DataFrame(columns=BASE_COLUMNS)
        ints = self.ints
        cols: dict[str, Any] = {
            "key": keys(self.suite, self.task, ints["episode"], ints["trial"], ints["repeat"]),
            "suite": self.suite,
            "task": self.task,
            **{n: ints[n] for n in ("episode", "trial", "repeat", "scene_seed", "noise_seed")},
            "status": self.status,
            "success": self.success,
            "steps": ints["steps"],
            "duration_s": self.duration_s,
            "error": [self.errors.get(i) for i in range(self.n)],
        }
        return _frame(cols, self.stages, self.metrics)

    def to_npz(self) -> bytes | None:
        """The table as ``trials.npz`` bytes (numpy arrays, no pickles), or None if a value does
        not fit its column type (readers then decode the messages)."""
        if not self.n or any(
            min(v) < _INT64[0] or max(v) > _INT64[1] for v in self.ints.values() if v
        ):
            return None
        suites, suite_codes = _codes(self.suite)
        tasks, task_codes = _codes(self.task)
        status_codes = np.array([STATUSES.index(s) for s in self.status], dtype=np.int8)
        stages = np.array(
            [[-1 if v is None else int(v) for v in col] for col in self.stages.values()],
            dtype=np.int8,
        ).reshape(len(self.stages), self.n)
        metrics = np.array(list(self.metrics.values()), dtype=np.float64).reshape(
            len(self.metrics), self.n
        )
        meta = {
            "version": TABLE_VERSION,
            "n": self.n,
            "suites": suites,
            "tasks": tasks,
            "statuses": list(STATUSES),
            "stages": list(self.stages),
            "metrics": list(self.metrics),
            "errors": {str(i): e for i, e in self.errors.items()},
        }
        out = io.BytesIO()
        arrays: dict[str, np.ndarray] = {
            n: np.array(v, dtype=np.int64) for n, v in self.ints.items()
        }
        np.savez(
            out,
            meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            suite=suite_codes,
            task=task_codes,
            status=status_codes,
            success=np.array(self.success, dtype=bool),
            duration_s=np.array(self.duration_s, dtype=np.float64),
            stages=stages,
            metrics=metrics,
            **arrays,  # type: ignore[arg-type]
        )
        return out.getvalue()


def frame_from_npz(data: bytes) -> tuple[pd.DataFrame, int]:
    """(trials frame, number of trials) from ``trials.npz`` bytes. Raises ValueError if the
    table is malformed."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]))
            arrays = {name: z[name] for name in z.files if name != "meta"}
    except (OSError, KeyError, EOFError, ValueError) as exc:
        raise ValueError(f"unreadable trial table ({exc})") from None
    try:
        return _table_frame(meta, arrays)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise ValueError(f"malformed trial table ({type(exc).__name__}: {exc})") from None


def _table_frame(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> tuple[pd.DataFrame, int]:
    n = int(meta["n"])
    if meta.get("version") != TABLE_VERSION or any(
        a.shape[-1] != n for a in arrays.values() if a.ndim
    ):
        raise ValueError("trial table of an unknown version or with ragged columns")
    suite = np.array(meta["suites"], dtype=object)[arrays["suite"]]
    task = np.array(meta["tasks"], dtype=object)[arrays["task"]]
    status = np.array(meta["statuses"], dtype=object)[arrays["status"]]
    if not n:
        return pd.DataFrame(columns=BASE_COLUMNS), 0
    error = np.full(n, None, dtype=object)
    for i, text in meta["errors"].items():
        error[int(i)] = text
    ints = {name: arrays[name] for name in ("episode", "trial", "repeat", "scene_seed")}
    cols: dict[str, Any] = {
        "key": _table_keys(meta, arrays),
        "suite": suite,
        "task": task,
        **ints,
        "noise_seed": arrays["noise_seed"],
        "status": status,
        "success": arrays["success"],
        "steps": arrays["steps"],
        "duration_s": arrays["duration_s"],
        "error": error,
    }
    stages: dict[str, Any] = {}
    for name, codes in zip(meta["stages"], arrays["stages"], strict=True):
        if (codes >= 0).all():
            stages[name] = codes.astype(bool)
        else:
            col = np.array([None, False, True], dtype=object)[codes + 1]
            stages[name] = col
    metrics = dict(zip(meta["metrics"], arrays["metrics"], strict=True))
    return _frame(cols, stages, metrics), n


def keys(suite: Any, task: Any, episode: Any, trial: Any, repeat: Any) -> list[str]:
    """The pairing keys 'suite/task/episode/trial' (+ '#repeat' when > 0), see
    scenarios.key_string."""
    return [
        f"{s}/{t}/{e}/{k}#{r}" if r else f"{s}/{t}/{e}/{k}"
        for s, t, e, k, r in zip(
            suite, task, _tolist(episode), _tolist(trial), _tolist(repeat), strict=True
        )
    ]


def _table_keys(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> list[str]:
    """`keys` of a trial table, built from its codes: one "suite/task/" string per code pair and
    one "episode/trial[#repeat]" string per distinct triple, then joined per trial (twice as
    fast as formatting every key, which holds the GIL while a second file is read)."""
    n_tasks = len(meta["tasks"])
    prefixes = np.array([f"{s}/{t}/" for s in meta["suites"] for t in meta["tasks"]], dtype=object)
    prefix = arrays["suite"].astype(np.int64) * n_tasks + arrays["task"].astype(np.int64)
    parts = [arrays[name].astype(np.int64) for name in ("episode", "trial", "repeat")]
    if any(len(p) and p.min() < 0 for p in parts):
        raise ValueError("negative episode, trial or repeat")
    widths = [int(p.max()) + 1 if len(p) else 1 for p in parts]
    if float(widths[0]) * widths[1] * widths[2] >= 2.0**62:  # no mixed radix: format each key
        return keys(
            np.array(meta["suites"], dtype=object)[arrays["suite"]],
            np.array(meta["tasks"], dtype=object)[arrays["task"]],
            *parts,
        )
    combined = (parts[0] * widths[1] + parts[1]) * widths[2] + parts[2]
    distinct, which = np.unique(combined, return_inverse=True)
    tails = np.array(
        [
            f"{e}/{k}#{r}" if r else f"{e}/{k}"
            for e, k, r in zip(
                (distinct // (widths[1] * widths[2])).tolist(),
                (distinct // widths[2] % widths[1]).tolist(),
                (distinct % widths[2]).tolist(),
                strict=True,
            )
        ],
        dtype=object,
    )
    joined: list[str] = (prefixes[prefix] + tails[which.reshape(-1)]).tolist()
    return joined


def _tolist(values: Any) -> list[Any]:
    return values.tolist() if isinstance(values, np.ndarray) else list(values)


def _frame(
    cols: dict[str, Any], stages: Mapping[str, Any], metrics: Mapping[str, Any]
) -> pd.DataFrame:
    for name, values in stages.items():
        values = np.asarray(values, dtype=object) if not isinstance(values, np.ndarray) else values
        if values.dtype == object:
            if all(v is not None for v in values):
                values = values.astype(bool)
            else:
                values = np.array([np.nan if v is None else v for v in values], dtype=object)
        cols[f"stage.{name}"] = values
    for name, values in metrics.items():
        cols[f"metric.{name}"] = np.asarray(values, dtype=np.float64)
    frame = pd.DataFrame(
        {
            name: (
                np.asarray(v, dtype=np.int64)
                if name in ("episode", "trial", "repeat", "scene_seed", "noise_seed", "steps")
                else v
            )
            for name, v in cols.items()
        }
    )
    frame = frame.sort_values(["task", "episode", "trial", "repeat"], kind="stable")
    return frame.reset_index(drop=True)


def _codes(values: list[str]) -> tuple[list[str], np.ndarray]:
    names = list(dict.fromkeys(values))
    index = {name: i for i, name in enumerate(names)}
    return names, np.array([index[v] for v in values], dtype=np.int32)


def _append(table: dict[str, list[Any]], values: Mapping[str, Any], n: int, fill: Any) -> None:
    for name, value in values.items():
        col = table.get(name)
        if col is None:
            col = table[name] = [fill] * n
        col.append(value)
    if len(values) != len(table):
        for col in table.values():
            if len(col) == n:
                col.append(fill)
