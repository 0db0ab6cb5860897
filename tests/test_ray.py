"""`--executor ray` on a real 2-node Ray cluster on this machine (`ray start --head` plus a second
node with its own CPU, both on 127.0.0.1): the same outcomes as the local executor, a lost node's
trials run again elsewhere (every key once, the same outcomes, the re-runs recorded), and a trial
that crashes its worker every time is recorded as an error after a bounded number of attempts."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from conftest import run_cli
from test_service import free_port

from evalharness.record.reader import read_run

RAY = str(Path(sys.executable).parent / "ray")
FAULTS = str(Path(__file__).parent / "fault_policies.py")
# Ray's token authentication (on by default): one token for the cluster and its clients
ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_AUTH_MODE": "token",
    "RAY_AUTH_TOKEN": secrets.token_hex(32),
}
SCENARIO = """
name = "ray-mw"
adapter = "metaworld"
seed = 5
episodes = {episodes}
trials = 2
horizon = {horizon}
[[tasks]]
name = "reach-v3"
[[tasks]]
name = "button-press-topdown-v3"
"""


def _kill_tree(proc: subprocess.Popen) -> list[int]:
    """SIGKILL a process and every process it started (recursively)."""
    import psutil

    try:
        root = psutil.Process(proc.pid)
        victims = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []
    for p in victims:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    proc.wait()
    return [p.pid for p in victims]


class Cluster:
    """A head node and a second node, each a `ray start --block` process of ours (so that the
    test kills exactly what it started, never another Ray on the machine)."""

    COMMON = ("--num-cpus=1", "--object-store-memory=80000000", "--disable-usage-stats")

    def __init__(self) -> None:
        self.port, self.client_port = free_port(), free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.client_address = f"ray://127.0.0.1:{self.client_port}"  # Ray Client
        self.head = self._start(
            "--head",
            f"--port={self.port}",
            f"--ray-client-server-port={self.client_port}",
            "--include-dashboard=false",
        )
        self.wait_for_cpus(1)
        self.node: subprocess.Popen | None = None
        self.add_node()

    def _start(self, *args: str) -> subprocess.Popen:
        return subprocess.Popen(
            [RAY, "start", *args, "--node-ip-address=127.0.0.1", *self.COMMON, "--block"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            env={**os.environ, **ENV},
        )

    def add_node(self) -> None:
        self.node = self._start(f"--address={self.address}")
        self.wait_for_cpus(2)

    def cpus(self) -> float:
        code = (
            "import ray, sys\n"
            f"ray.init(address='{self.address}', logging_level='ERROR', log_to_driver=False)\n"
            "print(sum(n['Resources'].get('CPU', 0) for n in ray.nodes() if n['Alive']))\n"
        )
        out = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            timeout=120,
            env={**os.environ, **ENV},
        )
        return float(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else 0.0

    def wait_for_cpus(self, n: float) -> None:
        deadline = time.monotonic() + 120
        while self.cpus() < n:
            assert self.head.poll() is None, "ray start --head exited"
            assert time.monotonic() < deadline, "the Ray cluster did not come up"
            time.sleep(1)

    def kill_node(self) -> list[int]:
        """SIGKILL every process of the second node: `ray start --block`, its raylet and the
        worker processes the raylet started (its actors): the node is lost mid-trial."""
        assert self.node is not None
        return _kill_tree(self.node)

    def client_server_logs(self) -> str:
        """The tail of the head's Ray Client server logs (the proxy and its per-client servers),
        for an assertion message: Ray's own error names only the file."""
        import glob

        for proxy in sorted(glob.glob("/tmp/ray/session_*/logs/ray_client_server.err")):
            text = Path(proxy).read_text(errors="replace")
            if f"port={self.client_port}," not in text:
                continue
            tails = []
            for log in sorted(Path(proxy).parent.glob("ray_client_server*.err")):
                lines = log.read_text(errors="replace").splitlines()[-25:]
                tails.append(f"--- {log}\n" + "\n".join(lines))
            return "\n".join(tails)
        return "(no Ray Client server log found)"

    def stop(self) -> None:
        for proc in (self.node, self.head):
            if proc is not None and proc.poll() is None:
                _kill_tree(proc)


