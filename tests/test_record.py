import json

import pytest
from helpers import write_run

from evalharness.errors import EvalHarnessError
from evalharness.record.reader import read_run


def outcome(trial):
    return (
        (trial.key.episode + trial.key.trial) % 2 == 0,
        "error"
        if (trial.key.task, trial.key.episode, trial.key.trial) == ("push-v3", 2, 3)
        else "ok",
    )


def test_roundtrip(tmp_path):
    path = tmp_path / "run.mcap"
    written = write_run(path, outcome)
    run = read_run(path)
    assert run.complete and run.problem is None
    assert len(run.trials) == len(written) == 24
    by_key = run.trials.set_index("key")
    for rec in written:
        row = by_key.loc[str(rec.key)]
        assert bool(row["success"]) == rec.success
        assert row["status"] == rec.status
        assert row["steps"] == rec.steps
        assert row["noise_seed"] == rec.noise_seed
        assert bool(row["stage.grasped"]) == rec.stages["grasped"]
        assert row["metric.d"] == rec.metrics["d"]
    assert by_key.loc["synthetic/push-v3/2/3", "error"] == "boom"
    assert run.manifest["suite"] == "synthetic"
    assert 'name = "synthetic"' in run.scenario_text


def test_log_times_are_the_plan_index_in_seconds(tmp_path):
    """A readable, deterministic timeline: trial i of the plan (tasks, episodes, trials in file
    order; 2 tasks x 3 episodes x 4 trials here) is logged at i seconds."""
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    write_run(path, outcome)
    with open(path, "rb") as fh:
        times = [
            (m.log_time, json.loads(m.data)["key"]) for _, _, m in make_reader(fh).iter_messages()
        ]
    tasks = ["reach-v3", "push-v3"]
    for log_time, key in times:
        index = tasks.index(key["task"]) * 12 + key["episode"] * 4 + key["trial"]
        assert log_time == index * 1_000_000_000
    assert len({t for t, _ in times}) == 24
    second = tmp_path / "again.mcap"
    write_run(second, outcome)
    with open(second, "rb") as fh:
        assert [m.log_time for _, _, m in make_reader(fh).iter_messages()] == [t for t, _ in times]


def test_unclosed_and_truncated_files_keep_finished_trials(tmp_path):
    path = tmp_path / "run.mcap"
    written = write_run(path, outcome, close=False)  # like a killed process: no footer
    run = read_run(path)
    assert not run.complete
    assert len(run.trials) == len(written)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 37])  # cut inside the last trial's chunk
    run = read_run(cut)
    assert len(run.trials) == len(written) - 1 and not run.complete
    assert "truncated" in run.problem


def test_not_mcap_and_unknown_schema(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_text("hello, not mcap")
    with pytest.raises(EvalHarnessError, match="is not an MCAP file"):
        read_run(bogus)
    future = tmp_path / "future.mcap"
    write_run(future, outcome, info_extra={"schema_version": 99})
    with pytest.raises(EvalHarnessError, match="unsupported run-file schema version 99"):
        read_run(future)
    with pytest.raises(EvalHarnessError, match="cannot open run file"):
        read_run(tmp_path / "missing.mcap")


def test_corrupted_metadata_is_refused(tmp_path):
    path = tmp_path / "run.mcap"
    write_run(path, outcome)
    data = bytearray(path.read_bytes())
    at = data.find(b'"seed": 1')
    data[at + 8] = ord("7")
    path.write_bytes(bytes(data))
    with pytest.raises(EvalHarnessError, match="metadata is corrupted"):
        read_run(path)
