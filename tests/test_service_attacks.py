"""The policy service under attack and under faults (issue 24), on loopback, bounded in count
and time: work before authentication, connection floods, silent and never-reading peers, dead
and stopped servers, shutdown with clients connected. Every test runs a real server (a
subprocess of `evalharness serve`, or a PolicyServer on a thread) and real sockets."""

from __future__ import annotations

import json
import os
import re
import resource
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import psutil
import pytest
from service_peers import (
    TOKEN,
    InProcessServer,
    RawSocket,
    Serve,
    authenticated,
    free_port,
    hello_frame,
    raw,
)
from websockets.exceptions import ConnectionClosed, InvalidStatus

from evalharness.policies import TrialContext
from evalharness.record.reader import read_run
from evalharness.seeding import generator
from evalharness.service import protocol as wire
from evalharness.service.client import Connection, RemoteError, RemotePolicy
from evalharness.service.local import ServiceError

HERE = Path(__file__).parent
FAULTS = str(HERE / "fault_policies.py")
ENV = {"EVALHARNESS_TOKEN": TOKEN}


def context(trial=0):
    return TrialContext(
        suite="s", adapter="metaworld", task="reach-v3", episode=0, trial=trial,
        instruction="", scene_seed=1, noise_seed=100 + trial, noise=generator(100 + trial),
        action_low=-np.ones(4), action_high=np.ones(4), horizon=10,
    )  # fmt: skip


def rss_mb(pid):
    return psutil.Process(pid).memory_info().rss / 2**20


