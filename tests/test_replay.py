"""`evalharness replay`: recorded trials re-executed from the run file alone reproduce their
outcomes (a real Meta-World / robosuite rollout, a real learned policy and checkpoint); a
changed checkpoint is refused; a file whose record was altered is caught (exit 4); the replay
file has per-step channels in Foxglove's schemas on simulation time."""

from __future__ import annotations

import base64
import io
import json
import shutil
from pathlib import Path

import pytest
from mcap.reader import make_reader

from evalharness.record.reader import read_run
from evalharness.record.writer import RunWriter

SCENARIO = """
name = "replay-mw"
adapter = "metaworld"
seed = 11
episodes = 3
trials = 1
horizon = 40
[[tasks]]
name = "reach-v3"
"""


def channels(path: Path) -> dict[str, list]:
    """Messages by topic (decoded JSON, with log time), and the schema name of each topic."""
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            out.setdefault(channel.topic, []).append(
                (message.log_time, schema.name, json.loads(message.data))
            )
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, tiny_checkpoints):
    from conftest import run_cli

    ckpts, _ = tiny_checkpoints
    tmp = tmp_path_factory.mktemp("replay")
    ckpt = tmp / "policy.pt"
    shutil.copy(ckpts / "early_fusion" / "epoch_2.pt", ckpt)
    scenario = tmp / "mw.toml"
    scenario.write_text(SCENARIO)
    out = tmp / "run.mcap"
    proc = run_cli(
        "run",
        "--policy",
        "plugin:early_fusion",
        "--checkpoint",
        str(ckpt),
        "--suite",
        str(scenario),
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    return tmp, out, ckpt


def test_replay_failures_reproduces_and_records_every_step(recorded, cli):
    tmp, run_file, _ = recorded
    run = read_run(run_file)
    failed = run.trials[~run.trials["success"]]
    assert len(failed), "the tiny policy should fail some 40-step trials"
    out = tmp / "views" / "failures.mcap"
    proc = cli("replay", str(run_file), "--failures", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert f"replayed {len(failed)} trials: all reproduced" in proc.stdout
    replay = read_run(out)
    assert replay.complete and sorted(replay.trials["key"]) == sorted(failed["key"])
    for name in ("status", "success", "steps"):
        assert list(replay.trials[name]) == list(failed.sort_values("key")[name])
    assert replay.info["replay"]["of"] == str(run_file)

    topics = channels(out)
    assert {"/replay/action", "/replay/obs/state", "/replay/tf", "/replay/stages"} <= set(topics)
    assert {"/replay/log", "/evalharness/trial"} <= set(topics)
    assert {s for _, s, _ in topics["/replay/tf"]} == {"foxglove.FrameTransforms"}
    frames = topics["/replay/tf"][0][2]["transforms"]
    assert {f["child_frame_id"] for f in frames} >= {"hand", "object"}
    assert all(
        f["parent_frame_id"] == "world" and set(f["rotation"]) == set("xyzw") for f in frames
    )
    # one action per env step of every replayed trial, 4-d for Meta-World
    actions = topics["/replay/action"]
    assert len(actions) == int(failed["steps"].sum())
    assert all(len(m["values"]) == 4 for _, _, m in actions)
    # simulation time: Meta-World steps are 5 x 2.5 ms; the timestamp field matches log_time
    first = [t for t, _, m in actions if m["step"] in (1, 2)][:2]
    assert first[1] - first[0] == 12_500_000
    for t, _, m in actions:
        assert m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"] == t
    assert [t for t, _, _ in actions] == sorted(t for t, _, _ in actions)
    logs = [m["message"] for _, _, m in topics["/replay/log"]]
    assert any("Reach" in text or "reach" in text for text in logs)
    assert any("reproduced" in text for text in logs)


VARIED = """
name = "replay-varied"
adapter = "metaworld"
seed = 5
episodes = 3
trials = 2
horizon = 120
[[tasks]]
name = "pick-place-v3"
[[tasks]]
name = "drawer-close-v3"
"""
DIGEST = f"{Path(__file__).with_name('probe_policies.py')}:DigestOracle"


def test_replay_reproduces_trials_that_end_differently_step_by_step(tmp_path, cli):
    """Trials that succeed after different step counts, fail, or reach a stage in some trials
    only: `replay --all` reproduces each, and the per-trial digest of every observation and
    action (`probe_policies.DigestOracle`) is the recorded one. A wrong noise or scene seed
    changes the trajectory and the outcome check sees it (negative control, in-process)."""
    import dataclasses

    from probe_policies import DigestOracle

    from evalharness.record.reader import trial_key_string
    from evalharness.replay import compare_outcome, planned_trials
    from evalharness.rollout import run_trial
    from evalharness.suites import load_adapter

    suite = tmp_path / "varied.toml"
    suite.write_text(VARIED)
    run_file = tmp_path / "run.mcap"
    proc = cli("run", "--policy", DIGEST, "--policy-arg", "noise_std=0.6", "--suite", str(suite),
               "-o", str(run_file), "--quiet", "--workers", "2")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    run = read_run(run_file)
    outcomes = {(r["success"], r["steps"], json.dumps(r["stages"])) for r in run.records}
    assert len(outcomes) >= 4 and {s for s, *_ in outcomes} == {True, False}, outcomes
    out = tmp_path / "all.mcap"
    proc = cli("replay", str(run_file), "--all", "-o", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"replayed {len(run.records)} trials: all reproduced" in proc.stdout
    recorded = {trial_key_string(r): r["metrics"]["trajectory"] for r in run.records}
    replayed = {trial_key_string(r): r["metrics"]["trajectory"] for r in read_run(out).records}
    assert replayed == recorded and len(set(recorded.values())) == len(recorded)

    plan = planned_trials(run)
    adapter = load_adapter("metaworld")
    envs = {}
    caught = 0
    for record in run.records:
        trial = plan[trial_key_string(record)]
        env = envs.setdefault(trial.key.task, adapter.make_env(trial.key.task, {}))
        for field in ("noise", "scene"):
            seeds = dataclasses.replace(trial.seeds, **{field: getattr(trial.seeds, field) + 1})
            wrong = dataclasses.replace(trial, seeds=seeds)
            r = run_trial(wrong, env, DigestOracle(noise_std=0.6), "metaworld")
            assert r.metrics["trajectory"] != record["metrics"]["trajectory"]
            caught += bool(compare_outcome(record, r))
    assert caught >= len(run.records)  # most wrong seeds change the outcome itself


COMMITTED = Path(__file__).parent / "fixtures" / "oracle-noisy-mt10.mcap"


def test_replay_failures_of_a_committed_run_file(tmp_path, cli):
    """A run file recorded on another machine and committed (the Meta-World oracle with action
    noise 1.5, 12 trials, seed 42) replays from the file alone: every failed trial reproduces."""
    run = read_run(COMMITTED)
    failed = run.trials[~run.trials["success"]].sort_values("key")
    assert run.complete and len(failed) == 5
    out = tmp_path / "failures.mcap"
    proc = cli("replay", str(COMMITTED), "--failures", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "replayed 5 trials: all reproduced" in proc.stdout
    replay = read_run(out).trials.sort_values("key")
    for name in ("key", "status", "success", "steps", "stage.near_object", "stage.grasped"):
        assert list(replay[name]) == list(failed[name]), name
    topics = channels(out)
    assert len(topics["/replay/action"]) == int(failed["steps"].sum())
    assert {s for _, s, _ in topics["/replay/tf"]} == {"foxglove.FrameTransforms"}


def test_replay_with_cameras_writes_jpeg_frames(recorded, cli):
    from PIL import Image

    tmp, run_file, _ = recorded
    key = read_run(run_file).trials["key"].iloc[0]
    out = tmp / "camera.mcap"
    proc = cli(
        "replay",
        str(run_file),
        "--trial",
        key,
        "-o",
        str(out),
        "--cameras",
        "corner",
        "--camera-size",
        "32",
    )
    assert proc.returncode == 0, proc.stderr
    frames = channels(out)["/replay/camera/corner"]
    steps = int(read_run(run_file).trials.set_index("key").loc[key, "steps"])
    assert len(frames) == steps + 1  # the reset frame, then one per step
    _, schema, first = frames[0]
    assert schema == "foxglove.CompressedImage" and first["format"] == "jpeg"
    image = Image.open(io.BytesIO(base64.b64decode(first["data"])))
    assert image.format == "JPEG" and image.size == (32, 32)
    shown = cli("inspect", str(out))  # what the file is: a replay, of which run, its channels
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.startswith(f"replay file: {out}")
    assert f"replay of:  {run_file} (1 trials chosen; cameras corner)" in shown.stdout
    assert "evalharness replay" in shown.stdout and "(the original run's)" in shown.stdout
    assert (
        f"/replay/camera/corner  (foxglove.CompressedImage, {steps + 1} messages)" in shown.stdout
    )
    assert "/replay/action  (evalharness.Values" in shown.stdout and "--resume" not in shown.stdout
    bad = cli(
        "replay", str(run_file), "--trial", key, "-o", str(tmp / "x.mcap"), "--cameras", "nope"
    )
    assert bad.returncode == 2 and "unknown camera 'nope'" in bad.stderr and "corner" in bad.stderr


def test_a_changed_checkpoint_is_refused(recorded, cli):
    tmp, run_file, ckpt = recorded
    changed = tmp / "changed.pt"
    changed.write_bytes(ckpt.read_bytes() + b"\0")
    proc = cli(
        "replay", str(run_file), "--all", "-o", str(tmp / "c.mcap"), "--checkpoint", str(changed)
    )
    assert proc.returncode == 2
    assert "checkpoint differs" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp / "c.mcap").exists()
    moved = tmp / "elsewhere" / ckpt.name  # the same file elsewhere (another machine): accepted
    moved.parent.mkdir()
    shutil.copy(ckpt, moved)
    key = read_run(run_file).trials["key"].iloc[0]
    ok = cli(
        "replay",
        str(run_file),
        "--trial",
        key,
        "-o",
        str(tmp / "m.mcap"),
        "--checkpoint",
        str(moved),
    )
    assert ok.returncode == 0, ok.stderr


def test_an_altered_record_is_a_mismatch_exit_4(recorded, cli):
    """Rewrite the run file with one trial's recorded steps changed: replay reports exactly that
    difference and exits 4 (not reproducible), the replay file still written."""
    tmp, run_file, _ = recorded
    run = read_run(run_file)
    altered = tmp / "altered.mcap"
    target = run.records[0]
    with RunWriter(altered, run.info, run.scenario_text, run.manifest) as writer:
        for data in run.records:
            writer.write_decoded({**data, "steps": data["steps"] + 1} if data is target else data)
    key = f"{target['key']['suite']}/{target['key']['task']}/{target['key']['episode']}/{target['key']['trial']}"
    proc = cli("replay", str(altered), "--all", "-o", str(tmp / "a.mcap"))
    assert proc.returncode == 4, proc.stderr
    assert "1 of 3 replayed trials did not reproduce" in proc.stderr
    assert f"{key}: steps recorded {target['steps'] + 1}, replayed {target['steps']}" in proc.stderr
    assert read_run(tmp / "a.mcap").complete


def test_robosuite_trials_replay(tmp_path, cli):
    scenario = tmp_path / "rs.toml"
    scenario.write_text(
        'name = "replay-rs"\nadapter = "robosuite"\nseed = 2\nepisodes = 1\ntrials = 1\n'
        'horizon = 30\n[[tasks]]\nname = "Lift"\n'
    )
    run_file = tmp_path / "rs.mcap"
    proc = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--suite",
        str(scenario),
        "--out",
        str(run_file),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "rs-replay.mcap"
    proc = cli(
        "replay",
        str(run_file),
        "--all",
        "-o",
        str(out),
        "--cameras",
        "agentview",
        "--camera-size",
        "32",
    )
    assert proc.returncode == 0, proc.stderr
    topics = channels(out)
    frames = topics["/replay/tf"][0][2]["transforms"]
    assert "robot0_eef" in {f["child_frame_id"] for f in frames}
    assert len(topics["/replay/camera/agentview"]) == 31
    assert len(topics["/replay/action"]) == 30


def test_replay_bad_input_is_exit_2(recorded, cli, tmp_path):
    _, run_file, _ = recorded
    out = str(tmp_path / "o.mcap")
    for args, message in (
        ((), "choose the trials"),
        (("--trial", "replay-mw/reach-v3/9/9"), "is not recorded"),
        (("--all", "--failures"), "choose the trials"),
        (("--all", "--policy", "plugin:oracle"), "--policy takes remote:HOST:PORT"),
    ):
        proc = cli("replay", str(run_file), *args, "-o", out)
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)


def test_a_served_policy_replays_through_its_server(recorded, cli):
    """`--policy remote:HOST:PORT`: the trials replay through `evalharness serve` (token
    required, loopback), and the server's policy identity is checked like a local one."""
    from test_service import TOKEN, Serve

    tmp, run_file, ckpt = recorded
    key = read_run(run_file).trials["key"].iloc[-1]
    env = {"EVALHARNESS_TOKEN": TOKEN}
    with Serve("--policy", "plugin:early_fusion", "--checkpoint", str(ckpt)) as server:
        out = tmp / "served.mcap"
        proc = cli(
            "replay",
            str(run_file),
            "--trial",
            key,
            "-o",
            str(out),
            "--policy",
            server.spec,
            env=env,
        )
        assert proc.returncode == 0, proc.stderr
        assert "all reproduced" in proc.stdout
        assert (
            read_run(out).info["replay"]["policy"]["checkpoint_digest"]
            == (read_run(run_file).info["policy"]["checkpoint_digest"])
        )
    other = tmp / "other" / ckpt.name
    other.parent.mkdir(exist_ok=True)
    other.write_bytes(ckpt.read_bytes() + b"\0")
    with Serve("--policy", "plugin:early_fusion", "--checkpoint", str(other)) as server:
        proc = cli(
            "replay",
            str(run_file),
            "--trial",
            key,
            "-o",
            str(tmp / "o.mcap"),
            "--policy",
            server.spec,
            env=env,
        )
        assert proc.returncode == 2 and "checkpoint differs" in proc.stderr


def test_changed_policy_code_is_a_warning_and_the_outcome_check_decides(tmp_path, cli):
    """A file plugin edited after the run (a comment only): replay warns that the code differs,
    then the outcomes still reproduce (exit 0); an edit that changes behaviour is exit 4."""
    plugin = tmp_path / "mypolicy.py"
    source = (
        "from evalharness.policies.oracle import OraclePolicy\n\n\n"
        "def make(checkpoint=None):\n"
        "    return OraclePolicy(checkpoint, noise_std=0.0)\n"
    )
    plugin.write_text(source)
    scenario = tmp_path / "mw.toml"
    scenario.write_text(SCENARIO.replace("horizon = 40", "horizon = 150"))
    run_file = tmp_path / "run.mcap"
    proc = cli("run", "--policy", f"{plugin}:make", "--suite", str(scenario), "-o", str(run_file))
    assert proc.returncode == 0, proc.stderr
    proc = cli("replay", str(run_file), "--all", "-o", str(tmp_path / "r0.mcap"))
    assert proc.returncode == 0 and "code differs" not in proc.stderr, proc.stderr  # unchanged
    plugin.write_text(source + "# edited after the run\n")
    proc = cli("replay", str(run_file), "--all", "-o", str(tmp_path / "r1.mcap"))
    assert proc.returncode == 0, proc.stderr
    assert "warning: the policy's code differs from the recorded one" in proc.stderr
    assert "replayed 3 trials: all reproduced" in proc.stdout
    assert read_run(run_file).trials["success"].all()
    still = (  # the edit that matters: the arm no longer moves
        "\n\nclass Still(OraclePolicy):\n"
        "    def act(self, obs):\n"
        "        return 0.0 * super().act(obs)\n\n\n"
        "def make(checkpoint=None):  # noqa: F811\n"
        "    return Still(checkpoint, noise_std=0.0)\n"
    )
    plugin.write_text(source + still)
    proc = cli("replay", str(run_file), "--all", "-o", str(tmp_path / "r2.mcap"))
    assert proc.returncode == 4 and "code differs" in proc.stderr
    assert "did not reproduce" in proc.stderr


FAULTS = str(Path(__file__).with_name("fault_policies.py"))


def test_recorded_errors_and_timeouts_are_replayed_not_counted_as_unreproducible(tmp_path, cli):
    """A trial recorded as error by a fault that has since gone (Flaky: an infrastructure
    failure) replays normally and is shown, not compared (exit 0); an error the policy raises
    on that trial every time is replayed as that error and compared (reproduced), and with
    another cause recorded (a worker that died) it is a mismatch; a trial recorded as timeout by `run
    --trial-timeout` (a slow policy) replays to its end and is shown, not compared."""
    scenario = tmp_path / "mw.toml"
    scenario.write_text(SCENARIO.replace("episodes = 3\ntrials = 1", "episodes = 1\ntrials = 2"))
    flag = tmp_path / "fault-on"
    flag.write_text("")
    key = "replay-mw/reach-v3/0/1"

    def record(name: str, env: dict | None = None) -> Path:
        out = tmp_path / f"{name}.mcap"
        proc = cli(
            "run", "--policy", f"{FAULTS}:{name}", "--suite", str(scenario), "-o", str(out),
            "--workers", "1", "--max-error-rate", "1", env=env,  # 1 of 2 trials: an error
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        trials = read_run(out).trials
        status = dict(zip(trials["key"], trials["status"], strict=True))
        assert status == {
            "replay-mw/reach-v3/0/0": "ok",
            key: "error",
        }
        return out

    flaky = record("Flaky", env={"EVALHARNESS_TEST_FAULT": str(flag)})
    flag.unlink()  # the infrastructure is fixed
    proc = cli("replay", str(flaky), "--failures", "-o", str(tmp_path / "flaky-replay.mcap"))
    assert proc.returncode == 0, proc.stderr
    assert "code differs" not in proc.stderr  # the same file plugin: no warning
    assert f"{key}: not compared, recorded error (RuntimeError: flaky infrastructure" in proc.stdout
    assert "replayed ok, success=" in proc.stdout
    assert "replayed 2 trials: 1 reproduced, 1 not compared (an error or a timeout)" in (
        proc.stdout
    )
    assert list(read_run(tmp_path / "flaky-replay.mcap").trials["status"]) == ["ok", "ok"]

    raising = record("Raise")
    proc = cli("replay", str(raising), "--trial", key, "-o", str(tmp_path / "raise-replay.mcap"))
    assert proc.returncode == 0, proc.stderr
    assert f"{key}: reproduced (error, success=False, 0 steps)" in proc.stdout
    assert "replayed 1 trials: all reproduced" in proc.stdout
    # the same error status from another cause (here the record says a worker died) is not
    # the same failure: a mismatch on the error's kind
    run = read_run(raising)
    other = tmp_path / "other-error.mcap"
    with RunWriter(other, run.info, run.scenario_text, run.manifest) as writer:
        for data in run.records:
            died = {**data, "error": "worker process died (exit code -11)"}
            writer.write_decoded(died if data["status"] == "error" else data)
    proc = cli("replay", str(other), "--trial", key, "-o", str(tmp_path / "other-replay.mcap"))
    assert proc.returncode == 4, proc.stderr
    assert (
        f"{key}: error recorded 'worker process died (exit code -11)', replayed 'RuntimeError'"
        in (proc.stderr)
    )

    slow = tmp_path / "slow.mcap"  # 40 steps of 0.1 s: every trial times out, the run exits 3
    proc = cli(
        "run", "--policy", f"{FAULTS}:Slow", "--policy-arg", "delay=0.1", "--suite", str(scenario),
        "-o", str(slow), "--workers", "1", "--trial-timeout", "1.5",
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    assert set(read_run(slow).trials["status"]) == {"timeout"}
    out = tmp_path / "slow-replay.mcap"
    proc = cli("replay", str(slow), "--trial", key, "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert f"{key}: not compared, recorded timeout (trial exceeded --trial-timeout 1.5s" in (
        proc.stdout
    )
    replayed = read_run(out).records
    assert [(r["status"], r["steps"]) for r in replayed] == [("ok", 40)]  # 4 s: over the 1.5 s


def test_a_served_policys_error_compares_as_the_type_it_carries():
    """A policy served by `serve` reports its exception as "RemoteError: <Type>: ...": a run
    with --policy-service and an in-process replay of it (or the reverse) compare by <Type>."""
    from evalharness.replay import compare_outcome
    from evalharness.rollout import TrialRecord
    from evalharness.scenarios import parse_scenario

    trial = parse_scenario(SCENARIO, "mw.toml").trials()[0]
    served = TrialRecord.failed(trial, "error", "RemoteError: ValueError: bad obs").to_json()
    here = TrialRecord.failed(trial, "error", "ValueError: bad obs (at policy.py:3)")
    assert compare_outcome(served, here) == []
    other = TrialRecord.failed(trial, "error", "KeyError: 'x' (at policy.py:5)")
    assert [(m.field, m.recorded, m.replayed) for m in compare_outcome(served, other)] == [
        ("error", "ValueError", "KeyError")
    ]
