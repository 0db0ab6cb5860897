"""Property-based: real run files cut at random offsets or with random bytes flipped. The
reader never returns a wrong trial: only the trials it returns, each exactly as written, or a
clear EvalHarnessError."""

import json
import os

import pytest
from helpers import write_run
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evalharness.errors import EvalHarnessError
from evalharness.record.reader import read_run, trial_key_string


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    path = tmp_path_factory.mktemp("orig") / "run.mcap"
    write_run(
        path,
        lambda t: ((t.key.episode + t.key.trial) % 3 != 0, "timeout" if t.key.trial == 3 else "ok"),
    )
    run = read_run(path)
    truth = {trial_key_string(r): r for r in run.records}
    return path.read_bytes(), truth


def check(data, truth, tmp_path):
    path = tmp_path / "damaged.mcap"
    path.write_bytes(data)
    try:
        run = read_run(path)
    except EvalHarnessError:
        return None
    for record in run.records:
        key = trial_key_string(record)
        assert json.dumps(record, sort_keys=True) == json.dumps(truth[key], sort_keys=True)
    assert len(run.trials) == len(run.records) <= len(truth)
    return run


# CI runs a fixed (derandomized) set of examples; EVALHARNESS_FUZZ_RANDOM=1 and a larger
# EVALHARNESS_FUZZ_EXAMPLES explore further.
SETTINGS = settings(
    max_examples=int(os.environ.get("EVALHARNESS_FUZZ_EXAMPLES", "300")),
    derandomize=os.environ.get("EVALHARNESS_FUZZ_RANDOM") is None,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@SETTINGS
@given(cut=st.floats(0, 1))
def test_truncation_keeps_a_prefix(original, tmp_path, cut):
    data, truth = original
    run = check(data[: int(cut * len(data))], truth, tmp_path)
    if run is not None and cut < 0.999:
        assert not run.complete


@SETTINGS
@given(flips=st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), min_size=1, max_size=4))
def test_flipped_bytes_never_yield_a_wrong_trial(original, tmp_path, flips):
    data, truth = original
    damaged = bytearray(data)
    for where, xor in flips:
        index = min(int(where * len(damaged)), len(damaged) - 1)
        damaged[index] ^= xor
    check(bytes(damaged), truth, tmp_path)


def test_the_undamaged_file_is_read_completely(original, tmp_path):
    data, truth = original
    run = check(data, truth, tmp_path)
    assert run.complete and len(run.records) == len(truth)