class Actor(threading.Thread):
    """A valid client acting in a loop; records the slowest round trip."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.policy = RemotePolicy(f"remote:127.0.0.1:{port}", TOKEN)
        self.policy.reset(context())
        self.stop, self.worst, self.count, self.error = threading.Event(), 0.0, 0, None

    def run(self):
        try:
            while not self.stop.is_set():
                started = time.perf_counter()
                self.policy.act({"x": np.zeros(39)})
                self.worst = max(self.worst, time.perf_counter() - started)
                self.count += 1
                time.sleep(0.005)
        except Exception as exc:  # reported by finish()
            self.error = exc

    def finish(self):
        self.stop.set()
        self.join(10)
        self.policy.close()
        assert self.error is None, self.error
        assert self.count > 10
        return self.worst


@pytest.fixture
def server():
    with Serve("--policy", "plugin:random") as running:
        yield running


def test_an_unauthenticated_8mb_hello_costs_nothing(server):
    """1. Before the welcome a frame may hold 4 KiB: an 8 MB hello of 8M empty maps (and four
    unfinished 59 MB frames) are refused at their header, and a valid client acting meanwhile
    is not slowed."""
    pid = server.proc.pid
    baseline = rss_mb(pid)
    payload = msgpack.packb({"type": "hello", "token": "wrong", "x": [{}] * 8_000_000})
    assert len(payload) > 8_000_000  # built before the actor starts: it holds our GIL a while
    actor = Actor(server.port)
    actor.start()
    time.sleep(0.3)
    for _ in range(2):
        attacker = RawSocket(server.port)
        attacker.recv()  # the challenge
        try:  # refused at its header: closed with 1009 (too big), or reset while we still send
            attacker.send(payload)
            opcode, body = attacker.recv()
            assert opcode == 0x8 and int.from_bytes(body[:2], "big") == 1009
        except OSError:
            pass
        attacker.close()
    grown = rss_mb(pid) - baseline
    unfinished = []
    for _ in range(4):  # 16 MB of each 59 MB frame, then silence
        attacker = RawSocket(server.port)
        attacker.recv()
        attacker.sock.settimeout(5)
        try:
            attacker.sock.sendall(RawSocket.header(59 << 20) + b"\0" * (16 << 20))
        except OSError:
            pass  # closed at the header
        unfinished.append(attacker)
    time.sleep(0.5)
    held = rss_mb(pid) - baseline - grown
    worst = actor.finish()
    for attacker in unfinished:
        attacker.close()
    assert worst < 0.1, f"a valid act took {worst * 1000:.0f} ms during the attack"
    assert grown < 50, f"the 8 MB hellos grew the server by {grown:.0f} MB"
    assert held < 4, f"4 unfinished frames hold {held:.1f} MB (< 1 MB each)"


def test_after_the_welcome_every_decode_is_bounded(server):
    """1. Authenticated frames: element counts, dimensions and dtype strings are bounded."""

    def act(obs):
        return msgpack.packb({"type": "act", "trial": "t", "obs": obs})

    def array(dtype, shape):
        return {b"__ndarray__": True, b"data": b"", b"dtype": dtype, b"shape": shape}

    bombs = [
        act([0] * (wire.MAX_ELEMENTS + 1)),
        act([[0] * 1000] * 2000),
        act(array("(99999999,)f8", [0])),
        act(array("<f8", [2**62, 2**62, 0, 4])),
    ]
    for bomb in bombs:
        ws = authenticated(server.port)
        ws.send(bomb)
        reply = wire.decode(ws.recv(timeout=10))
        assert reply["type"] == "error" and "bad frame" in reply["error"], reply
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
        ws.close()
    big = authenticated(server.port)  # the configured limit applies after the welcome: 4 MB
    big.send(wire.encode({"type": "validate", "adapter": "x", "pad": np.zeros(1 << 19)}))
    assert wire.decode(big.recv(timeout=10))["type"] == "ok"
    big.close()


def test_300_unauthenticated_sockets_leave_a_valid_client_served():
    """2. With descriptors limited to 256, 300 sockets that never say hello: the oldest waiting
    ones are dropped, a valid client is served, and stderr holds one line per refusal and no
    traceback."""

    def limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, 256))

    with Serve("--policy", "plugin:random", preexec_fn=limit) as server:
        floods = []
        for _ in range(300):
            try:
                floods.append(socket.create_connection(("127.0.0.1", server.port), timeout=5))
            except OSError:
                pass
        time.sleep(0.5)
        started = time.monotonic()
        policy = RemotePolicy(server.spec, TOKEN)
        policy.reset(context())
        assert policy.act({"x": 1}).shape == (4,)
        policy.close()
        assert time.monotonic() - started < 3  # admitted at once, not after the flood times out
        for s in floods:
            s.close()
        server.proc.terminate()
        _, err = server.proc.communicate(timeout=20)
    assert "Traceback" not in err and "accept" not in err
    lines = err.strip().splitlines()
    dropped = [line for line in lines if "that sent no hello" in line]
    assert 250 <= len(dropped) <= 300 and len(lines) <= 310, lines[-5:]


class Plain:
    """A policy without act_batch (served one trial per instance)."""

    def __init__(self, checkpoint=None):
        self.ctx = None

    def reset(self, ctx):
        self.ctx = ctx

    def act(self, obs):
        return self.ctx.noise.uniform(self.ctx.action_low, self.ctx.action_high)


def test_a_silent_trial_owner_releases_a_non_batched_policy():
    """3. A client that resets a trial and goes silent loses the policy after the idle limit;
    the waiting client's reset is answered, and the silent one's next request is an error."""
    served = InProcessServer(Plain(), idle_timeout=1.0)
    try:
        silent = RemotePolicy(f"remote:127.0.0.1:{served.port}", TOKEN)
        silent.reset(context(0))
        silent.act({})
        waiting = RemotePolicy(f"remote:127.0.0.1:{served.port}", TOKEN)
        started = time.monotonic()
        reset = threading.Thread(target=waiting.reset, args=(context(1),), daemon=True)
        reset.start()  # waits for the instance, then gets it
        reset.join(6)
        assert not reset.is_alive(), "the silent owner kept the policy"
        assert 0.8 < time.monotonic() - started < 4
        assert waiting.act({}).shape == (4,)
        with pytest.raises(RemoteError, match="was released: its client sent nothing for 1 s"):
            silent.act({})
        assert served.server.stats.released == 1
        assert any("was released" in line for line in served.lines)
    finally:
        served.stop()


def test_a_queued_reset_is_kept_alive_by_wait_frames():
    """3/5. A reset queued behind a trial that takes longer than the reply timeout is not a
    timeout: the server's `wait` frames say it is alive."""
    served = InProcessServer(Plain(), idle_timeout=30.0)
    try:
        owner = RemotePolicy(f"remote:127.0.0.1:{served.port}", TOKEN)
        owner.reset(context(0))
        # one connection, one request: a timeout is not hidden by RemotePolicy's reconnection
        queued = Connection("127.0.0.1", served.port, TOKEN, retries=0, reply_timeout=3.0)
        reset = {"type": "reset", "trial": "q", "ctx": wire.encode_context(context(1))}
        outcome = []

        def ask():
            try:
                outcome.append(queued.request(reset, "ok")["type"])
            except Exception as exc:
                outcome.append(exc)

        threading.Thread(target=ask, daemon=True).start()
        for _ in range(5):  # 5 s of the owner's trial: more than the queued reply timeout
            owner.act({})
            time.sleep(1.0)
        assert outcome == []  # still queued, not timed out
        owner.trial_metrics()  # the owner's trial ends: the queued one gets the instance
        end = time.monotonic() + 5
        while not outcome and time.monotonic() < end:
            time.sleep(0.05)
        assert outcome == ["ok"]
        act = {"type": "act", "trial": "q", "obs": {}}
        assert queued.request(act, "action")["action"].shape == (4,)
        queued.close()
    finally:
        served.stop()


