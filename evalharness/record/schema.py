"""Run file schema, version 2 (readers also read version 1).

An evalharness run file is an MCAP file with profile ``evalharness``:

* metadata record ``evalharness.run``: ``{"json": <run info JSON>, "sha256": <its digest>, ...}``.
  The run info holds the schema version, harness version, policy spec/args/checkpoint (+ content
  digest), suite name, adapter, manifest and file digests, command-line overrides, master seed,
  the command line, package versions, host and start time. MCAP metadata has no CRC, so the
  digest lets a reader refuse a corrupted header instead of trusting it. Version 2 adds the run
  info flattened to one entry per field (``policy.spec``, ``suite.name``, ...) so that viewers
  show it as key/value pairs; ``json`` stays the authoritative copy.
* attachments ``scenario.toml`` (the scenario file as given) and ``manifest.json`` (the exact
  trial set after overrides); version 2 adds ``trials.npz`` when the file is closed: the trial
  table in columns (file order), the fast path of readers of complete files.
* channel ``/evalharness/trial`` (message encoding ``json``, schema ``evalharness.trial`` in
  JSON Schema): one message per finished trial, each in its own CRC-checked chunk, flushed
  to disk before the next trial is recorded; ``sequence`` counts the trials 0, 1, 2, ... in
  file order. ``log_time`` is the trial's index in the run's plan times `LOG_STEP_NS` (version
  1: a key-derived pseudo-time), never the wall clock. Version 2 files carry a data section CRC.

Version 2 trial messages (`encode_trial`) differ from version 1 (and from the decoded form that
the Python API returns, `decode_trial`) only in their encoding: seeds are decimal strings (they
are 63-bit integers, which JavaScript's ``JSON.parse`` rounds), ``stages`` and ``metrics`` are
lists of ``{"name", "reached"}`` / ``{"name", "value"}`` (a non-finite metric has no
``value``), ``error`` is absent when there is none. Its JSON schema has no type unions, typed
enums and declared properties only, which Foxglove's and Lichtblick's parsers require.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

PROFILE = "evalharness"
RUN_METADATA = "evalharness.run"
SEQUENTIAL_METADATA = "evalharness.sequential"  # a sequential run's decision, when it stopped
EXECUTION_METADATA = "evalharness.execution"  # how a cluster run went (workers lost, re-runs)
TRIAL_TOPIC = "/evalharness/trial"
TRIAL_SCHEMA_NAME = "evalharness.trial"
SCENARIO_ATTACHMENT = "scenario.toml"
MANIFEST_ATTACHMENT = "manifest.json"
STATUSES = ("ok", "error", "timeout")

LOG_STEP_NS = 1_000_000_000  # one second of timeline per planned trial
TRIALS_ATTACHMENT = "trials.npz"
READABLE_VERSIONS = (1, 2)

_KEY: dict[str, Any] = {
    "type": "object",
    "required": ["suite", "task", "episode", "trial"],
    "properties": {
        "suite": {"type": "string"},
        "task": {"type": "string"},
        "episode": {"type": "integer", "minimum": 0},
        "trial": {"type": "integer", "minimum": 0},
    },
}
TRIAL_SCHEMA_V1: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": TRIAL_SCHEMA_NAME,
    "type": "object",
    "required": [
        "key",
        "scene_seed",
        "noise_seed",
        "status",
        "success",
        "stages",
        "metrics",
        "steps",
        "duration_s",
        "error",
    ],
    "properties": {
        "key": _KEY,
        "repeat": {"type": "integer", "minimum": 0},
        "scene_seed": {"type": "integer"},
        "noise_seed": {"type": "integer"},
        "status": {"enum": list(STATUSES)},
        "success": {"type": "boolean"},
        "stages": {"type": "object", "additionalProperties": {"type": "boolean"}},
        "metrics": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
        "steps": {"type": "integer", "minimum": 0},
        "duration_s": {"type": "number", "minimum": 0},
        "error": {"type": ["string", "null"]},
    },
}
_REQUIRED_FIELDS: tuple[str, ...] = tuple(TRIAL_SCHEMA_V1["required"])

_SEED = {
    "type": "string",
    "pattern": "^-?[0-9]+$",
    "description": "a 63-bit integer as a decimal string (exact in JavaScript)",
}
TRIAL_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": TRIAL_SCHEMA_NAME,
    "description": "One finished evalharness trial (run-file schema version 2).",
    "type": "object",
    "required": [n for n in _REQUIRED_FIELDS if n != "error"],
    "properties": {
        "key": _KEY,
        "repeat": {"type": "integer", "minimum": 0},
        "scene_seed": _SEED,
        "noise_seed": _SEED,
        "status": {"type": "string", "enum": list(STATUSES)},
        "success": {"type": "boolean"},
        "stages": {
            "type": "array",
            "description": "stage flags in protocol order: reached at any step of the trial",
            "items": {
                "type": "object",
                "required": ["name", "reached"],
                "properties": {"name": {"type": "string"}, "reached": {"type": "boolean"}},
            },
        },
        "metrics": {
            "type": "array",
            "description": "end-of-trial metrics; a non-finite value is recorded without value",
            "items": {
                "type": "object",
                "required": ["name"],
                "properties": {"name": {"type": "string"}, "value": {"type": "number"}},
            },
        },
        "steps": {"type": "integer", "minimum": 0},
        "duration_s": {"type": "number", "minimum": 0},
        "error": {"type": "string", "description": "why a trial is not ok (absent when ok)"},
    },
}
TRIAL_SCHEMA_BYTES = json.dumps(TRIAL_SCHEMA, sort_keys=True).encode()
_INTEGER = re.compile(r"-?[0-9]+")


def encode_trial(data: Mapping[str, Any]) -> dict[str, Any]:
    """The version-2 message of a decoded trial (see the module docstring)."""
    message: dict[str, Any] = {
        "key": dict(data["key"]),
        "repeat": data.get("repeat", 0),
        "scene_seed": str(data["scene_seed"]),
        "noise_seed": str(data["noise_seed"]),
        "status": data["status"],
        "success": data["success"],
        "stages": [{"name": k, "reached": v} for k, v in data["stages"].items()],
        "metrics": [
            {"name": k}
            if v is None or (isinstance(v, float) and not math.isfinite(v))
            else {"name": k, "value": v}
            for k, v in data["metrics"].items()
        ],
        "steps": data["steps"],
        "duration_s": data["duration_s"],
    }
    if data.get("error") is not None:
        message["error"] = data["error"]
    return message


def decode_trial(message: Any, version: int) -> dict[str, Any]:
    """The decoded form of a trial message of schema `version` (what the Python API returns:
    integer seeds, ``stages``/``metrics`` as dicts, ``error`` None when absent). Raises
    ValueError on a message that does not have the version's shape."""
    if version == 1:
        if not isinstance(message, dict):
            raise ValueError("not an object")
        return message
    if not isinstance(message, dict):
        raise ValueError("not an object")
    data = dict(message)
    for name in ("scene_seed", "noise_seed"):
        value = data.get(name)
        if not isinstance(value, str) or not _INTEGER.fullmatch(value):
            raise ValueError(f"bad {name}")
        data[name] = int(value)
    stages, metrics = data.get("stages"), data.get("metrics")
    if not isinstance(stages, list) or not all(
        isinstance(s, dict) and isinstance(s.get("name"), str) and "reached" in s for s in stages
    ):
        raise ValueError("bad stages")
    if not isinstance(metrics, list) or not all(
        isinstance(m, dict) and isinstance(m.get("name"), str) for m in metrics
    ):
        raise ValueError("bad metrics")
    data["stages"] = {s["name"]: s["reached"] for s in stages}
    data["metrics"] = {m["name"]: m.get("value") for m in metrics}
    data["error"] = data.get("error")
    return data


