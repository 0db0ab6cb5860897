"""Run files read by an independent, non-Python reader agree with evalharness's own reader.

tests/node/read_run.mjs reads each file with the official TypeScript MCAP library (@mcap/core,
pinned in tests/node/package-lock.json): McapIndexedReader over the summary and indexes, and
McapStreamReader with CRC validation over the whole file, plus its own CRC-32 of the summary,
data section, chunks and attachments. Its trials (keys, exact seeds, status, success) must be
the ones evalharness.record.reader.read_run returns. It needs `node` and
`npm ci --prefix tests/node`; without them these tests fail (they are never skipped).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
from helpers import write_run

from evalharness.record.reader import read_run, trial_key_string

ROOT = Path(__file__).resolve().parents[1]
NODE_DIR = ROOT / "tests" / "node"
SCRIPT = NODE_DIR / "read_run.mjs"
MCAP_CORE = NODE_DIR / "node_modules" / "@mcap" / "core" / "package.json"
MCAP_CORE_VERSION = "2.2.2"
INSTALL = "npm ci --prefix tests/node"
# the seed form each schema version writes: bare JSON integers, then strings of decimal digits
SEED_FORM = {1: "integer", 2: "string"}


def _node() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.fail(
            "node (Node.js >= 18) is not on PATH: it is needed to read run files with the"
            f" TypeScript MCAP library; install it, then run `{INSTALL}` from the repo root"
        )
    if not MCAP_CORE.is_file():
        pytest.fail(f"{MCAP_CORE.parent} is missing: run `{INSTALL}` from the repo root")
    version = json.loads(MCAP_CORE.read_text())["version"]
    if version != MCAP_CORE_VERSION:
        pytest.fail(
            f"@mcap/core {version} is installed in tests/node, the lock pins"
            f" {MCAP_CORE_VERSION}: run `{INSTALL}` from the repo root"
        )
    return node


def node_read(*paths: Path | str) -> dict[str, dict[str, Any]]:
    """Run read_run.mjs once on `paths`; its results by path (as given)."""
    proc = subprocess.run(
        [_node(), str(SCRIPT), *map(str, paths)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"read_run.mjs failed (exit {proc.returncode}):\n{proc.stderr}"
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["path"] for r in results] == list(map(str, paths))
    return {r["path"]: r for r in results}


def committed_run_files() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "-z", "*.mcap"], cwd=ROOT, capture_output=True, check=True
    ).stdout.decode()
    return sorted(p for p in out.split("\0") if p)


def check_agrees(node: dict[str, Any], path: Path) -> None:
    """The node reader's view of `path` is the Python reader's, and every CRC checks."""
    run = read_run(path)
    assert run.complete and run.problem is None, run.problem
    where = node["path"]

    assert node["profile"] == "evalharness", where
    assert node["schema_version"] == run.info["schema_version"], where
    assert node["n_trials"] == run.info["suite"]["n_trials"], where

    assert node["summary_crc"] != 0 and node["summary_crc_ok"] is True, where
    if node["data_section_crc"]:
        assert node["data_section_crc_ok"] is True, where
    else:
        assert node["data_section_crc_ok"] is None, where
    assert node["chunks"] >= min(1, len(run.records)) and node["chunk_crcs_ok"] is True, where
    assert node["attachment_crcs_ok"] is True, where
    assert {"scenario.toml", "manifest.json"} <= set(node["attachments"]), where
    assert "evalharness.run" in node["metadata"], where

    trials = node["trials"]
    assert node["statistics_message_count"] == len(trials) == len(run.records), where
    assert [t["key"] for t in trials] == [trial_key_string(r) for r in run.records], where
    for t, r in zip(trials, run.records, strict=True):
        assert int(t["scene_seed"]) == r["scene_seed"], (where, t["key"])
        assert int(t["noise_seed"]) == r["noise_seed"], (where, t["key"])
        assert (t["status"], t["success"]) == (r["status"], r["success"]), (where, t["key"])
    if node["schema_version"] >= 2:
        times = [int(t["log_time"]) for t in trials]
        if "replay" in run.info:  # trials one after another, on simulation time
            assert times == sorted(times), where
        else:  # a readable timeline: one second per planned trial
            assert all(t % 1_000_000_000 == 0 for t in times), where
        assert len(set(times)) == len(times), where
        assert node["data_section_crc"] and node["data_section_crc_ok"] is True, where
        assert [t["sequence"] for t in trials] == list(range(len(trials))), where
    expected_form = SEED_FORM.get(node["schema_version"])
    if trials and expected_form is not None:
        assert node["seed_form"] == expected_form, where


@pytest.fixture(scope="module")
def committed() -> dict[str, dict[str, Any]]:
    files = committed_run_files()
    assert files, "no committed run files (git ls-files '*.mcap')"
    return node_read(*files)


def test_committed_run_files_read_by_mcap_core_agree(committed):
    assert len(committed) >= 28
    big = 0
    for rel, node in committed.items():
        check_agrees(node, ROOT / rel)
        big += sum(int(t["scene_seed"]) >= 2**53 for t in node["trials"])
    assert big, "no seed beyond 2**53: the lossless seed path is not exercised"
    assert any("#" in t["key"] for node in committed.values() for t in node["trials"])


def test_fresh_run_file_read_by_mcap_core_agrees(tmp_path):
    """Whatever schema version the writer produces now reads the same with @mcap/core."""

    def outcome(trial):
        k = trial.key
        status = {(1, 2): "error", (2, 3): "timeout"}.get((k.episode, k.trial), "ok")
        return (k.episode + k.trial) % 2 == 0, status

    path = tmp_path / "fresh.mcap"
    written = write_run(path, outcome)
    node = node_read(path)[str(path)]
    check_agrees(node, path)
    assert len(node["trials"]) == len(written)
    assert {t["status"] for t in node["trials"]} == {"ok", "error", "timeout"}
    assert {t["success"] for t in node["trials"]} == {True, False}


def _shape_problems(ours: dict[str, Any], theirs: dict[str, Any], where: str) -> list[str]:
    """Fields of our schema missing from Foxglove's or of another type (recursively)."""
    problems = []
    consts = [o.get("const") for o in theirs.get("oneOf", [])]
    if consts and all(isinstance(c, int) for c in consts) and ours.get("type") == "integer":
        return []  # an enum (foxglove.LogLevel): declared as its integer type, which parsers take
    if ours.get("type") != theirs.get("type"):
        return [f"{where}: type {ours.get('type')!r}, Foxglove's {theirs.get('type')!r}"]
    if ours.get("contentEncoding") != theirs.get("contentEncoding"):
        problems.append(f"{where}: contentEncoding differs")
    if ours.get("type") == "array":
        return problems + _shape_problems(ours["items"], theirs["items"], where + "[]")
    for name, field in ours.get("properties", {}).items():
        if name not in theirs.get("properties", {}):
            problems.append(f"{where}.{name}: not in Foxglove's schema")
        else:
            problems += _shape_problems(field, theirs["properties"][name], f"{where}.{name}")
    return problems


