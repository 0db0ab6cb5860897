"""`--policy openpi:HOST:PORT`: a real openpi-protocol server (`tests/openpi_server.py`, written
from openpi's published code, no evalharness import) on 127.0.0.1, real LIBERO and Meta-World
runs. The `libero` preset must send exactly the element openpi's LIBERO client
(examples/libero/main.py at openpi@15a9616) builds from the same raw observation: the
reference below is written here from openpi's code, not imported from the harness."""

from __future__ import annotations

import math
import shlex
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from evalharness.record.reader import read_run

HERE = Path(__file__).parent
SERVER = HERE / "openpi_server.py"
PROBE = str(HERE / "libero_probe.py")


class OpenPIServer:
    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(SERVER), *args], stdout=subprocess.PIPE, text=True
        )
        line = self.proc.stdout.readline()
        assert line.strip().isdigit(), "the test server did not start"
        self.spec = f"openpi:127.0.0.1:{line.strip()}"

    def __enter__(self) -> OpenPIServer:
        return self

    def __exit__(self, *exc) -> None:
        self.proc.kill()
        self.proc.wait(10)


# -- openpi's client-side transformations, from openpi@15a9616 ----------------------------------
# packages/openpi-client/src/openpi_client/image_tools.py and examples/libero/main.py


def ref_resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    if image.shape[-3:-1] == (height, width):
        return image
    pil = Image.fromarray(image)
    cur_width, cur_height = pil.size
    if cur_width == width and cur_height == height:
        return np.asarray(pil)
    ratio = max(cur_width / width, cur_height / height)
    resized_height = int(cur_height / ratio)
    resized_width = int(cur_width / ratio)
    resized = pil.resize((resized_width, resized_height), resample=Image.BILINEAR)
    zero = Image.new(resized.mode, (width, height), 0)
    pad_height = max(0, int((height - resized_height) / 2))
    pad_width = max(0, int((width - resized_width) / 2))
    zero.paste(resized, (pad_width, pad_height))
    return np.asarray(zero)


def ref_uint8(img: np.ndarray) -> np.ndarray:
    if np.issubdtype(img.dtype, np.floating):
        img = (255 * img).astype(np.uint8)
    return img


def ref_quat2axisangle(quat: np.ndarray) -> np.ndarray:
    quat = quat.copy()
    if quat[3] > 1.0:
        quat[3] = 1.0
    elif quat[3] < -1.0:
        quat[3] = -1.0
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def ref_element(obs) -> dict:
    img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
    wrist_img = np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])
    return {
        "observation/image": ref_uint8(ref_resize_with_pad(img, 224, 224)),
        "observation/wrist_image": ref_uint8(ref_resize_with_pad(wrist_img, 224, 224)),
        "observation/state": np.concatenate(
            (
                obs["robot0_eef_pos"],
                ref_quat2axisangle(obs["robot0_eef_quat"]),
                obs["robot0_gripper_qpos"],
            )
        ),
        "prompt": str(obs["instruction"]),
    }


def received(directory: Path) -> dict[int, list[dict]]:
    """The elements the server got, per connection, in order."""
    out: dict[int, list[dict]] = defaultdict(list)
    for path in sorted(directory.glob("*.npz")):
        conn = int(path.name.split("-")[0])
        with np.load(path) as data:
            out[conn].append({k.replace("__", "/"): data[k] for k in data.files})
    return dict(out)