def test_instances_serve_several_non_batched_trials_at_once(tmp_path, cli):
    """8. `serve --instances 2`: two trials at a time, each pinned to its instance; the
    outcomes of `run --policy-service --policy-instances 2` are those of in-process."""
    count = tmp_path / "count"
    env = {"EVALHARNESS_TEST_COUNT": str(count)}
    with Serve("--policy", f"{FAULTS}:CountingPlain", "--instances", "2", env=env) as server:
        assert "2 trial(s) at a time" in server.first_lines[0]
        a, b = (RemotePolicy(server.spec, TOKEN, reply_timeout=5) for _ in range(2))
        a.reset(context(0))
        started = time.monotonic()
        b.reset(context(1))  # not queued behind a
        assert time.monotonic() - started < 1.0
        a.close(), b.close()
    assert len(count.read_text().split()) == 2  # each instance built once
    args = ["run", "--policy", f"{FAULTS}:CountingPlain", "--suite", "smoke", "--workers", "2"]
    stats = tmp_path / "stats.json"
    served = cli(
        *args, "--policy-service", "--policy-instances", "2", "-o", str(tmp_path / "s.mcap"),
        env={**env, "EVALHARNESS_SERVICE_STATS": str(stats)},
    )  # fmt: skip
    assert served.returncode == 0, served.stderr
    assert "no act_batch: it runs 2 trial(s) at a time" in served.stderr
    inproc = cli(*args, "--quiet", "-o", str(tmp_path / "i.mcap"), env=env)
    assert inproc.returncode == 0, inproc.stderr
    key = ["key", "status", "success", "steps"]
    a = read_run(tmp_path / "s.mcap").trials[key].to_dict("records")
    b = read_run(tmp_path / "i.mcap").trials[key].to_dict("records")
    assert sorted(a, key=str) == sorted(b, key=str)
    counted = json.loads(stats.read_text())
    assert counted["trials"] == 8 and counted["requests"] == sum(r["steps"] for r in a) > 0


