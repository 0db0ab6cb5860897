"""Run-file integrity: damaged trials are detected, counted and never guessed; --repair keeps
every intact trial; version 1 files still read; the version-2 trial schema is one that
Foxglove's and Lichtblick's JSON-schema parsers accept; the fast columnar path reads the same
table as decoding every message."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from helpers import write_run
from mcap.reader import make_reader

from evalharness.record.reader import read_run
from evalharness.record.schema import TRIAL_SCHEMA, TRIAL_SCHEMA_V1

ROOT = Path(__file__).resolve().parents[1]
TWENTY = """
name = "twenty"
adapter = "metaworld"
seed = 3
episodes = 5
trials = 4
horizon = 10
[[tasks]]
name = "reach-v3"
"""


def outcome(trial):
    k = trial.key
    return (k.episode + k.trial) % 3 != 0, "error" if (k.episode, k.trial) == (4, 1) else "ok"


def twenty(path: Path, close: bool = True) -> Path:
    write_run(path, outcome, scenario_text=TWENTY, close=close)
    return path


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of every chunk, from the python mcap library's summary (independent of
    the reader under test)."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def damage(path: Path, offset: int, out: Path) -> Path:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    out.write_bytes(bytes(data))
    return out


@pytest.mark.parametrize("closed", [True, False], ids=["closed", "unclosed"])
@pytest.mark.parametrize("where", ["opcode", "crc"])
def test_a_damaged_trial_is_reported_and_repair_keeps_every_intact_one(
    tmp_path, cli, closed, where
):
    """One damaged chunk in the middle (the 6th of 20 trials): 19 trials read, 1 reported
    unreadable, in a closed file (through the chunk index) and in one without a footer (in
    file order). `inspect` says so and `--check` fails; `--repair` keeps all 19."""
    good = twenty(tmp_path / "good.mcap", close=closed)
    offset, length = chunk_offsets(twenty(tmp_path / "indexed.mcap"))[5]
    # the opcode byte of the chunk, or a byte of its trial message (caught by the chunk CRC)
    bad = damage(good, offset if where == "opcode" else offset + length - 20, tmp_path / "b.mcap")
    intact = read_run(good)
    run = read_run(bad)
    assert run.damaged == 1 and not run.complete
    assert len(run.trials) == 19
    lost = set(intact.trials["key"]) - set(run.trials["key"])
    assert lost == {"twenty/reach-v3/1/1"}  # the 6th trial of the plan
    kept = intact.trials[intact.trials["key"] != "twenty/reach-v3/1/1"].reset_index(drop=True)
    pd.testing.assert_frame_equal(run.trials, kept)

    shown = cli("inspect", str(bad))
    assert shown.returncode == 0
    assert "DAMAGED: 1 trials unreadable" in shown.stdout
    checked = cli("inspect", "--check", str(bad))
    assert checked.returncode == 2 and "DAMAGED: 1 trials unreadable" in checked.stderr
    assert cli("inspect", "--check", str(twenty(tmp_path / "ok.mcap"))).returncode == 0

    repaired = tmp_path / "fixed" / "r.mcap"
    proc = cli("inspect", str(bad), "--repair", str(repaired))
    assert proc.returncode == 0, proc.stderr
    assert "kept 19 trials, lost 1 (unreadable)" in proc.stdout
    copy = read_run(repaired)
    assert copy.complete and copy.damaged == 0 and copy.missing == 1
    pd.testing.assert_frame_equal(copy.trials, kept)
    assert cli("inspect", "--check", str(repaired)).returncode == 0


def test_flipped_opcode_is_not_read_as_a_complete_file(tmp_path):
    """The MCAP readers skip a record of unknown opcode; the summary's message count and the
    gap in `sequence` reveal the trial it held."""
    good = twenty(tmp_path / "good.mcap")
    offset, _ = chunk_offsets(good)[5]
    run = read_run(damage(good, offset, tmp_path / "bad.mcap"))
    assert not run.complete and run.damaged == 1
    assert "unreadable" in (run.problem or "")


def test_attachment_summary_and_data_crcs_are_verified(tmp_path):
    good = twenty(tmp_path / "good.mcap")
    data = good.read_bytes()
    # a byte of the scenario attachment: refused (the trial set is no longer known)
    at = data.index(b'name = "twenty"')
    bad = damage(good, at + 3, tmp_path / "attachment.mcap")
    with pytest.raises(Exception, match="scenario or manifest attachment missing or damaged"):
        read_run(bad)
    # the summary: read in file order instead, every trial kept, the damage reported
    footer_summary_start = int.from_bytes(data[-8 - 4 - 16 : -8 - 4 - 8], "little")
    run = read_run(damage(good, footer_summary_start + 30, tmp_path / "summary.mcap"))
    assert len(run.trials) == 20 and run.damaged == 0
    assert not run.complete and "summary" in (run.problem or "")
    # the columnar table: reported, and the trials decoded from the messages instead
    at = data.index(b"trials.npz")
    run = read_run(damage(good, at + 200, tmp_path / "table.mcap"), records=False)
    assert len(run.trials) == 20 and not run.complete
    pd.testing.assert_frame_equal(run.trials, read_run(good).trials)


def test_fast_table_path_reads_the_same_frame_as_the_messages(tmp_path):
    """records=False of a closed v2 file reads the columnar attachment; it must be the frame
    decoded message by message (mixed stages, a metric that is missing or non-finite, errors)."""
    from evalharness.record.writer import RunWriter
    from evalharness.rollout import TrialRecord
    from evalharness.scenarios import parse_scenario

    sc = parse_scenario(TWENTY, "twenty.toml")
    info = json.loads(json.dumps(read_run(twenty(tmp_path / "t.mcap")).info))
    path = tmp_path / "mixed.mcap"
    with RunWriter(path, info, sc.source_text, sc.manifest()) as writer:
        for i, trial in enumerate(reversed(sc.trials())):  # completion order != plan order
            stages = {"approach": True, "grasp": i % 2 == 0}
            if i % 5 == 0:
                stages["lift"] = i % 10 == 0
            metrics = {"d": i * 0.25, "nan": float("nan")} if i % 3 else {"d": 1.0}
            writer.write(
                TrialRecord.of(
                    trial,
                    "ok" if i % 7 else "timeout",
                    bool(i % 7) and i % 2 == 0,
                    stages=stages,
                    metrics=metrics,
                    steps=i,
                    duration_s=0.5,
                    error=None if i % 7 else "took too long",
                )
            )
    fast = read_run(path, records=False)
    slow = read_run(path)
    assert fast.complete and slow.complete and fast.records == ()
    pd.testing.assert_frame_equal(fast.trials, slow.trials)
    assert set(fast.trials["stage.lift"].map(repr)) == {"True", "False", "nan"}
    assert fast.trials["error"].notna().sum() == 3


def test_version_1_files_still_read():
    # a schema-1 file written by evalharness before schema 2 (the sweep report's first epoch)
    v1 = ROOT / "tests" / "fixtures" / "schema-v1-epoch_1.mcap"
    run = read_run(v1)
    assert run.info["schema_version"] == 1 and run.complete and run.damaged == 0
    assert len(run.trials) == run.planned == 20
    assert all(isinstance(r["scene_seed"], int) for r in run.records)
    pd.testing.assert_frame_equal(read_run(v1, records=False).trials, run.trials)


def test_run_info_is_key_value_metadata_for_viewers(tmp_path):
    path = twenty(tmp_path / "t.mcap")
    with open(path, "rb") as fh:
        (meta,) = [m for m in make_reader(fh).iter_metadata() if m.name == "evalharness.run"]
    info = json.loads(meta.metadata["json"])
    assert meta.metadata["policy.spec"] == info["policy"]["spec"] == "plugin:test"
    assert meta.metadata["suite.name"] == "twenty"
    assert meta.metadata["schema_version"] == "2"
    assert meta.metadata["sha256"]


# -- Foxglove / Lichtblick JSON-schema rules -----------------------------------------------------
# The rules of `parseJsonSchema` in Lichtblick's packages/mcap-support (and Foxglove's, which it
# forked): every object has "type": "object" and "properties"; each property's "type" is one of
# boolean, string (no contentEncoding but base64), number, integer, object (recursively) or
# array whose items are boolean, string, number, integer or object; nothing else (no unions,
# no null, no enum without a type, no object without properties).


def viewer_schema_problems(schema: dict, where: str = "$") -> list[str]:
    if schema.get("type") != "object":
        return [f"{where}: expected type object, got {schema.get('type')!r}"]
    props = schema.get("properties")
    if not isinstance(props, dict):
        return [f"{where}: object without properties"]
    problems = []
    for name, field in props.items():
        kind = field.get("type")
        here = f"{where}.{name}"
        consts = [o.get("const") for o in field.get("oneOf", [])]
        if kind is None and consts and all(isinstance(c, int) for c in consts):
            continue  # an enum (foxglove.LogLevel): an integer to a parser
        if kind in ("boolean", "number", "integer"):
            continue
        if kind == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                problems.append(f"{here}: unsupported contentEncoding")
        elif kind == "object":
            problems += viewer_schema_problems(field, here)
        elif kind == "array":
            item = field.get("items", {})
            if isinstance(item.get("type"), list):  # nullable items: ["number", "null"]
                kinds = [k for k in item["type"] if k != "null"]
                item = {**item, "type": kinds[0] if len(kinds) == 1 else kinds}
            consts = [o.get("const") for o in item.get("oneOf", [])]
            if item.get("type") is None and consts and all(isinstance(c, int) for c in consts):
                continue  # an array of an enum
            if item.get("type") == "object":
                problems += viewer_schema_problems(item, here + "[]")
            elif item.get("type") not in ("boolean", "string", "number", "integer"):
                problems.append(f"{here}: unsupported array item type {item.get('type')!r}")
            elif item.get("type") == "string" and "contentEncoding" in item:
                problems.append(f"{here}: contentEncoding on array items")
        else:
            problems.append(f"{here}: unsupported field type {kind!r}")
    return problems


def test_trial_schema_passes_the_viewer_parser_rules():
    assert viewer_schema_problems(TRIAL_SCHEMA) == []
    # the checker catches what made viewers drop version 1's topic
    v1 = viewer_schema_problems(TRIAL_SCHEMA_V1)
    assert any("status" in p for p in v1) and any("error" in p for p in v1)
    assert any("stages" in p for p in v1)


def test_v2_messages_validate_against_their_schema(tmp_path):
    """Every message of a v2 run file, and every channel of the committed replay file, is valid
    under the JSON schema its channel declares (types included, by jsonschema)."""
    import jsonschema

    path = twenty(tmp_path / "t.mcap")
    with open(path, "rb") as fh:
        messages = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages()]
    assert len(messages) == 20
    replay = ROOT / "reports" / "replay-early-fusion" / "epoch_20-button-press-0-1.mcap"
    checked: set[str] = set()
    for p in (path, replay):
        with open(p, "rb") as fh:
            for schema, _, message in make_reader(fh).iter_messages():
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
                checked.add(schema.name)
    assert {"evalharness.trial", "foxglove.FrameTransforms", "foxglove.Log"} <= checked
    assert {"evalharness.Values", "evalharness.Stages", "foxglove.CompressedImage"} <= checked
    for m in messages:
        assert isinstance(m["scene_seed"], str) and int(m["scene_seed"]) >= 0
        assert set(m) <= set(TRIAL_SCHEMA["properties"])
        assert set(TRIAL_SCHEMA["required"]) <= set(m)
        assert [s["name"] for s in m["stages"]] == ["grasped"]
        assert ("error" in m) == (m["status"] != "ok")


def test_a_damaged_step_chunk_of_a_replay_file_loses_no_trial(tmp_path, cli):
    replay = ROOT / "reports" / "replay-early-fusion" / "epoch_20-button-press-0-1.mcap"
    with open(replay, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        step_channels = {i for i, c in summary.channels.items() if c.topic.startswith("/replay/")}
        index = next(
            c for c in summary.chunk_indexes if set(c.message_index_offsets) <= step_channels
        )
    bad = damage(replay, index.chunk_start_offset + index.chunk_length - 10, tmp_path / "r.mcap")
    run = read_run(bad)
    assert run.damaged == 0 and len(run.trials) == 1 and not run.complete
    assert "unreadable" in (run.problem or "")
    checked = cli("inspect", "--check", "--json", str(bad))  # --check holds in every mode
    assert checked.returncode == 2 and '"damaged": 0' in checked.stdout
    shown = cli("inspect", str(bad))
    assert "every trial recoverable" in shown.stdout
    copy = tmp_path / "copy.mcap"
    repaired = cli("inspect", str(bad), "--repair", str(copy))
    assert repaired.returncode == 0 and "kept 1 trials" in repaired.stdout
    assert "not its per-step channels" in repaired.stdout  # said, not silently dropped
    assert read_run(copy).complete


def test_unclosed_file_with_a_damaged_length_field_resyncs_to_the_next_chunk(tmp_path):
    good = twenty(tmp_path / "good.mcap", close=False)
    offset, _ = chunk_offsets(twenty(tmp_path / "indexed.mcap"))[5]
    data = bytearray(good.read_bytes())
    data[offset + 8] ^= 0x40  # the high byte of the chunk's length: it now runs past the end
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    run = read_run(bad)
    assert len(run.trials) == 19 and run.damaged == 1
    assert "twenty/reach-v3/1/1" not in set(run.trials["key"])


def test_compressed_chunks_read_the_same(tmp_path):
    """A run file recompressed by another tool (zstd chunks, e.g. `mcap compress`) reads the
    same trials."""
    from mcap.writer import CompressionType, Writer

    good = twenty(tmp_path / "good.mcap")
    out = tmp_path / "zstd.mcap"
    with open(good, "rb") as fh, open(out, "wb") as dst:
        reader = make_reader(fh)
        writer = Writer(dst, compression=CompressionType.ZSTD, chunk_size=4096)
        header = reader.get_header()
        writer.start(profile=header.profile, library="test recompress")
        for meta in reader.iter_metadata():
            writer.add_metadata(meta.name, meta.metadata)
        for att in reader.iter_attachments():
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in ids:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, sid
                )
            writer.add_message(
                ids[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        writer.finish()
    run = read_run(out)
    assert run.complete and run.damaged == 0
    pd.testing.assert_frame_equal(run.trials, read_run(good).trials)


def test_fast_table_path_agrees_on_every_committed_run_file():
    """The columnar path (keys joined from the table's codes) and message decoding give the same
    frame on every committed run file: repeats (variance), stages, metrics, five suites."""
    import subprocess

    files = subprocess.run(
        ["git", "ls-files", "-z", "*.mcap"], cwd=ROOT, capture_output=True, check=True
    ).stdout.decode()
    paths = [ROOT / p for p in files.split("\0") if p]
    assert len(paths) >= 28
    repeats = 0
    for path in paths:
        fast = read_run(path, records=False)  # (version 1 files: decoded either way)
        pd.testing.assert_frame_equal(fast.trials, read_run(path).trials)
        repeats += int(fast.trials["key"].str.contains("#").sum())
    assert repeats > 0


def test_resume_on_a_repaired_copy_runs_the_lost_trial_again(tmp_path, cli):
    """A real run with one damaged chunk: `--repair` keeps the intact trials, and `run --resume`
    on the copy (the command `inspect` prints) records the lost one again, with the outcome of
    the undamaged file."""
    scenario = tmp_path / "eight.toml"
    scenario.write_text(TWENTY.replace("episodes = 5", "episodes = 2"))
    good = tmp_path / "good.mcap"
    args = ["run", "--policy", "plugin:oracle", "--policy-arg", "noise_std=0.5"]
    args += ["--suite", str(scenario), "--quiet", "--workers", "1"]
    assert cli(*args, "-o", str(good)).returncode == 0
    offset, length = chunk_offsets(good)[3]
    bad = damage(good, offset + length - 20, tmp_path / "bad.mcap")
    copy = tmp_path / "fixed" / "copy.mcap"
    repaired = cli("inspect", str(bad), "--repair", str(copy))
    assert repaired.returncode == 0 and "kept 7 trials, lost 1 (unreadable)" in repaired.stdout
    assert "--resume" in repaired.stdout
    resumed = cli(*args, "-o", str(copy), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    fixed, original = read_run(copy), read_run(good)
    assert fixed.complete and fixed.missing == 0
    columns = ["key", "status", "success", "steps", "scene_seed", "noise_seed"]
    pd.testing.assert_frame_equal(fixed.trials[columns], original.trials[columns])