@pytest.fixture(scope="module")
def cluster():
    c = Cluster()
    yield c
    c.stop()


def scenario(tmp_path: Path, episodes: int = 2, horizon: int = 60) -> Path:
    path = tmp_path / f"ray-{episodes}-{horizon}.toml"
    path.write_text(SCENARIO.format(episodes=episodes, horizon=horizon))
    return path


def outcomes(path: Path) -> list[tuple]:
    frame = read_run(path).trials
    stages = sorted(c for c in frame.columns if c.startswith("stage."))
    return [
        (r["key"], bool(r["success"]), int(r["steps"]), r["status"], *(r[s] for s in stages))
        for _, r in frame.iterrows()
    ]


def run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess[str]:
    return run_cli("run", *args, "--quiet", env={**ENV, **(env or {})})


def test_without_an_address_a_local_cluster_is_started_for_the_run(tmp_path):
    """No --ray-address, no $RAY_ADDRESS, no token, and /tmp/ray naming a cluster that was
    killed (as `kill -9` or a crash leaves it): a study starts one Ray cluster of its own (Ray
    makes the token), keeps it for all its runs, runs every trial and stops it at exit. Runs
    before the module's cluster exists, so that no other Ray runs on the machine."""
    import psutil

    ray_tmp = Path(tempfile.mkdtemp(prefix="ehray", dir="/tmp"))  # short: Ray's socket paths
    (ray_tmp / "ray").mkdir()
    (ray_tmp / "ray" / "ray_current_cluster").write_text(f"127.0.0.1:{free_port()}")
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env |= {"HOME": str(home), "RAY_TMPDIR": str(ray_tmp), "RAY_USAGE_STATS_ENABLED": "0"}
    out = tmp_path / "study"
    proc = subprocess.run(
        [sys.executable, "-m", "evalharness", "variance", "--policy", "plugin:oracle",
         "--suite", str(scenario(tmp_path, episodes=1)), "--trials-per-episode", "1",
         "--repeats", "2", "--executor", "ray", "--out-dir", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    for repeat in (0, 1):
        run_file = read_run(out / f"tpe1_repeat{repeat}.mcap")
        assert run_file.complete and len(run_file.trials) == 2
        assert run_file.execution[-1]["executor"] == "ray"
    assert (home / ".ray" / "auth_token").exists()
    assert len(list((ray_tmp / "ray").glob("session_2*"))) == 1  # one cluster for both runs
    deadline = time.monotonic() + 30
    while any(
        str(ray_tmp) in " ".join(p.info["cmdline"] or []) for p in psutil.process_iter(["cmdline"])
    ):
        assert time.monotonic() < deadline, "the study's Ray cluster outlived it"
        time.sleep(0.5)
    shutil.rmtree(ray_tmp, ignore_errors=True)


def test_ray_gives_the_local_outcomes_oracle_and_learned(cluster, tmp_path, tiny_checkpoints):
    ckpts, _ = tiny_checkpoints
    sc = str(scenario(tmp_path))
    for name, policy in (
        ("oracle", ["--policy", "plugin:oracle", "--policy-arg", "noise_std=0.5"]),
        (
            "learned",
            [
                "--policy",
                "plugin:early_fusion",
                "--checkpoint",
                str(ckpts / "early_fusion" / "epoch_2.pt"),
                "--tasks",
                "reach-v3",
            ],
        ),
    ):
        local, remote = tmp_path / f"{name}-local.mcap", tmp_path / f"{name}-ray.mcap"
        proc = run(*policy, "--suite", sc, "--workers", "2", "-o", str(local))
        assert proc.returncode == 0, proc.stderr
        proc = run(
            *policy,
            "--suite",
            sc,
            "--workers",
            "2",
            "-o",
            str(remote),
            "--executor",
            "ray",
            "--ray-address",
            cluster.address,
        )
        assert proc.returncode == 0, proc.stderr
        assert outcomes(remote) == outcomes(local), name
        ray_run = read_run(remote)
        assert ray_run.complete and ray_run.execution[-1]["executor"] == "ray"
        assert ray_run.execution[-1]["reruns"] == 0


def test_sweep_and_variance_on_ray_give_the_local_run_files(cluster, tmp_path, tiny_checkpoints):
    """`sweep` and `variance` take `--executor ray` too: every run file they write (each
    checkpoint and the confirmation; each repeat of each trials-per-episode) has the outcomes
    of the same study run locally, and the study's report picks the same."""
    ckpts, _ = tiny_checkpoints
    sc = str(scenario(tmp_path, episodes=2, horizon=40))
    ray_args = ["--executor", "ray", "--ray-address", cluster.address]
    studies = {
        "sweep": [
            "--policy",
            "plugin:early_fusion",
            "--checkpoints",
            str(ckpts / "early_fusion" / "epoch_{epoch}.pt"),
            "--epochs",
            "1,2",
            "--tasks",
            "reach-v3",
            "--trials",
            "1",
        ],
        "variance": [
            "--policy",
            "plugin:oracle",
            "--policy-arg",
            "noise_std=1.0",
            "--trials-per-episode",
            "1,2",
            "--repeats",
            "2",
        ],
    }
    for study, args in studies.items():
        dirs = {}
        for where, extra in (("local", []), ("ray", ray_args)):
            dirs[where] = tmp_path / f"{study}-{where}"
            proc = run_cli(
                study,
                *args,
                "--suite",
                sc,
                "--workers",
                "2",
                "--out-dir",
                str(dirs[where]),
                "--quiet",
                *extra,
                env=ENV,
            )
            assert proc.returncode == 0, proc.stderr
        files = sorted(p.name for p in dirs["local"].glob("*.mcap"))
        assert len(files) == (3 if study == "sweep" else 4)
        assert sorted(p.name for p in dirs["ray"].glob("*.mcap")) == files
        for name in files:
            assert outcomes(dirs["ray"] / name) == outcomes(dirs["local"] / name), (study, name)
            assert read_run(dirs["ray"] / name).execution[-1]["executor"] == "ray"
        local, remote = (json.loads((dirs[w] / f"{study}.json").read_text()) for w in dirs)
        key = "best_epoch" if study == "sweep" else "rows"
        assert remote[key] == local[key]


def test_a_ray_client_address_gives_the_local_outcomes(cluster, tmp_path):
    """--ray-address ray://HOST:PORT (Ray Client, the head's client server): the same outcomes
    as the local executor (Ray Client hands back new ref objects for the same ids)."""
    sc = str(scenario(tmp_path))
    policy = ["--policy", "plugin:oracle", "--policy-arg", "noise_std=0.5"]
    local, remote = tmp_path / "local.mcap", tmp_path / "client.mcap"
    assert run(*policy, "--suite", sc, "--workers", "2", "-o", str(local)).returncode == 0
    proc = run(
        *policy, "--suite", sc, "--workers", "2", "-o", str(remote),
        "--executor", "ray", "--ray-address", cluster.client_address,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr + cluster.client_server_logs()
    assert outcomes(remote) == outcomes(local)
    assert read_run(remote).execution[-1]["executor"] == "ray"


def test_a_trial_that_kills_its_worker_is_an_error_after_bounded_attempts(cluster, tmp_path):
    out = tmp_path / "segv.mcap"
    proc = run(
        "--policy",
        f"{FAULTS}:Segfault",
        "--policy-arg",
        'task="reach-v3"',
        "--suite",
        str(scenario(tmp_path, episodes=1, horizon=30)),
        "-o",
        str(out),
        "--executor",
        "ray",
        "--ray-address",
        cluster.address,
        "--workers",
        "2",
        "--max-error-rate",
        "0.5",  # 1 of its 4 trials kills its worker: an error, on purpose
    )
    assert proc.returncode == 0, proc.stderr
    recorded = read_run(out)
    assert recorded.complete and recorded.problem is None, recorded.problem  # each key once
    frame = recorded.trials.set_index("key")
    assert len(frame) == 4
    bad = frame.loc["ray-mw/reach-v3/0/1"]
    assert bad["status"] == "error" and "3 times" in bad["error"]
    assert (frame.drop(index="ray-mw/reach-v3/0/1")["status"] == "ok").all()
    execution = read_run(out).execution[-1]
    assert execution["worker_losses"] >= 3


def _wait_for_trials(child: subprocess.Popen, out: Path, n: int) -> None:
    deadline = time.monotonic() + 300
    while True:
        assert child.poll() is None, child.communicate()
        assert time.monotonic() < deadline
        if out.exists():
            try:
                if len(read_run(out).trials) >= n:
                    return
            except Exception:
                pass
        time.sleep(0.5)


def test_a_worker_that_cannot_build_is_one_clear_error(cluster, tmp_path):
    """A policy that builds on the driver but not on the workers (e.g. a node without the
    checkpoint): exit 2 with the worker's reason, not a hang or an internal error."""
    plugin = tmp_path / "nodeonly.py"
    plugin.write_text(
        "import sys\n"
        "from evalharness.policies.oracle import OraclePolicy\n"
        "class P(OraclePolicy):\n"
        "    def __init__(self, checkpoint=None):\n"
        "        if 'default_worker' in ' '.join(sys.argv):  # a Ray worker process\n"
        "            raise FileNotFoundError('no checkpoint on this node')\n"
        "        super().__init__(checkpoint)\n"
    )
    proc = run(
        "--policy",
        f"{plugin}:P",
        "--suite",
        str(scenario(tmp_path, episodes=1, horizon=20)),
        "-o",
        str(tmp_path / "n.mcap"),
        "--executor",
        "ray",
        "--ray-address",
        cluster.address,
    )
    assert proc.returncode == 2, proc.stderr
    assert "a Ray worker could not start" in proc.stderr
    assert "no checkpoint on this node" in proc.stderr and "Traceback" not in proc.stderr


def test_the_policy_service_as_a_ray_actor(cluster, tmp_path, tiny_checkpoints):
    """--policy-service with --executor ray: the policy is built once, in a Ray actor (with
    --policy-gpus GPUs; 0 here), served over the same protocol with a fresh token; the outcomes
    are the local in-process ones."""
    ckpts, _ = tiny_checkpoints
    policy = [
        "--policy",
        "plugin:early_fusion",
        "--checkpoint",
        str(ckpts / "early_fusion" / "epoch_2.pt"),
        "--tasks",
        "reach-v3",
    ]
    sc = str(scenario(tmp_path))
    local, served = tmp_path / "local.mcap", tmp_path / "served.mcap"
    assert run(*policy, "--suite", sc, "-o", str(local)).returncode == 0
    proc = run(
        *policy,
        "--suite",
        sc,
        "-o",
        str(served),
        "--executor",
        "ray",
        "--ray-address",
        cluster.address,
        "--policy-service",
        "--policy-gpus",
        "0",
    )
    assert proc.returncode == 0, proc.stderr
    assert outcomes(served) == outcomes(local)
    info = read_run(served).info
    assert info["service"]["mode"] == "policy-service"
    # the service holds one of the cluster's 2 CPUs: one simulator worker, not a pending second
    assert read_run(served).execution[-1]["workers"] == 1
    assert (
        info["policy"]["checkpoint_digest"] == read_run(local).info["policy"]["checkpoint_digest"]
    )


LIBERO_SCENARIO = """
name = "libero-ray"
adapter = "libero"
seed = 7
episodes = 2
trials = 1
horizon = 30
[options]
camera_obs = false
[[tasks]]
name = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
[[tasks]]
name = "put_the_bowl_on_the_stove"
"""


def runtime_processes(since: float) -> list[int]:
    """Live processes of the libero runtime's interpreter (LIBERO's simulator workers) started
    after `since` (a time.time())."""
    import psutil

    from evalharness.runtime import get_runtime

    python = str(get_runtime("libero").python)
    found = []
    for p in psutil.process_iter(["cmdline", "status", "create_time"]):
        cmd = p.info["cmdline"] or []
        alive = p.info["status"] != psutil.STATUS_ZOMBIE
        if cmd and cmd[0] == python and alive and p.info["create_time"] >= since:
            found.append(p.pid)
    return found


def test_libero_on_ray_gives_the_local_outcomes(cluster, tmp_path):
    """A LIBERO suite with --executor ray: each simulator actor runs its trials in a child of
    the libero runtime's interpreter on its node, the policy served by a Ray actor (implied, as
    locally); the outcomes are the local executor's and no runtime process outlives the run."""
    sc = tmp_path / "libero-ray.toml"
    sc.write_text(LIBERO_SCENARIO)
    policy = ["--policy", "plugin:oracle", "--policy-arg", "noise_std=0.3", "--suite", str(sc)]
    local, remote = tmp_path / "local.mcap", tmp_path / "ray.mcap"
    assert run(*policy, "--workers", "2", "-o", str(local)).returncode == 0
    started = time.time()
    proc = run(*policy, "-o", str(remote), "--executor", "ray", "--ray-address", cluster.address)
    assert proc.returncode == 0, proc.stderr
    assert outcomes(remote) == outcomes(local) and len(outcomes(local)) == 4
    done = read_run(remote)
    assert done.execution[-1]["executor"] == "ray" and done.info["service"]["mode"] == (
        "policy-service"
    )
    deadline = time.monotonic() + 15
    while runtime_processes(started) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert runtime_processes(started) == []


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "ctrl-c"])
def test_sigterm_and_resume_on_ray_as_locally(cluster, tmp_path, sig):
    """SIGTERM (what a scheduler sends; Ray must not take it over) or Ctrl-C's SIGINT: exit
    130, a valid file and the resume command, which completes the run on the cluster."""
    sc = str(scenario(tmp_path, episodes=2, horizon=100))
    out = tmp_path / "interrupted.mcap"
    args = [
        "--policy",
        f"{FAULTS}:Slow",
        "--policy-arg",
        "delay=0.02",
        "--suite",
        sc,
        "-o",
        str(out),
        "--executor",
        "ray",
        "--ray-address",
        cluster.address,
    ]
    child = subprocess.Popen(
        [sys.executable, "-m", "evalharness", "run", *args, "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **ENV},
    )
    _wait_for_trials(child, out, 2)
    child.send_signal(sig)
    _, stderr = child.communicate(timeout=120)
    assert child.returncode == 130, stderr
    assert "--resume" in stderr and "Traceback" not in stderr
    kept = len(read_run(out).trials)
    assert 2 <= kept < 8
    proc = run(*args, "--resume")
    assert proc.returncode == 0, proc.stderr
    keys = list(read_run(out).trials["key"])
    assert len(keys) == len(set(keys)) == 8


def test_a_lost_node_reruns_its_trials_elsewhere(cluster, tmp_path):
    """Kill the second node's processes mid-run: the run completes with every planned key
    exactly once, the outcomes of a local run, and the re-runs in the run file."""
    sc = str(scenario(tmp_path, episodes=4, horizon=100))
    local = tmp_path / "local.mcap"
    policy = ["--policy", f"{FAULTS}:Slow", "--policy-arg", "delay=0.02"]  # ~1 s per trial
    proc = run(*policy, "--suite", sc, "--workers", "2", "-o", str(local))
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "lost.mcap"
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "evalharness",
            "run",
            *policy,
            "--suite",
            sc,
            "-o",
            str(out),
            "--quiet",
            "--executor",
            "ray",
            "--ray-address",
            cluster.address,
            "--workers",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **ENV},
    )
    _wait_for_trials(child, out, 3)  # a few trials first, so that the node dies mid-run
    killed = cluster.kill_node()
    assert len(killed) > 2  # the node's raylet and its worker processes, not just `ray start`
    _, stderr = child.communicate(timeout=600)
    assert child.returncode == 0, stderr
    run_file = read_run(out)
    keys = list(run_file.trials["key"])
    assert len(keys) == len(set(keys)) == run_file.planned == 16
    assert outcomes(out) == outcomes(local)
    execution = run_file.execution[-1]
    print("execution:", execution)  # shown with -rP: the losses and re-runs of this run
    assert execution["worker_losses"] >= 1 and execution["reruns"] >= 1
    # (the last test of the module: the cluster keeps one node until the fixture stops it)