def test_a_stopped_server_fails_a_request_within_the_reply_timeout(server, tmp_path, cli):
    """5. SIGSTOP of the server: the client's request fails after --reply-timeout, not never;
    a served run without --trial-timeout gets one and says so."""
    policy = RemotePolicy(server.spec, TOKEN, reply_timeout=1.5)
    policy.reset(context())
    os.kill(server.proc.pid, signal.SIGSTOP)
    try:
        started = time.monotonic()
        with pytest.raises(ServiceError, match=r"no reply in 1.5 s \(--reply-timeout\)"):
            policy.act({})
        assert time.monotonic() - started < 5
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)
    policy.close()
    proc = cli(
        "run", "--policy", server.spec, "--suite", "smoke", "--episodes", "1", "--trials", "1",
        "--tasks", "reach-v3", "-o", str(tmp_path / "r.mcap"), env=ENV,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "note: trial timeout: 1800 s, as for every served policy" in proc.stderr


FORTY = """
name = "forty"
adapter = "metaworld"
seed = 3
episodes = 10
trials = 4
horizon = 40
[[tasks]]
name = "reach-v3"
"""


def _wait_for_trials(out, n, run, deadline=120):
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        assert run.poll() is None, run.communicate()
        if out.exists() and out.stat().st_size:
            try:
                if len(read_run(out).trials) >= n:
                    return
            except Exception:
                pass
        time.sleep(0.05)
    raise AssertionError("the run did not progress")


def _service_pid(run_pid):
    for child in psutil.Process(run_pid).children(recursive=True):
        if "serve" in child.cmdline():
            return child.pid
    raise AssertionError("no policy service process")


@pytest.mark.parametrize("mode", ["policy-service", "remote"])
def test_a_killed_server_stops_the_run_and_the_resume_completes_it(tmp_path, cli, mode):
    """6. kill -9 of the server after a few of 40 trials: the run stops within 15 s with exit 3
    and the resume command, records no trial as failed because of it, and the resume command
    (the server back) completes it with the outcomes of an uninterrupted run."""
    scenario = tmp_path / "forty.toml"
    scenario.write_text(FORTY)
    out = tmp_path / "run.mcap"
    slow = ["--policy", f"{FAULTS}:Slow", "--policy-arg", "delay=0.005"]
    server = None
    if mode == "remote":
        server = Serve(*slow)
        policy = ["--policy", server.spec]
    else:
        policy = [*slow, "--policy-service"]
    command = [sys.executable, "-m", "evalharness", "run", *policy, "--suite", str(scenario),
               "--workers", "2", "--quiet", "-o", str(out)]  # fmt: skip
    run = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, **ENV},
    )  # fmt: skip
    _wait_for_trials(out, 4, run)
    victim = server.proc.pid if server is not None else _service_pid(run.pid)
    os.kill(victim, signal.SIGKILL)
    killed = time.monotonic()
    _, err = run.communicate(timeout=60)
    assert time.monotonic() - killed < 15, err
    assert run.returncode == 3, err
    assert "the policy server is gone" in err and "Traceback" not in err
    recorded = read_run(out).trials
    assert 4 <= len(recorded) < 40 and set(recorded["status"]) == {"ok"}
    resume = err.strip().splitlines()[-1].strip()
    assert resume.startswith("evalharness run") and resume.endswith("--resume")
    words = shlex.split(resume)[1:]
    if server is not None:
        server.proc.wait()
        server = Serve(*slow, port=server.port)  # back on its address
    try:
        again = cli(*words, env=ENV)
    finally:
        if server is not None:
            server.__exit__(None, None, None)
    assert again.returncode == 0, again.stderr
    reference = tmp_path / "reference.mcap"
    plain = cli("run", *slow, "--suite", str(scenario), "--quiet", "-o", str(reference))
    assert plain.returncode == 0, plain.stderr
    key = ["key", "status", "success", "steps"]
    assert sorted(read_run(out).trials[key].to_dict("records"), key=str) == sorted(
        read_run(reference).trials[key].to_dict("records"), key=str
    )


