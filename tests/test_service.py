"""The policy service: one model for every worker, batched, in-process or over the network.
Real servers on 127.0.0.1, real websocket frames, real simulations and run files."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from service_peers import TOKEN, InProcessServer, Serve, authenticated, free_port, hello_frame, raw
from websockets.exceptions import ConnectionClosed

from evalharness.policies import ActRequest
from evalharness.policies.loader import build_policy
from evalharness.record.reader import read_run
from evalharness.scenarios import load_scenario, parse_scenario
from evalharness.seeding import generator
from evalharness.service import protocol as wire
from evalharness.service.client import RemotePolicy

HERE = Path(__file__).parent
ROOT = HERE.parent
FAULTS = str(HERE / "fault_policies.py")

REACH = """
name = "reach-short"
adapter = "metaworld"
seed = 11
episodes = 2
trials = 2
horizon = 60
[[tasks]]
name = "reach-v3"
"""


def outcomes(path):
    frame = read_run(path).trials
    cols = ["key", "status", "success", "steps"]
    cols += sorted(c for c in frame.columns if c.startswith(("stage.", "metric.")))
    return frame[cols].to_dict("records")


def test_a_counting_plugin_is_built_once(tmp_path, cli):
    count = tmp_path / "count"
    env = {"EVALHARNESS_TEST_COUNT": str(count)}
    args = ["run", "--policy", f"{FAULTS}:Counting", "--suite", "smoke", "--quiet"]
    inproc = cli(*args, "--workers", "2", "-o", str(tmp_path / "a.mcap"), env=env)
    assert inproc.returncode == 0, inproc.stderr
    assert len(count.read_text().split()) == 3  # the parent's check + one per worker
    count.unlink()
    served = cli(
        *args, "--workers", "2", "--policy-service", "-o", str(tmp_path / "b.mcap"), env=env
    )
    assert served.returncode == 0, served.stderr
    assert len(count.read_text().split()) == 1
    count.unlink()
    with Serve("--policy", f"{FAULTS}:Counting", env=env) as server:
        remote = cli(
            "run", "--policy", server.spec, "--suite", "smoke", "--quiet", "--workers", "2",
            "-o", str(tmp_path / "c.mcap"), env={**env, "EVALHARNESS_TOKEN": TOKEN},
        )  # fmt: skip
        assert remote.returncode == 0, remote.stderr
    assert len(count.read_text().split()) == 1  # built by the server, nowhere else
    reference = outcomes(tmp_path / "a.mcap")
    assert outcomes(tmp_path / "b.mcap") == reference == outcomes(tmp_path / "c.mcap")
    info = read_run(tmp_path / "c.mcap").info
    assert info["policy"]["spec"] == f"{FAULTS}:Counting"  # what served the trials
    assert info["service"]["mode"] == "remote" and info["service"]["protocol"] == 2


def test_reference_policy_is_identical_in_process_batched_and_remote(
    tiny_checkpoints, tmp_path, cli
):
    out_dir, _ = tiny_checkpoints
    ckpt = str(out_dir / "early_fusion" / "epoch_2.pt")
    scenario = tmp_path / "reach.toml"
    scenario.write_text(REACH)
    common = ["--suite", str(scenario), "--quiet", "--policy-arg", "geom_noise=0.01"]
    local = ["run", "--policy", "plugin:early_fusion", "--checkpoint", ckpt, *common]
    assert cli(*local, "--workers", "1", "-o", str(tmp_path / "in.mcap")).returncode == 0
    batched = cli(
        *local, "--workers", "2", "--policy-service", "--max-wait-ms", "50",
        "-o", str(tmp_path / "svc.mcap"),
    )  # fmt: skip
    assert batched.returncode == 0, batched.stderr
    # a batch waits (up to 2 s, less once every open trial waits) for the other worker: on a
    # loaded machine greedy batching alone may never see both workers' requests at once, and a
    # short wait can expire while the other worker resets its env
    with Serve("--policy", "plugin:early_fusion", "--checkpoint", ckpt,
               "--policy-arg", "geom_noise=0.01", "--max-wait-ms", "2000") as server:  # fmt: skip
        remote = cli(
            "run", "--policy", server.spec, "--suite", str(scenario), "--quiet",
            "--workers", "2", "-o", str(tmp_path / "remote.mcap"),
            env={"EVALHARNESS_TOKEN": TOKEN},
        )  # fmt: skip
        assert remote.returncode == 0, remote.stderr
        stats = RemotePolicy(server.spec, TOKEN).stats()
    reference = outcomes(tmp_path / "in.mcap")
    assert any("metric.geom_rmse" in r for r in reference)
    assert outcomes(tmp_path / "svc.mcap") == reference
    assert outcomes(tmp_path / "remote.mcap") == reference
    assert stats["requests"] > 0 and stats["max_batch"] == 2  # both workers' trials batched
    svc = read_run(tmp_path / "svc.mcap").info
    assert svc["policy"] == read_run(tmp_path / "in.mcap").info["policy"]
    assert svc["service"]["mode"] == "policy-service"


def test_batched_actions_do_not_depend_on_the_batch(tiny_checkpoints):
    out_dir, _ = tiny_checkpoints
    policy = build_policy(
        "plugin:early_fusion", str(out_dir / "early_fusion" / "epoch_2.pt"), {"geom_noise": 0.02}
    )
    trials = parse_scenario(REACH.replace("episodes = 2", "episodes = 6")).trials()
    env_low, env_high = -np.ones(4), np.ones(4)
    from evalharness.policies import TrialContext

    def ctx(t):
        return TrialContext(
            "s", "metaworld", "reach-v3", t.key.episode, t.key.trial, "", t.seeds.scene,
            t.seeds.noise, generator(t.seeds.noise), env_low, env_high, 60,
        )  # fmt: skip

    rng = np.random.default_rng(0)
    obs = [rng.normal(size=39) for _ in trials]
    alone = [
        policy.act_batch([ActRequest(ctx(t), o, {})])[0] for t, o in zip(trials, obs, strict=False)
    ]
    for size in (2, 3, 8, 12):
        order = rng.permutation(len(trials))[:size]
        together = policy.act_batch([ActRequest(ctx(trials[i]), obs[i], {}) for i in order])
        for i, action in zip(order, together, strict=False):
            assert np.array_equal(action, alone[i])  # bit for bit


def test_tokens_and_binding(tmp_path, cli):
    with Serve("--policy", "plugin:oracle") as server:
        out = tmp_path / "x.mcap"
        args = ["run", "--policy", server.spec, "--suite", "smoke", "--quiet", "-o", str(out)]
        for token in ("wrong", ""):
            proc = cli(*args, env={"EVALHARNESS_TOKEN": token})
            assert proc.returncode == 2 and "Traceback" not in proc.stderr
            line = proc.stderr.strip().splitlines()
            assert len(line) == 1 and "refused us: unauthorized" in line[0]
            assert not out.exists()
        args = ["run", "--policy", server.spec, "--checkpoint", "x", "--suite", "smoke"]
        assert "are the server's" in cli(*args, env={"EVALHARNESS_TOKEN": TOKEN}).stderr
    with Serve("--policy", "plugin:oracle", token=None) as server:
        printed = server.first_lines[1].strip()
        assert printed.startswith("token: ") and len(printed) > 30
        proc = cli(
            "run", "--policy", server.spec, "--suite", "smoke", "--quiet", "--episodes", "1",
            "--trials", "1", "-o", str(tmp_path / "y.mcap"),
            env={"EVALHARNESS_TOKEN": printed.removeprefix("token: ")},
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
    refused = cli("serve", "--policy", "plugin:oracle", "--host", "0.0.0.0", "--port", "0")
    assert refused.returncode == 2 and "--allow-remote" in refused.stderr


@pytest.fixture(scope="module")
def frame_server():
    server = InProcessServer(build_policy("plugin:oracle"))
    yield server
    server.stop()


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.one_of(
        st.binary(max_size=512),
        st.binary(max_size=64).map(lambda b: msgpack.packb({"type": "hello", "token": TOKEN}) + b),
        st.builds(lambda n: msgpack.packb({"type": "hello", "token": TOKEN})[:n], st.integers(0, 30)),
        st.dictionaries(st.text(max_size=8), st.one_of(st.integers(-(2**63), 2**64 - 1), st.text(), st.binary()), max_size=4).map(msgpack.packb),
        st.just(wire.encode({"type": "act", "trial": "x", "obs": np.zeros(3)})),
        st.just(msgpack.packb({"type": "hello", "protocol": 1, "token": TOKEN})),
        st.just(msgpack.packb({"type": "hello", "protocol": 2, "proof": b"\0" * 32})),
        st.just(msgpack.packb({"o": {b"__ndarray__": True, b"data": b"12", b"dtype": "|O", b"shape": [1]}})),
    ),
    st.booleans(),
)  # fmt: skip
def test_fuzzed_frames_never_break_the_server(frame_server, frame, authenticate_first):
    ws = raw(frame_server.port)
    try:
        if authenticate_first:
            ws.send(hello_frame(ws))
            assert msgpack.unpackb(ws.recv(timeout=5))["type"] == "welcome"
        else:
            ws.recv(timeout=5)  # the challenge
        ws.send(frame)
        try:
            reply = wire.decode(ws.recv(timeout=5))
            assert reply["type"] in ("error", "welcome", "ok")
        except Exception:
            pass  # the server may close the connection instead of replying
    finally:
        ws.close()
    assert frame_server.alive_and_answering()


def test_oversized_text_and_abandoned_connections(frame_server):
    ws = authenticated(frame_server.port)
    ws.send(b"\x00" * (2 << 20))  # over the 1 MiB limit of this server
    with pytest.raises(ConnectionClosed):
        ws.recv(timeout=5)
    ws.close()
    text = raw(frame_server.port)
    text.recv(timeout=5)
    text.send("hello as text")
    assert "expected a hello frame" in wire.decode(text.recv(timeout=5))["error"]
    with pytest.raises(ConnectionClosed):
        text.recv(timeout=5)
    text.close()
    # a client that sends a request and disappears before the answer
    gone = authenticated(frame_server.port)
    trial = load_scenario("smoke").trials()[0]
    ctx = {
        "suite": "smoke", "adapter": "metaworld", "task": "reach-v3", "episode": 0, "trial": 0,
        "scene_seed": trial.seeds.scene, "noise_seed": trial.seeds.noise, "horizon": 5,
        "action_low": -np.ones(4), "action_high": np.ones(4), "options": {}, "instruction": "",
    }  # fmt: skip
    server = frame_server.server
    reset = server.stats.trials
    gone.send(wire.encode({"type": "reset", "trial": "t", "ctx": ctx}))
    gone.send(wire.encode({"type": "act", "trial": "t", "obs": np.zeros(39)}))
    gone.close()
    # until the server has taken the reset and let the vanished client's trial go (its reply,
    # or the act's, went into a closed socket): then it must still answer others
    deadline = time.monotonic() + 20
    while (server.stats.trials == reset or server._open) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.stats.trials == reset + 1 and not server._open, server.stats.to_json()
    assert frame_server.alive_and_answering()


def test_a_dropped_connection_is_made_again_between_trials(tmp_path):
    slow = ["--policy", f"{FAULTS}:Slow", "--policy-arg", "delay=0.02"]
    out = tmp_path / "again.mcap"
    server = Serve(*slow)
    run = subprocess.Popen(
        [sys.executable, "-m", "evalharness", "run", "--policy", server.spec, "--suite", "smoke",
         "--workers", "1", "--quiet", "-o", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "EVALHARNESS_TOKEN": TOKEN},
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not (out.exists() and out.stat().st_size and len(read_run(out).trials) >= 2):
        assert time.monotonic() < deadline and run.poll() is None
        time.sleep(0.05)
    server.kill()
    with Serve(*slow, port=server.port):  # the same address, back within the retries
        _, err = run.communicate(timeout=180)
    assert run.returncode == 0, err
    statuses = [r["status"] for r in read_run(out).records]  # in the order they finished
    assert len(statuses) == 8 and statuses.count("error") <= 1  # the trial cut short, if any
    after = statuses[statuses.index("error") + 1 :] if "error" in statuses else statuses[2:]
    assert after and all(s == "ok" for s in after)  # served again after the restart


def test_a_hung_server_is_bounded_by_the_trial_timeout(tmp_path, cli):
    with Serve("--policy", f"{FAULTS}:Hang") as server:
        proc = cli(
            "run", "--policy", server.spec, "--suite", "smoke", "--tasks", "reach-v3",
            "--episodes", "1", "--trials", "2", "--workers", "1", "--trial-timeout", "5",
            "--quiet", "-o", str(tmp_path / "h.mcap"), env={"EVALHARNESS_TOKEN": TOKEN},
        )  # fmt: skip
    # bounded: the hung trial is a timeout, the run ends; 1 of 2 is above --max-error-rate
    assert proc.returncode == 3 and "more than --max-error-rate 0.2" in proc.stderr, proc.stderr
    status = dict(
        zip(*[read_run(tmp_path / "h.mcap").trials[c] for c in ("key", "status")], strict=False)
    )
    assert status == {"smoke/reach-v3/0/0": "ok", "smoke/reach-v3/0/1": "timeout"}


def test_the_standalone_example_server_speaks_the_protocol(tmp_path, cli):
    text = (ROOT / "examples" / "policy_server.py").read_text()
    assert "evalharness" not in "".join(
        line for line in text.splitlines() if line.startswith(("import", "from"))
    )
    assert len(text.splitlines()) <= 90
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "policy_server.py"), str(port)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "EVALHARNESS_TOKEN": TOKEN},
    )  # fmt: skip
    try:
        assert server.stdout.readline().startswith("serving")
        remote = cli(
            "run", "--policy", f"remote:127.0.0.1:{port}", "--suite", "smoke", "--quiet",
            "--workers", "2", "-o", str(tmp_path / "r.mcap"), env={"EVALHARNESS_TOKEN": TOKEN},
        )  # fmt: skip
        assert remote.returncode == 0, remote.stderr
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=10)
    plugin = tmp_path / "uniform.py"
    plugin.write_text(
        "class P:\n"
        "    def __init__(self, checkpoint=None): pass\n"
        "    def reset(self, ctx): self.ctx = ctx\n"
        "    def act(self, obs): return self.ctx.noise.uniform(self.ctx.action_low, self.ctx.action_high)\n"
        "    def close(self): pass\n"
    )
    local = cli(
        "run",
        "--policy",
        f"{plugin}:P",
        "--suite",
        "smoke",
        "--quiet",
        "-o",
        str(tmp_path / "l.mcap"),
    )
    assert local.returncode == 0
    assert outcomes(tmp_path / "r.mcap") == outcomes(tmp_path / "l.mcap")


def test_help_imports_no_transport_library():
    code = (
        "import sys\n"
        "from evalharness.cli import run_guarded, cli\n"
        "run_guarded(cli, ['--help'], 'evalharness')\n"
        "run_guarded(cli, ['run', '--help'], 'evalharness')\n"
        "bad = [m for m in ('websockets', 'msgpack', 'zmq', 'torch', 'mujoco') if m in sys.modules]\n"
        "print('loaded:', ','.join(bad))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", "import json\n" + code], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "loaded:"


def test_wire_encoding_round_trips_and_refuses_objects():
    message = {
        "type": "act",
        "obs": {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.float64(2.5),
                "c": np.array(3, dtype=np.int64), "d": [1, "x"], "e": np.zeros((0, 4))},
    }  # fmt: skip
    back = wire.decode(wire.encode(message))
    for key in ("a", "c", "e"):
        assert np.array_equal(back["obs"][key], message["obs"][key])
        assert back["obs"][key].dtype == message["obs"][key].dtype
    assert back["obs"]["b"] == 2.5 and back["obs"]["d"] == [1, "x"]
    with pytest.raises(TypeError):
        wire.encode({"type": "act", "obs": np.array([object()])})
    with pytest.raises(wire.ProtocolError):
        wire.decode(msgpack.packb({"type": "x", "o": {b"__ndarray__": True, b"data": b"ab",
                                                       b"dtype": "<f8", b"shape": [1]}}))  # fmt: skip
    with pytest.raises(wire.ProtocolError):
        wire.decode(b"\x00" * 10, max_size=5)
    assert json.dumps(wire.decode(wire.encode({"type": "ok"}))) == '{"type": "ok"}'
