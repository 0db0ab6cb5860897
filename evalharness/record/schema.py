"""Run file schema, version 1.

An evalharness run file is an MCAP file with profile ``evalharness``:

* metadata record ``evalharness.run``: ``{"json": <run info JSON>, "sha256": <its digest>}``.
  The run info holds the schema version, harness version, policy spec/args/checkpoint (+ content
  digest), suite name, adapter, manifest and file digests, command-line overrides, master seed,
  the command line, package versions, host and start time. MCAP metadata has no CRC, so the
  digest lets a reader refuse a corrupted header instead of trusting it.
* attachments ``scenario.toml`` (the scenario file as given) and ``manifest.json`` (the exact
  trial set after overrides);
* channel ``/evalharness/trial`` (message encoding ``json``, schema ``evalharness.trial`` in
  JSON Schema): one message per finished trial, each in its own CRC-checked chunk, flushed
  to disk before the next trial is recorded. ``log_time`` is derived from the trial key.
"""

from __future__ import annotations

import json

PROFILE = "evalharness"
RUN_METADATA = "evalharness.run"
SEQUENTIAL_METADATA = "evalharness.sequential"  # a sequential run's decision, when it stopped
TRIAL_TOPIC = "/evalharness/trial"
TRIAL_SCHEMA_NAME = "evalharness.trial"
SCENARIO_ATTACHMENT = "scenario.toml"
MANIFEST_ATTACHMENT = "manifest.json"
STATUSES = ("ok", "error", "timeout")

TRIAL_SCHEMA = {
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
        "key": {
            "type": "object",
            "required": ["suite", "task", "episode", "trial"],
            "properties": {
                "suite": {"type": "string"},
                "task": {"type": "string"},
                "episode": {"type": "integer", "minimum": 0},
                "trial": {"type": "integer", "minimum": 0},
            },
        },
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
_REQUIRED_FIELDS: tuple[str, ...] = tuple(TRIAL_SCHEMA["required"])
TRIAL_SCHEMA_BYTES = json.dumps(TRIAL_SCHEMA, sort_keys=True).encode()


def check_trial(data: object) -> str | None:
    """Validate a decoded trial message against schema 1; return the problem or None.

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