def test_serve_stops_on_one_sigterm_with_clients_connected():
    """7. Four connected clients (two in a trial), one SIGTERM: the server exits 130 within
    5 s, each client is told 1001 (going away), no traceback; twenty times in a row."""
    for attempt in range(20):
        server = Serve("--policy", "plugin:random")
        clients = [authenticated(server.port) for _ in range(4)]
        for ws in clients[:2]:
            ctx = {"suite": "s", "adapter": "metaworld", "task": "reach-v3", "episode": 0,
                   "trial": 0, "scene_seed": 1, "noise_seed": 2, "horizon": 5,
                   "action_low": -np.ones(4), "action_high": np.ones(4), "options": {}}  # fmt: skip
            ws.send(wire.encode({"type": "reset", "trial": "t", "ctx": ctx}))
            assert wire.decode(ws.recv(timeout=5))["type"] == "ok"
        started = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        try:
            code = server.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            server.proc.kill()
            raise AssertionError(f"attempt {attempt}: still running 5 s after SIGTERM") from None
        assert code == 130, (attempt, server.proc.stderr.read())
        assert time.monotonic() - started < 5
        for ws in clients:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
            ws.close()
        err = server.proc.stderr.read()
        assert "Traceback" not in err and err.strip() == "stopped by SIGTERM", err