def flatten_info(info: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """The run info as flat key/value strings for viewers: nested objects become dotted keys,
    strings stay as they are, other values are JSON."""
    flat: dict[str, str] = {}
    for name, value in info.items():
        key = f"{prefix}{name}"
        if isinstance(value, Mapping) and value:
            flat.update(flatten_info(value, f"{key}."))
        else:
            flat[key] = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return flat


def check_trial(data: object) -> str | None:
    """Validate a decoded trial (`decode_trial`); return the problem or None.

    A hand-written check of the schema above (no jsonschema dependency)."""
    if not isinstance(data, dict):
        return "not an object"
    for name in _REQUIRED_FIELDS:
        if name not in data:
            return f"missing {name}"
    key = data["key"]
    if (
        not isinstance(key, dict)
        or not isinstance(key.get("suite"), str)
        or not isinstance(key.get("task"), str)
    ):
        return "bad key"
    for name in ("episode", "trial"):
        if not _is_int(key.get(name)) or key[name] < 0:
            return f"bad key.{name}"
    for name in ("scene_seed", "noise_seed", "steps"):
        if not _is_int(data[name]):
            return f"bad {name}"
    if data["status"] not in STATUSES or not isinstance(data["success"], bool):
        return "bad status/success"
    if data["status"] != "ok" and data["success"]:
        return "a failed trial cannot be a success"
    if not isinstance(data["stages"], dict) or not all(
        isinstance(v, bool) for v in data["stages"].values()
    ):
        return "bad stages"
    if not isinstance(data["metrics"], dict) or not all(
        v is None or (isinstance(v, int | float) and not isinstance(v, bool))
        for v in data["metrics"].values()
    ):
        return "bad metrics"
    if not isinstance(data["duration_s"], int | float) or (
        data["error"] is not None and not (isinstance(data["error"], str))
    ):
        return "bad duration/error"
    if "repeat" in data and (not _is_int(data["repeat"]) or data["repeat"] < 0):
        return "bad repeat"
    return None


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