def test_ray_is_never_imported_by_help_or_a_local_run(tmp_path):
    """`ray` is an optional extra: `--help` and a local run never import it (no cluster here)."""
    probe = (
        "import atexit, sys\n"
        "atexit.register(lambda: print('RAY-LOADED' if 'ray' in sys.modules else 'NO-RAY'))\n"
        "from evalharness.cli import main\n"
        "sys.argv = ['evalharness', *sys.argv[1:]]\n"
        "main()\n"
    )
    out = tmp_path / "local.mcap"
    for args in (
        ["--help"],
        ["run", "--help"],
        [
            "run",
            "--policy",
            "plugin:oracle",
            "--suite",
            "metaworld-mt10",
            "--tasks",
            "reach-v3",
            "--episodes",
            "1",
            "--trials",
            "2",
            "--out",
            str(out),
            "--quiet",
        ],
    ):
        proc = subprocess.run(
            [sys.executable, "-c", probe, *args], capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.rstrip().endswith("NO-RAY"), (args, proc.stdout[-200:])
    assert read_run(out).complete


def test_a_ray_client_init_the_server_could_not_complete_is_tried_again(monkeypatch):
    """Ray Client's "Initialization failure from server" (the head's per-client server did not
    come up in time) is tried again, up to three attempts, with the server's last traceback line
    in the error; a HOST:PORT address is not retried (Ray retries those itself)."""
    from evalharness.executors import ray as executor
    from evalharness.executors.ray import _init_at, _one_line

    monkeypatch.setattr(executor, "CLIENT_INIT_PAUSE", 0.01)  # not the 2 s and 4 s pauses

    server_said = (
        "Initialization failure from server:\nTraceback (most recent call last):\n"
        '  File "proxier.py", line 763, in Datapath\n'
        "RuntimeError: Proxy failed to Connect to backend! Check `ray_client_server.err`\n"
    )

    class Ray:
        def __init__(self, failures: int) -> None:
            self.failures, self.calls = failures, 0

        def init(self, address: str, **kwargs: object) -> None:
            self.calls += 1
            if self.calls <= self.failures:
                raise ConnectionAbortedError(server_said)

    once = Ray(failures=1)
    _init_at(once, "ray://127.0.0.1:10001", {})
    assert once.calls == 2
    always = Ray(failures=10)
    with pytest.raises(ConnectionAbortedError) as info:
        _init_at(always, "ray://127.0.0.1:10001", {})
    assert always.calls == 3
    assert _one_line(info.value) == (
        "Initialization failure from server: RuntimeError: Proxy failed to Connect to backend!"
        " Check `ray_client_server.err`"
    )
    direct = Ray(failures=1)
    with pytest.raises(ConnectionAbortedError):
        _init_at(direct, "127.0.0.1:6379", {})
    assert direct.calls == 1