def test_a_client_that_never_reads_is_aborted(server):
    """4. Pings with nothing read (before and after authentication), and pipelined requests
    never read: the server aborts the connection past its write cap, its memory stays flat, and
    a valid client acting meanwhile is not stalled."""
    pid = server.proc.pid
    baseline = rss_mb(pid)
    actor = Actor(server.port)
    actor.start()
    ping = RawSocket.header(125, opcode=0x9) + b"p" * 125
    for authenticate in (False, True):
        flood = RawSocket(server.port)
        if authenticate:
            flood.authenticate()
        flood.sock.settimeout(10)
        with pytest.raises(OSError):  # the server aborts: our writes fail
            for _ in range(600_000 // 64):  # 75 MB of pings
                flood.sock.sendall(ping * 64)
        flood.close()
    stats = RawSocket(server.port)
    stats.authenticate()
    frame = RawSocket.header(len(wire.encode({"type": "stats"}))) + wire.encode({"type": "stats"})
    stats.sock.settimeout(10)
    with pytest.raises(OSError):
        for _ in range(157_000 // 1000 * 50):
            stats.sock.sendall(frame * 1000)
    stats.close()
    worst = actor.finish()
    assert rss_mb(pid) - baseline < 50
    # parsing a flood costs the loop some time (2 cores shared with the flooder); before the
    # yield after each request, the pipelined stats alone stalled a valid client for 3.1 s
    assert worst < 0.5, f"a valid act took {worst * 1000:.0f} ms"


def test_challenge_response_origins_tokens_and_addresses(tmp_path, cli, server):
    """9-11. A captured hello is refused on another connection; failed hellos are logged
    without the token and answered later each time; browser origins are refused; a hello
    timeout says why; bad or hidden tokens and unbound hosts are refused at start."""
    first = raw(server.port)
    captured = hello_frame(first)
    first.send(captured)
    assert wire.decode(first.recv(timeout=5))["type"] == "welcome"
    first.close()
    times = []
    for _ in range(4):
        replay = raw(server.port)
        replay.recv(timeout=5)
        started = time.monotonic()
        replay.send(captured)  # proof of another nonce
        reply = wire.decode(replay.recv(timeout=10))
        times.append(time.monotonic() - started)
        assert reply["error"] == "unauthorized: bad or missing token"
        with pytest.raises(ConnectionClosed):
            replay.recv(timeout=5)
    assert times[-1] > times[0] + 0.2  # slower each time from the same address
    with pytest.raises(InvalidStatus, match="403"):
        raw(server.port, origin="http://evil.example")
    late = raw(server.port)
    late.recv(timeout=5)
    assert wire.decode(late.recv(timeout=10))["error"] == "no hello within 5 s"
    server.proc.terminate()
    _, err = server.proc.communicate(timeout=20)
    assert err.count("refused a hello from 127.0.0.1:") >= 5 and TOKEN not in err
    assert "failure 4 from this address" in err

    def serve(*args, env=None):
        return subprocess.run(
            [sys.executable, "-m", "evalharness", "serve", "--policy", "plugin:random", *args],
            capture_output=True, env=env, timeout=60,
        )  # fmt: skip

    base = {k: v for k, v in os.environ.items() if k != "EVALHARNESS_TOKEN"}
    short = serve("--port", "0", env={**base, "EVALHARNESS_TOKEN": "x"})
    assert short.returncode == 2 and b"at least 16 printable" in short.stderr
    binary = {os.fsencode(k): os.fsencode(v) for k, v in base.items()}
    binary[b"EVALHARNESS_TOKEN"] = b"\xff\xfe-not-utf8-0123456789"
    bad = serve("--port", "0", env=binary)
    assert bad.returncode == 2 and b"not valid UTF-8" in bad.stderr
    quiet = serve("--port", "0", "--quiet", env=base)
    assert quiet.returncode == 2 and b"set EVALHARNESS_TOKEN" in quiet.stderr
    assert len(quiet.stderr.decode().strip().splitlines()) == 1
    for host in ("[::1]", "::1"):
        try:
            with socket.socket(socket.AF_INET6) as probe:
                probe.bind(("::1", 0))
        except OSError:
            refused = serve("--host", host, "--port", "0", env={**base, **ENV})
            assert refused.returncode == 2 and b"cannot serve on ::1" in refused.stderr
            continue
        v6 = Serve("--policy", "plugin:random", "--host", host)
        with v6:
            assert re.match(r"serving plugin:random on ws://\[::1\]:\d+ ", v6.first_lines[0])
            conn = Connection("::1", v6.port, TOKEN)
            assert conn.welcome["type"] == "welcome"
            conn.close()


def test_the_example_server_requires_the_hello(tmp_path):
    """9. examples/policy_server.py: nothing is served before a valid hello; a bad one closes."""
    port = free_port()
    example = subprocess.Popen(
        [sys.executable, str(HERE.parent / "examples" / "policy_server.py"), str(port)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, **ENV},
    )  # fmt: skip
    try:
        assert example.stdout.readline().startswith("serving")
        early = raw(port)
        early.recv(timeout=5)
        early.send(wire.encode({"type": "reset", "trial": "t", "ctx": {"noise_seed": 1}}))
        assert wire.decode(early.recv(timeout=5))["error"] == "unauthorized"
        with pytest.raises(ConnectionClosed):
            early.recv(timeout=5)
        with pytest.raises(Exception, match="refused us: unauthorized"):
            Connection("127.0.0.1", port, "another-token-0123456789", retries=0)
        conn = Connection("127.0.0.1", port, TOKEN, retries=0)
        assert conn.welcome["type"] == "welcome"
        conn.close()
    finally:
        example.terminate()
        example.wait(timeout=10)


def test_the_run_hands_its_service_a_bound_socket(tmp_path):
    """10. `run --policy-service` binds the port itself and hands it over: while the policy
    still loads, no other process can take the port (and receive the run's token)."""
    from evalharness.service.local import start_local_service

    plugin = tmp_path / "slow_start.py"
    plugin.write_text(
        "import time\n"
        "class P:\n"
        "    def __init__(self, checkpoint=None): time.sleep(3)\n"
        "    def reset(self, ctx): self.ctx = ctx\n"
        "    def act(self, obs): return self.ctx.action_low\n"
    )
    service = start_local_service(f"{plugin}:P", None, {}, 16, 0.0)
    try:
        assert "--listen-fd" in service.process.args and "--port" not in service.process.args
        with socket.socket() as thief, pytest.raises(OSError, match="in use"):
            thief.bind(("127.0.0.1", service.port))
        assert not (service.log.parent / "ready.json").exists()  # still loading
        service.wait_ready(60)
        conn = Connection("127.0.0.1", service.port, service.token, retries=0)
        assert conn.welcome["policy"]["spec"] == f"{plugin}:P"
        conn.close()
    finally:
        service.stop()