def test_replay_channels_use_foxglove_published_schemas():
    """The replay file's foxglove.* schemas are Foxglove's own published JSON schemas
    (@foxglove/schemas 2.1.0, as its npm package exports them), verbatim: required lists, the
    LogLevel enum, the time bounds; and every replay schema passes the viewer parser rules."""
    from test_record_integrity import viewer_schema_problems

    from evalharness.replay import SCHEMAS

    names = [n.removeprefix("foxglove.") for n in SCHEMAS if n.startswith("foxglove.")]
    proc = subprocess.run(
        [_node(), str(NODE_DIR / "foxglove_schemas.mjs"), *names],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    published = json.loads(proc.stdout)
    assert {"FrameTransforms", "CompressedImage", "Log", "SceneUpdate"} <= set(published)
    for name, theirs in published.items():
        assert SCHEMAS[f"foxglove.{name}"] == theirs, name
    for name, schema in SCHEMAS.items():
        assert viewer_schema_problems(schema) == [], name


def strict(schema):
    """`schema` with no room for extra fields: additionalProperties false on every object."""
    if isinstance(schema, dict):
        out = {k: strict(v) for k, v in schema.items()}
        if out.get("type") == "object" and "properties" in out:
            out["additionalProperties"] = False
        return out
    if isinstance(schema, list):
        return [strict(v) for v in schema]
    return schema


def test_every_replay_message_is_strictly_valid_and_nan_is_null(tmp_path, cli):
    """A fresh replay's messages validate strictly (no extra fields, every required one) against
    the schemas their channels declare, which are Foxglove's for foxglove.*; a NaN in an
    observation is written as null (a gap in a plot), never as an invalid JSON literal; the
    trial record is stamped at the trial's start; the file is chunked by size."""
    import jsonschema
    from mcap.reader import make_reader

    from evalharness.replay import SCHEMAS

    run = cli("run", "--policy", "plugin:oracle", "--suite", "smoke", "--episodes", "1",
              "--trials", "2", "-o", "run.mcap", "--quiet", cwd=tmp_path)  # fmt: skip
    assert run.returncode == 0, run.stderr
    rep = cli("replay", "run.mcap", "--all", "-o", "replay.mcap", cwd=tmp_path)
    assert rep.returncode == 0, rep.stderr
    seen, starts, trials = set(), {}, []
    with open(tmp_path / "replay.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            declared = json.loads(schema.data)
            if schema.name.startswith("foxglove."):
                assert declared == SCHEMAS[schema.name]
            data = json.loads(message.data)
            jsonschema.validate(data, strict(declared))
            seen.add(schema.name)
            if channel.topic == "/evalharness/trial":
                trials.append(message.log_time)
            elif channel.topic == "/replay/action" and data["step"] == 1:
                starts.setdefault(len(starts), message.log_time)
    assert {"foxglove.Log", "foxglove.FrameTransforms", "foxglove.SceneUpdate"} <= seen
    assert "evalharness.Values" in seen
    n = len(read_run(tmp_path / "run.mcap").trials)
    assert len(trials) == len(starts) == n >= 2
    for i in range(n):  # each record at or before its trial's first action: at the start
        assert trials[i] <= starts[i] and (i + 1 == n or starts[i] < trials[i + 1])
    assert len(summary.chunk_indexes) < summary.statistics.message_count / 20
    from evalharness.record.writer import RunWriter
    from evalharness.replay_channels import Channels

    recorded = read_run(tmp_path / "run.mcap")
    with RunWriter(
        tmp_path / "nan.mcap", recorded.info, recorded.scenario_text, recorded.manifest
    ) as writer:
        Channels(writer, 32).values("/replay/obs/state", 0, 0, [1.0, float("nan"), float("inf")])
    with open(tmp_path / "nan.mcap", "rb") as fh:
        (message,) = [
            m for _, c, m in make_reader(fh).iter_messages() if c.topic != "/evalharness/trial"
        ]
    written = json.loads(message.data)  # strict JSON: no NaN literal
    assert written["values"] == [1.0, None, None]
    # the one exception to the schema (which Foxglove Studio must read: number items only)
    finite = {**written, "values": [v for v in written["values"] if v is not None]}
    jsonschema.validate(finite, strict(SCHEMAS["evalharness.Values"]))
    assert SCHEMAS["evalharness.Values"]["properties"]["values"]["items"] == {"type": "number"}


def test_a_replay_file_is_committed_and_read_by_mcap_core(committed):
    replays = [p for p in committed if "replay" in p]
    assert replays, "no committed replay file"
    for rel in replays:
        run = read_run(ROOT / rel)
        assert "replay" in run.info and run.complete
        assert committed[rel]["statistics_message_count"] == len(run.records)