def same_element(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    assert str(got["prompt"]) == want["prompt"]
    for key in want:
        if key == "prompt":
            continue
        assert got[key].dtype == want[key].dtype and got[key].shape == want[key].shape, key
        assert got[key].tobytes() == want[key].tobytes(), key


LIBERO = """
name = "openpi-libero"
adapter = "libero"
seed = 7
episodes = 2
trials = 1
horizon = 20
[options]
camera_obs = true
cameras = ["agentview", "robot0_eye_in_hand"]
[[tasks]]
name = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
"""


def test_the_libero_preset_sends_what_openpis_client_builds(tmp_path, cli):
    from evalharness.runtime import get_runtime

    runtime = get_runtime("libero")
    assert runtime.status() == "installed", "the libero runtime is part of the test setup"
    suite = tmp_path / "libero.toml"
    suite.write_text(LIBERO)
    raw = tmp_path / "raw"
    raw.mkdir()
    probe = subprocess.run(
        [str(runtime.python), "-I", PROBE, "raw-obs", str(suite), str(raw)],
        capture_output=True, text=True, timeout=600, env=runtime.environ(),
    )  # fmt: skip
    assert probe.returncode == 0, probe.stderr[-2000:]
    refs = [ref_element(np.load(raw / f"{n}.npz")) for n in range(2)]

    runs = {}
    for workers in (1, 2):
        record = tmp_path / f"received-{workers}"
        record.mkdir()
        with OpenPIServer("--record", str(record)) as server:
            common = ["run", "--policy", server.spec, "--policy-arg", "preset=libero",
                      "--suite", str(suite), "--quiet"]  # fmt: skip
            if workers == 1:  # openpi's client runs libero_object for 280 steps
                refused = cli(*common, "-o", str(tmp_path / "refused.mcap"))
                assert refused.returncode == 2
                assert "runs pick_up_the_alphabet_soup" in refused.stderr
                assert "for 280 steps" in refused.stderr and "horizon is 20" in refused.stderr
            out = tmp_path / f"w{workers}.mcap"
            proc = cli(*common, "--policy-arg", "max_steps=20", "--workers", str(workers),
                       "-o", str(out))  # fmt: skip
            assert proc.returncode == 0, proc.stderr
        runs[workers] = (read_run(out), received(record))

    for workers, (run, by_conn) in runs.items():
        assert list(run.trials["status"]) == ["ok", "ok"] and list(run.trials["steps"]) == [20, 20]
        trials = [elements for elements in by_conn.values() if elements]  # the driver's asks none
        # 5 actions per request: 4 requests per 20-step trial; a connection is one worker's,
        # which may run one trial or both (whichever worker is free takes the next)
        assert sum(len(e) for e in trials) == 8 and all(len(e) % 4 == 0 for e in trials)
        assert len(trials) <= workers
        firsts = [e[i] for e in trials for i in range(0, len(e), 4)]
        for ref in refs:  # each trial's first element is the one openpi's client builds
            matches = [f for f in firsts if str(f["prompt"]) == ref["prompt"]
                       and f["observation/state"].tobytes() == ref["observation/state"].tobytes()]  # fmt: skip
            assert len(matches) == 1
            same_element(matches[0], ref)
        info = run.info
        assert info["noise"] == "not controlled" and info["service"]["mode"] == "openpi"
        assert info["policy"]["server_metadata"]["policy"] == "test-openpi-server"
        assert "examples/libero/main.py" in info["policy"]["code"]["preset"]["reproduces"]
        # the scenario seeds LIBERO per trial, not as openpi does: recorded, with its effect
        (deviation,) = info["policy"]["deviations"]
        assert deviation.startswith("env seed:") and "env_seed = 7" in deviation
    one, two = runs[1][0].trials, runs[2][0].trials
    cols = ["key", "status", "success", "steps"]
    assert (
        one[cols].sort_values("key").values.tolist() == two[cols].sort_values("key").values.tolist()
    )

    def digests(by_conn):
        return sorted(
            hash(tuple(np.asarray(v).tobytes() for _, v in sorted(e.items())))
            for elements in by_conn.values()
            for e in elements
        )

    assert digests(runs[1][1]) == digests(runs[2][1])  # every request, whatever the workers
    # replay (LIBERO's runtime process reaches the server itself): the same requests again
    record = tmp_path / "received-replay"
    record.mkdir()
    with OpenPIServer("--record", str(record)) as server:
        again = cli("replay", str(tmp_path / "w1.mcap"), "--all", "--policy", server.spec,
                    "-o", str(tmp_path / "replay.mcap"))  # fmt: skip
        assert again.returncode == 0, again.stderr
        assert "replayed 2 trials: all reproduced" in again.stdout
    assert digests(received(record)) == digests(runs[1][1])


def test_env_seed_7_gives_openpis_scenes_in_any_order():
    """LIBERO draws its fixtures from NumPy's global generator at every reset; openpi seeds it
    once per task (env.seed(7)) and runs the episodes in order. With `env_seed = 7` the adapter
    gives each episode openpi's scene, images included, even when episode 1 runs first; with
    the default per-trial seeding the images differ (a libero_spatial task: its fixtures
    move). Slow for a reason: every LIBERO reset rebuilds the model (about 3 s)."""
    from evalharness.runtime import get_runtime

    runtime = get_runtime("libero")
    task = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
    proc = subprocess.run(
        [str(runtime.python), "-I", PROBE, "openpi-seeding", task],
        capture_output=True, text=True, timeout=900, env=runtime.environ(),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    import json

    result = json.loads(proc.stdout.strip().splitlines()[-1])
    for episode in ("0", "1"):
        assert all(result["7"][episode].values()), result
        assert not result["scene"][episode]["agentview_image"], result
        assert result["scene"][episode]["robot0_eef_pos"], result


SMOKE = ["--suite", "smoke", "--episodes", "1", "--trials", "1", "--quiet"]


def test_bad_servers_and_addresses_are_one_line_each(tmp_path, cli):
    run = ["run", "--policy-arg", "preset=raw", *SMOKE]
    unreachable = cli(*run, "--policy", "openpi:127.0.0.1:9", "-o", str(tmp_path / "a.mcap"))
    assert unreachable.returncode == 2
    assert unreachable.stderr.strip().splitlines() == [
        "error: cannot reach the openpi server at ws://127.0.0.1:9: Connection refused (is"
        " openpi's serve_policy.py running there?)"
    ]
    far = cli(*run, "--policy", "openpi:10.0.0.7:8000", "-o", str(tmp_path / "b.mcap"))
    assert far.returncode == 2 and "--allow-remote" in far.stderr
    assert len(far.stderr.strip().splitlines()) == 1
    fixed = cli("variance", "--policy", "openpi:127.0.0.1:9", "--policy-arg", "preset=raw",
                "--suite", "smoke", "--trials-per-episode", "1", "--repeats", "2", "--fixed-noise",
                "--out-dir", str(tmp_path / "var"))  # fmt: skip
    assert fixed.returncode == 2 and "noise not controlled" in fixed.stderr, fixed.stderr
    bad = cli(*run, "--policy", "openpi:nowhere", "-o", str(tmp_path / "c.mcap"))
    assert bad.returncode == 2 and "use openpi:HOST:PORT" in bad.stderr
    with OpenPIServer("--mode", "text-metadata") as server:
        proc = cli(*run, "--policy", server.spec, "-o", str(tmp_path / "d.mcap"))
        assert proc.returncode == 2 and "does not speak openpi's protocol" in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
    with OpenPIServer("--action-dim", "4") as server:
        proc = cli(*run, "--policy", server.spec, "--checkpoint", str(SERVER),
                   "-o", str(tmp_path / "e.mcap"))  # fmt: skip
        assert proc.returncode == 2 and "checkpoint is its server's" in proc.stderr
        proc = cli("run", "--policy", server.spec, *SMOKE, "-o", str(tmp_path / "f.mcap"))
        assert proc.returncode == 2 and "the libero preset is openpi's libero client" in proc.stderr
        assert not (tmp_path / "f.mcap").exists()


@pytest.mark.parametrize(
    ("mode", "args", "message"),
    [
        ("garbage", (), "openpi server sent a frame that is not msgpack"),
        ("error", (), "openpi server error: RuntimeError: the model failed on purpose"),
        ("shape", (), "policy returned actions of shape (10, 6); expected (4,) or (H, 4)"),
        ("short", ("--policy-arg", "replan_steps=5"),
         "openpi server returned a chunk of 3 actions; the raw preset executes 5 per request"),
    ],
)  # fmt: skip
def test_a_bad_answer_is_an_error_record_per_trial(mode, args, message, tmp_path, cli):
    out = tmp_path / "run.mcap"
    with OpenPIServer("--mode", mode, "--action-dim", "4") as server:
        proc = cli("run", "--policy", server.spec, "--policy-arg", "preset=raw", *args, *SMOKE,
                   "--workers", "1", "-o", str(out))  # fmt: skip
    # every trial an error: the run says there is no result (exit 3); the file holds them all
    assert proc.returncode == 3 and "there is no result" in proc.stderr, proc.stderr
    trials = read_run(out).trials
    assert len(trials) == 2 and set(trials["status"]) == {"error"}
    assert all(message in e for e in trials["error"]), list(trials["error"])


def test_compare_says_when_the_noise_was_not_controlled(tmp_path, cli):
    runs = {}
    with OpenPIServer("--action-dim", "4") as server:
        for name in ("a", "b"):
            runs[name] = tmp_path / f"openpi-{name}.mcap"
            proc = cli("run", "--policy", server.spec, "--policy-arg", "preset=raw", *SMOKE,
                       "-o", str(runs[name]))  # fmt: skip
            assert proc.returncode == 0, proc.stderr
    for name in ("c", "d"):
        runs[name] = tmp_path / f"oracle-{name}.mcap"
        proc = cli("run", "--policy", "plugin:oracle", *SMOKE, "-o", str(runs[name]))
        assert proc.returncode == 0, proc.stderr
    served = cli("compare", str(runs["a"]), str(runs["b"]))
    assert served.returncode == 0, served.stderr
    assert "NOISE: noise not controlled in openpi-a and openpi-b" in served.stdout
    assert "the paired test stays valid" in served.stdout
    gate = cli("gate", str(runs["a"]), str(runs["b"]))
    assert "noise not controlled" in gate.stdout + gate.stderr
    page = tmp_path / "page.html"
    assert cli("report", str(runs["a"]), str(runs["b"]), "-o", str(page)).returncode == 0
    assert "<b>Noise:</b> noise not controlled in openpi-a and openpi-b" in page.read_text()
    plugins = cli("compare", str(runs["c"]), str(runs["d"]))
    assert plugins.returncode == 0 and "noise" not in plugins.stdout.lower()
    assert read_run(runs["c"]).info["noise"] == "controlled"
    shown = cli("inspect", str(runs["a"]))
    assert "noise:      not controlled" in shown.stdout
    assert "noise:" not in cli("inspect", str(runs["c"])).stdout


def test_plan_without_common_noise_uses_independent_trials_given_the_scene(tmp_path, cli):
    """`plan --noise not-controlled`: a pilot's discordance is not used (the trials of a pair
    share only their scene), an explicit --discordance is refused; and --allow-remote without
    an openpi policy is refused rather than ignored."""
    import json

    from helpers import write_run

    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_run(a, lambda t: (t.key.trial < 2, "ok"))
    write_run(b, lambda t: (t.key.trial < 3, "ok"))  # discordant only where trial == 2
    common = ["plan", "--pilot", str(a), str(b), "--scenes", "6", "--trials-per-scene", "4",
              "--sims", "200", "--json"]  # fmt: skip
    seeded = json.loads(cli(*common).stdout)
    loose = cli(*common, "--noise", "not-controlled")
    assert loose.returncode == 0 and "noise not controlled" in loose.stderr
    assert seeded["effect"]["discordance"] == pytest.approx(0.25)
    assert json.loads(loose.stdout)["effect"]["discordance"] is None
    refused = cli("plan", "--rates", "0.5,0.6", "--discordance", "0.3", "--noise", "not-controlled")
    assert refused.returncode == 2 and "--discordance with --noise not-controlled" in refused.stderr
    far = cli("run", "--policy", "plugin:oracle", *SMOKE, "--allow-remote",
              "-o", str(tmp_path / "x.mcap"))  # fmt: skip
    assert far.returncode == 2 and "--allow-remote lets an openpi: policy" in far.stderr


def test_replay_of_an_openpi_run_at_its_address_or_another(tmp_path, cli):
    """`replay` rebuilds the recorded openpi client (its preset and arguments) and reaches the
    recorded address, or the one `--policy openpi:...` gives; a deterministic server's trials
    reproduce step by step. Unreachable, a plugin run, other client arguments: one line each."""
    from test_new_user import one_line_error
    from test_replay import channels

    run = tmp_path / "openpi.mcap"
    with OpenPIServer("--action-dim", "4") as first:
        proc = cli("run", "--policy", first.spec, "--policy-arg", "preset=raw", "--policy-arg",
                   "replan_steps=3", "--suite", "smoke", "--episodes", "2", "--trials", "1",
                   "--quiet", "-o", str(run))  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        here = cli("replay", str(run), "--all", "-o", str(tmp_path / "here.mcap"))
        assert here.returncode == 0, here.stderr
        assert "replayed 4 trials: all reproduced" in here.stdout
    gone = cli("replay", str(run), "--all", "-o", str(tmp_path / "gone.mcap"))
    assert "cannot reach the openpi server" in one_line_error(gone)
    assert not (tmp_path / "gone.mcap").exists()
    with OpenPIServer("--action-dim", "4") as moved:
        there = cli("replay", str(run), "--all", "--policy", moved.spec,
                    "-o", str(tmp_path / "there.mcap"))  # fmt: skip
        assert there.returncode == 0, there.stderr
        assert f"warning: replaying through {moved.spec} (recorded {first.spec})" in there.stderr
    here_actions, there_actions = (
        [(m["step"], m["values"]) for _, _, m in channels(tmp_path / f"{n}.mcap")["/replay/action"]]
        for n in ("here", "there")
    )
    assert len(here_actions) == int(read_run(run).trials["steps"].sum()) > 0
    assert here_actions == there_actions  # the same server policy, another port: every step
    oracle = tmp_path / "oracle.mcap"
    assert cli("run", "--policy", "plugin:oracle", *SMOKE, "-o", str(oracle)).returncode == 0
    wrong = cli("replay", str(oracle), "--all", "--policy", "openpi:127.0.0.1:9",
                "-o", str(tmp_path / "w.mcap"))  # fmt: skip
    assert "replays a run of an openpi policy" in one_line_error(wrong)
    far = cli("replay", str(run), "--all", "--policy", "openpi:10.0.0.7:8000",
              "-o", str(tmp_path / "far.mcap"))  # fmt: skip
    assert "--allow-remote" in one_line_error(far)


def test_a_server_that_dies_stops_the_run_and_loses_nothing(tmp_path, cli):
    """The openpi server exits in the middle of the third trial (its 12 requests each: a
    120-step smoke trial, 10 actions per chunk): the run stops with exit 3 after the breaker's
    trials, the two finished trials are recorded, none is recorded as the policy's error, and
    the printed resume command finishes the run against a server that is back."""
    out = tmp_path / "dies.mcap"
    args = ["--policy-arg", "preset=raw", "--suite", "smoke", "--episodes", "3", "--trials", "1",
            "--workers", "1", "--quiet", "-o", str(out)]  # fmt: skip
    with OpenPIServer("--action-dim", "4", "--die-after", "30") as server:
        proc = cli("run", "--policy", server.spec, *args)
    assert proc.returncode == 3, proc.stderr
    assert "the policy server is gone" in proc.stderr and "cannot reach the openpi server" in (
        proc.stderr
    )
    trials = read_run(out).trials
    assert len(trials) == 2 and set(trials["status"]) == {"ok"}
    (resume,) = [line.strip() for line in proc.stderr.splitlines() if "--resume" in line]
    port = server.spec.rsplit(":", 1)[1]
    with OpenPIServer("--action-dim", "4", "--port", port):  # the server is back
        done = cli(*shlex.split(resume)[1:])
    assert done.returncode == 0, done.stderr
    trials = read_run(out).trials
    assert len(trials) == 6 and set(trials["status"]) == {"ok"}
