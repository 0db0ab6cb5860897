"""LeRobot policies (`--policy lerobot:DIR`) and LeRobot datasets (`export --lerobot`), end to
end with LeRobot's own code in the LeRobot runtime: oracle demonstrations exported with
LeRobot's dataset writer, a diffusion policy trained on them by `lerobot-train`, evaluated
through the policy service served by the runtime's interpreter."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from evalharness.record.reader import read_run
from evalharness.runtime import get_runtime

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = get_runtime("lerobot")
STEPS = 20  # lerobot-train steps: a real, saved, loadable policy (not a good one)

SCENARIO = """\
name = "lerobot-small"
adapter = "metaworld"
seed = 7
episodes = 3
trials = 2
horizon = {horizon}

[options]
camera_obs = true
cameras = ["corner2"]
camera_size = 64
image_convention = "lerobot"

[[tasks]]
name = "drawer-close-v3"
instruction = "Push and close a drawer"

[[tasks]]
name = "button-press-topdown-v3"
instruction = "Press a button from the top"
"""


def runtime_python(code: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run `code` in the LeRobot runtime's interpreter (this checkout importable)."""
    env = {**RUNTIME.environ(), "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}
    return subprocess.run(
        [str(RUNTIME.python), "-c", textwrap.dedent(code), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


@pytest.fixture(scope="module")
def lerobot(tmp_path_factory):
    """Oracle demonstrations -> `export --lerobot` -> `lerobot-train` (diffusion, CPU) ->
    two saved checkpoints (steps 10 and 20) of one training run."""
    from tests.conftest import run_cli

    assert RUNTIME.status() == "installed", "the README's test command installs it"
    work = tmp_path_factory.mktemp("lerobot")
    (work / "demo.toml").write_text(SCENARIO.format(horizon=150))
    # reach-v3: its obj_to_target is the hand's distance to the goal, moved by every action
    (work / "eval.toml").write_text(
        SCENARIO.format(horizon=24)
        .replace("episodes = 3", "episodes = 2")
        .replace('"button-press-topdown-v3"', '"reach-v3"')
        .replace("Press a button from the top", "Reach a goal position")
    )
    demos = run_cli(
        "run", "--policy", "plugin:oracle", "--suite", "demo.toml", "--episodes", "3",
        "--trials", "1", "--workers", "2", "-o", "demos.mcap", "--quiet", cwd=work,
    )  # fmt: skip
    assert demos.returncode == 0, demos.stderr
    export = run_cli(
        "export", "demos.mcap", "--lerobot", "ds", "--successes", "--camera-size", "64",
        cwd=work,
    )  # fmt: skip
    assert export.returncode == 0, export.stderr
    train = subprocess.run(
        [
            str(RUNTIME.path / "bin" / "lerobot-train"),
            "--dataset.repo_id=evalharness/ds",
            f"--dataset.root={work / 'ds'}",
            "--dataset.video_backend=pyav",
            "--policy.type=diffusion",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.down_dims=[32,64,128]",
            "--policy.num_inference_steps=8",
            "--policy.noise_scheduler_type=DDIM",
            "--policy.crop_shape=null",
            f"--output_dir={work / 'train'}",
            f"--steps={STEPS}",
            "--save_freq=10",
            "--batch_size=4",
            "--eval_freq=0",
            "--num_workers=0",
            "--wandb.enable=false",
            "--seed=3",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=RUNTIME.environ(),
    )
    assert train.returncode == 0, train.stderr[-3000:]
    checkpoints = work / "train" / "checkpoints"
    return {
        "work": work,
        "export": export,
        "dataset": work / "ds",
        "first": checkpoints / "000010" / "pretrained_model",
        "last": checkpoints / f"{STEPS:06d}" / "pretrained_model",
    }


def test_export_writes_a_lerobot_dataset_that_lerobot_loads(lerobot):
    """LeRobot's own LeRobotDataset reads the export: one episode per successful oracle
    trial, its frames the trial's steps, its task the instruction, the state and action the
    ones the simulator saw, the image LeRobot's corner2 view."""
    run = read_run(lerobot["work"] / "demos.mcap")
    ok = run.trials[run.trials["success"]].sort_values("key")
    assert len(ok) >= 4  # the oracle solves these tasks
    out = runtime_python(
        """
        import json, sys
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        ds = LeRobotDataset("evalharness/ds", root=sys.argv[1], video_backend="pyav")
        first = ds[0]
        print(json.dumps({
            "episodes": ds.num_episodes,
            "frames": ds.num_frames,
            "lengths": [int(e["length"]) for e in ds.meta.episodes],
            "tasks": sorted(ds.meta.tasks.index),
            "features": sorted(ds.features),
            "image": list(first["observation.image"].shape),
            "state0": first["observation.state"].tolist(),
            "task0": first["task"],
            "last_success": bool(ds[ds.num_frames - 1]["next.success"]),
        }))
        """,
        str(lerobot["dataset"]),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["episodes"] == len(ok)
    assert sorted(got["lengths"]) == sorted(int(s) for s in ok["steps"])
    assert got["frames"] == int(ok["steps"].sum())
    assert got["tasks"] == ["Press a button from the top", "Push and close a drawer"]
    assert {"observation.image", "observation.state", "action", "next.success"} <= set(
        got["features"]
    )
    assert got["image"] == [3, 64, 64]  # LeRobot hands images to policies channel-first
    assert got["last_success"] is True
    # the first frame's state: the hand's position and gripper opening of the first trial's scene
    from evalharness.replay import planned_trials
    from evalharness.suites.metaworld import MetaWorldTaskEnv

    plan = planned_trials(run)
    first_key = min(ok["key"], key=list(plan).index)
    trial = plan[first_key]
    env = MetaWorldTaskEnv(trial.key.task, {})
    state = env.reset(trial)
    env.close()
    assert got["task0"] == trial.instruction
    np.testing.assert_array_equal(got["state0"], state[:4].astype(np.float32))


def test_a_trained_lerobot_policy_runs_alike_in_any_worker_count_and_mode(lerobot, cli, tmp_path):
    """`run --policy lerobot:DIR` (served by the LeRobot runtime, batched) gives the same trials,
    to the final object distance, with 1 worker, with 2 workers, and through `serve
    lerobot:DIR` reached as remote:; the trials differ from one another (not a constant
    policy), and the run file records the runtime's versions."""
    policy = f"lerobot:{lerobot['last']}"
    suite = str(lerobot["work"] / "eval.toml")
    runs = {}
    for name, extra in (
        ("one", ["--workers", "1"]),
        ("two", ["--workers", "2"]),
    ):
        res = cli("run", "--policy", policy, "--suite", suite, "-o", f"{name}.mcap",
                  "--quiet", *extra, cwd=tmp_path)  # fmt: skip
        assert res.returncode == 0, res.stderr
        runs[name] = read_run(tmp_path / f"{name}.mcap")
    token = "t" * 43
    env = {**os.environ, "EVALHARNESS_TOKEN": token}
    server = subprocess.Popen(
        [sys.executable, "-m", "evalharness",
         "serve", "--policy", policy, "--port", "0", "--ready-file", str(tmp_path / "ready.json"),
         "--quiet"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 300
        while not (tmp_path / "ready.json").exists():
            assert server.poll() is None, server.stderr.read() if server.stderr else ""
            assert time.monotonic() < deadline
            time.sleep(0.2)
        port = json.loads((tmp_path / "ready.json").read_text())["port"]
        res = cli("run", "--policy", f"remote:127.0.0.1:{port}", "--suite", suite, "-o",
                  "remote.mcap", "--quiet", "--workers", "2", cwd=tmp_path, env=env)  # fmt: skip
        assert res.returncode == 0, res.stderr
        runs["remote"] = read_run(tmp_path / "remote.mcap")
    finally:
        server.terminate()
        server.wait(30)

    def outcomes(run):
        frame = run.trials.sort_values("key")
        return list(
            zip(
                frame["key"],
                frame["status"],
                frame["success"].astype(bool),
                frame["steps"].astype(int),
                frame["metric.obj_to_target"].astype(float),
                strict=True,
            )
        )

    base = outcomes(runs["one"])
    assert len(base) == 8 and all(o[1] == "ok" for o in base)
    assert outcomes(runs["two"]) == base
    assert outcomes(runs["remote"]) == base
    reach = [o for o in base if "/reach-v3/" in o[0]]
    assert len(reach) == 4 and len({o[4] for o in reach}) == 4  # every trial's hand elsewhere
    served = runs["one"].info["policy"]
    assert runs["one"].info["service"]["batching"]["batched"] is True  # act_batch: one copy
    text = json.dumps(runs["one"].info)
    assert "lerobot" in text and "2.14.1" in text, served  # LeRobot's torch, from the runtime


NOISE_PROBE = """
import json, sys
import numpy as np
import torch
from evalharness.policies import TrialContext
from evalharness.policies.lerobot import LeRobotPolicy

draws = []
real_randn = torch.randn
def randn(*a, **k):
    out = real_randn(*a, **k)
    draws.append(out.flatten()[:6].tolist())
    return out
torch.randn = randn

def ctx(seed, episode=0):
    return TrialContext("s", "metaworld", "drawer-close-v3", episode, 0, "Push and close a drawer",
        1, seed, np.random.default_rng(seed), -np.ones(4), np.ones(4), 20,
        {"camera_obs": True, "cameras": ["corner2"], "camera_size": 64,
         "image_convention": "lerobot"})

rng = np.random.default_rng(0)
frames = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(10)]
states = [np.concatenate([rng.normal(size=4), np.zeros(35)]) for _ in range(10)]

def trial(policy, seed, episode=0):
    draws.clear()
    policy.reset(ctx(seed, episode))
    actions = [policy.act({"state": s, "corner2_image": f}).tolist()
               for s, f in zip(states, frames)]
    return actions, list(draws)

a = LeRobotPolicy("lerobot:" + sys.argv[1])
b = LeRobotPolicy("lerobot:" + sys.argv[2])
torch.manual_seed(12345)  # the global generator: must not matter
first = trial(a, 11)
other = trial(a, 12)          # another trial in between
again = trial(a, 11)
torch.manual_seed(999)
b_same = trial(b, 11)
print(json.dumps({"first": first, "again": again, "other": other, "b": b_same,
                  "global_after": torch.initial_seed()}))
"""


def test_lerobot_noise_comes_from_the_trial_and_is_shared_by_checkpoints(lerobot):
    """A diffusion policy's sampling noise: the same trial gives the same draws and actions
    whatever ran before it and whatever the global generator holds; another trial other draws;
    a second checkpoint sees exactly the first one's draws at the same trial (common random
    numbers) and acts otherwise (the weights differ)."""
    out = runtime_python(NOISE_PROBE, str(lerobot["last"]), str(lerobot["first"]))
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    first_actions, first_draws = got["first"]
    again_actions, again_draws = got["again"]
    other_actions, other_draws = got["other"]
    b_actions, b_draws = got["b"]
    assert len(first_draws) >= 2  # two chunks in 10 steps (n_action_steps 8): noise drawn twice
    assert again_actions == first_actions and again_draws == first_draws
    assert other_draws != first_draws and other_actions != first_actions
    assert b_draws == first_draws
    assert b_actions != first_actions


BATCH_PROBE = """
import json, sys
import numpy as np
from evalharness.policies import ActRequest, TrialContext
from evalharness.policies.lerobot import LeRobotPolicy

N = 20  # steps per trial: chunks at steps 0, 8 and 16 (n_action_steps 8)

def ctx(seed):
    return TrialContext("s", "metaworld", "drawer-close-v3", 0, 0, "Push and close a drawer",
        1, seed, np.random.default_rng(seed), -np.ones(4), np.ones(4), N,
        {"camera_obs": True, "cameras": ["corner2"], "camera_size": 64,
         "image_convention": "lerobot"})

def observations(seed):
    r = np.random.default_rng(seed)
    return [{"state": np.concatenate([r.normal(size=4), np.zeros(35)]),
             "corner2_image": r.integers(0, 256, (64, 64, 3), dtype=np.uint8)}
            for _ in range(N)]

policy = LeRobotPolicy("lerobot:" + sys.argv[1])
seeds = [11, 12, 13, 14, 15]
obs = {s: observations(s) for s in seeds}
alone = {}
for s in seeds:  # unbatched: act, one trial after another
    policy.reset(ctx(s))
    alone[s] = [policy.act(o).tolist() for o in obs[s]]
native = []  # LeRobot's own select_action at batch 1, the global generator at the trial's state
import torch
policy.policy.reset()
state = torch.Generator().manual_seed(11).get_state()
for o in obs[11]:
    observation = policy._observation(o, "Push and close a drawer")
    with torch.random.fork_rng(devices=[]):
        torch.set_rng_state(state)
        with torch.inference_mode():
            action = policy.policy.select_action(observation)
        state = torch.get_rng_state()
    native.append(policy._action(action).tolist())
forwards = []
real = policy.policy.diffusion.generate_actions
def counted(batch, noise=None):
    forwards.append(int(batch["observation.state"].shape[0]))
    return real(batch, noise=noise)
policy.policy.diffusion.generate_actions = counted

def batched(starts):
    forwards.clear()
    states = {s: {} for s in starts}
    got = {s: [] for s in starts}
    for t in range(N + max(starts.values())):
        live = [s for s in starts if 0 <= t - starts[s] < N]
        requests = [ActRequest(ctx(s), obs[s][t - starts[s]], states[s]) for s in live]
        for s, action in zip(live, policy.act_batch(requests)):
            got[s].append(action.tolist())
    return got, list(forwards)

lockstep, lockstep_forwards = batched({s: 0 for s in seeds})
mixed, mixed_forwards = batched({11: 0, 12: 3, 13: 0, 14: 8, 15: 1})
print(json.dumps({"alone": alone, "lockstep": lockstep, "mixed": mixed, "native": native,
                  "lockstep_forwards": lockstep_forwards, "mixed_forwards": mixed_forwards}))
"""


def test_lerobot_act_batch_gives_each_trial_its_unbatched_actions(lerobot, tmp_path):
    """A diffusion policy's act_batch (what the policy service calls): five trials stepped
    together (one forward pass for four of them at each new chunk) or at mixed steps get, to
    the last bit, the actions each gets alone through act; with DDIM (no noise after the prior)
    and with DDPM (noise drawn at every denoising step, from each trial's own generator); and
    LeRobot's own select_action at batch 1, fed the same noise, within 1e-5 of them."""
    ddpm = tmp_path / "ddpm"
    shutil.copytree(lerobot["last"], ddpm)
    config = json.loads((ddpm / "config.json").read_text())
    assert config["noise_scheduler_type"] == "DDIM"
    config["noise_scheduler_type"] = "DDPM"
    (ddpm / "config.json").write_text(json.dumps(config))
    results = {}
    for name, policy in (("ddim", lerobot["last"]), ("ddpm", ddpm)):
        out = runtime_python(BATCH_PROBE, str(policy))
        assert out.returncode == 0, out.stderr[-3000:]
        got = json.loads(out.stdout.strip().splitlines()[-1])
        results[name] = got
        assert got["lockstep"] == got["alone"], name
        assert got["mixed"] == got["alone"], name
        # batched for real: 5 trials in lockstep, 3 chunks each, in blocks of 4 rows: 2 passes a
        # chunk instead of 5
        assert got["lockstep_forwards"] == [4] * 6, got["lockstep_forwards"]
        assert len(got["mixed_forwards"]) < 15
        actions = got["alone"]
        assert actions["11"] != actions["12"]  # trials draw their own noise
        # LeRobot at batch 1 (its kernels sum in another order than in a block of 4): the same
        # noise, actions within 1e-5 (the README's 2.4e-6 was measured so)
        assert np.abs(np.array(got["native"]) - np.array(actions["11"])).max() <= 1e-5
    assert results["ddpm"]["alone"]["11"] != results["ddim"]["alone"]["11"]  # DDPM sampled


def test_lerobot_policy_bad_input_is_one_line_before_any_trial(lerobot, cli, tmp_path):
    """A directory that is not a LeRobot policy, a policy whose features the suite does not
    provide (state size, image size, no LeRobot camera), a missing runtime: one line, exit 2,
    no run file."""
    last = lerobot["last"]
    suite = str(lerobot["work"] / "eval.toml")
    wide = tmp_path / "wide"
    shutil.copytree(last, wide)
    config = json.loads((wide / "config.json").read_text())
    config["input_features"]["observation.state"]["shape"] = [8]
    (wide / "config.json").write_text(json.dumps(config))
    two = tmp_path / "two-cameras"
    shutil.copytree(last, two)
    config = json.loads((two / "config.json").read_text())
    config["input_features"]["observation.images.wrist"] = {"type": "VISUAL", "shape": [3, 64, 64]}
    (two / "config.json").write_text(json.dumps(config))
    (tmp_path / "big.toml").write_text(
        (lerobot["work"] / "eval.toml").read_text().replace("camera_size = 64", "camera_size = 96")
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["--policy", f"lerobot:{tmp_path / 'nowhere'}", "--suite", suite], "no such directory"),
        (["--policy", f"lerobot:{empty}", "--suite", suite], "is not a saved LeRobot policy"),
        (["--policy", f"lerobot:{wide}", "--suite", suite], "observation.state of shape [8]"),
        (["--policy", f"lerobot:{two}", "--suite", suite],
         "declares input 'observation.images.wrist'"),
        (["--policy", f"lerobot:{last}", "--suite", str(tmp_path / "big.toml")],
         "set camera_size = 64"),
        (["--policy", f"lerobot:{last}", "--suite", "metaworld-mt10", "--tasks",
          "drawer-close-v3"], "--suite metaworld-lerobot"),
        (["--policy", f"lerobot:{last}", "--suite", "robosuite"], "has no such mapping"),
        (["--policy", f"lerobot:{last}", "--suite", suite, "--checkpoint", str(last)],
         "takes no --checkpoint"),
        (["--policy", f"lerobot:{last}", "--suite", suite, "--policy-instances", "2"],
         "a diffusion policy is batched"),
    ]  # fmt: skip
    for i, (args, needle) in enumerate(cases):
        out = f"bad{i}.mcap"
        res = cli("run", *args, "-o", out, "--quiet", cwd=tmp_path)
        assert res.returncode == 2, (args, res.stderr)
        assert needle in res.stderr, (needle, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not (tmp_path / out).exists()
    missing = cli("run", "--policy", f"lerobot:{last}", "--suite", suite, "-o", "m.mcap",
                  cwd=tmp_path, env={"EVALHARNESS_RUNTIMES": str(empty)})  # fmt: skip
    assert missing.returncode == 2
    assert "evalharness runtime install lerobot" in missing.stderr
    assert not (tmp_path / "m.mcap").exists()


def test_replay_of_a_lerobot_run_reproduces_every_action(lerobot, cli, tmp_path):
    """`replay` of a `lerobot:` run serves the recorded directory from the runtime again:
    every trial reproduces, and two replays record the same actions step by step."""
    suite = str(lerobot["work"] / "eval.toml")
    res = cli("run", "--policy", f"lerobot:{lerobot['last']}", "--suite", suite, "--tasks",
              "drawer-close-v3", "--episodes", "1", "-o", "run.mcap", "--quiet",
              cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    actions = []
    for name in ("r1.mcap", "r2.mcap"):
        rep = cli("replay", "run.mcap", "--all", "-o", name, cwd=tmp_path)
        assert rep.returncode == 0, rep.stderr
        assert "all reproduced" in rep.stdout
        from mcap.reader import make_reader

        with open(tmp_path / name, "rb") as fh:
            actions.append(
                [
                    json.loads(m.data)["values"]
                    for _, _, m in make_reader(fh).iter_messages(topics=["/replay/action"])
                ]
            )
    assert len(actions[0]) == 2 * 24  # two trials of 24 steps
    assert actions[0] == actions[1]


LEROBOT_ENV_PROBE = """
import json, sys
import numpy as np
from lerobot.envs.metaworld import MetaworldEnv

env = MetaworldEnv("drawer-close-v3", obs_type="pixels_agent_pos")
out = {}
for name, global_seed in (("a", 1), ("b", 2)):
    np.random.seed(global_seed)
    obs, _ = env.reset(seed=0)  # the seed lerobot-eval passes for episode 0 (--seed 0)
    out[name] = env._env._last_rand_vec.tolist()
np.random.seed(3)
obs, _ = env.reset(seed=0)
np.save(sys.argv[1] + "/rand_vec.npy", env._env._last_rand_vec)
np.save(sys.argv[1] + "/frame0.npy", obs["pixels"])
action = np.array([0.3, -0.2, 0.1, 0.5], dtype=np.float32)
obs, *_ = env.step(action)
np.save(sys.argv[1] + "/frame1.npy", obs["pixels"])
np.save(sys.argv[1] + "/state1.npy", obs["agent_pos"])
print(json.dumps(out))
"""


def test_lerobot_metaworld_images_are_lerobots_own_and_its_seed_does_not_set_the_scene(tmp_path):
    """Our Meta-World adapter in LeRobot's image convention renders what LeRobot's own
    MetaworldEnv renders: after a step, bit for bit (same scene, same action). Its first frame
    differs only in the goal marker, which LeRobot's env shows at the goal of the reset's first,
    discarded draw (Meta-World's reset runs reset_model twice and moves the marker after the
    last kinematics pass; we draw it where the goal is). And LeRobot's env takes its scene from numpy's global generator: `reset(seed=0)` gives
    another scene when that generator holds another state (what the README says of
    lerobot-eval's episodes)."""
    out = runtime_python(LEROBOT_ENV_PROBE, str(tmp_path))
    assert out.returncode == 0, out.stderr[-3000:]
    scenes = json.loads(out.stdout.strip().splitlines()[-1])
    assert scenes["a"] != scenes["b"]  # the same seed, two scenes

    from evalharness.suites.metaworld import MetaWorldTaskEnv

    env = MetaWorldTaskEnv(
        "drawer-close-v3",
        {"camera_obs": True, "cameras": ["corner2"], "camera_size": 480,
         "image_convention": "lerobot"},
    )  # fmt: skip
    try:
        inner = env._env
        inner._last_rand_vec = np.load(tmp_path / "rand_vec.npy")
        inner._freeze_rand_vec = True
        import mujoco

        state, _ = inner.reset()
        mujoco.mj_forward(inner.model, inner.data)  # as the adapter's reset does
        first = env._observe(state)["corner2_image"]
        step = env.step(np.array([0.3, -0.2, 0.1, 0.5]))
    finally:
        env.close()
    theirs0 = np.load(tmp_path / "frame0.npy")
    np.testing.assert_array_equal(step.obs["corner2_image"], np.load(tmp_path / "frame1.npy"))
    np.testing.assert_array_equal(step.obs["state"][:4], np.load(tmp_path / "state1.npy"))
    differ = np.any(first != theirs0, axis=2)
    rows, cols = np.nonzero(differ)
    assert 0 < differ.sum() < 400  # the marker: a few hundred pixels of 230,400
    assert rows.max() - rows.min() < 30 and cols.max() - cols.min() < 30  # in one place


def test_the_first_frame_shows_the_goal_where_it_is():
    """An image policy's first frame shows the goal marker at the goal the observation reports
    (Meta-World's reset leaves it at the goal of a discarded draw), and an env that ran another
    trial first renders the trial's first frame as a fresh env does."""
    from evalharness.scenarios import parse_scenario
    from evalharness.suites.metaworld import MetaWorldTaskEnv

    scenario = parse_scenario((ROOT / "scenarios" / "metaworld-lerobot.toml").read_text(), "x")
    trials = [t for t in scenario.trials(0) if t.key.task == "drawer-close-v3"]
    a, b = trials[0], next(t for t in trials if t.key.episode == 1)
    fresh = MetaWorldTaskEnv("drawer-close-v3", a.options)
    used = MetaWorldTaskEnv("drawer-close-v3", a.options)
    try:
        expected = fresh.reset(a)
        marker = fresh._env.data.site("goal").xpos  # where the renderer draws it
        np.testing.assert_allclose(marker, expected["state"][36:39], atol=1e-9)
        used.reset(b)
        for _ in range(3):
            used.step(np.zeros(4))
        got = used.reset(a)
        assert set(got) == {"state", "corner2_image"}
        for key, value in expected.items():
            np.testing.assert_array_equal(got[key], value, err_msg=key)
    finally:
        fresh.close()
        used.close()


def test_sweep_and_variance_take_lerobot_policies(lerobot, cli, tmp_path):
    """`sweep --policy lerobot --checkpoints '.../{epoch:06d}/pretrained_model'` scans
    lerobot-train's checkpoint directories (each run file records lerobot:DIR); `variance`
    takes `--policy lerobot:DIR`."""
    suite = str(lerobot["work"] / "eval.toml")
    template = str(lerobot["last"]).replace(f"{STEPS:06d}", "{epoch:06d}")
    sweep = cli("sweep", "--policy", "lerobot", "--checkpoints", template, "--epochs",
                f"10,{STEPS}", "--suite", suite, "--tasks", "reach-v3", "--episodes", "1",
                "--workers", "2", "--out-dir", "sweep", "--quiet", cwd=tmp_path)  # fmt: skip
    assert sweep.returncode == 0, sweep.stderr
    specs = sorted(read_run(p).info["policy"]["spec"] for p in (tmp_path / "sweep").glob("*.mcap"))
    assert f"lerobot:{lerobot['first']}" in specs and f"lerobot:{lerobot['last']}" in specs
    report = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert [p["epoch"] for p in report["epochs"]] == [10, STEPS]
    variance = cli("variance", "--policy", f"lerobot:{lerobot['last']}", "--suite", suite,
                   "--tasks", "reach-v3", "--episodes", "1", "--trials-per-episode", "2",
                   "--repeats", "2", "--workers", "2", "--out-dir", "var", "--quiet",
                   cwd=tmp_path)  # fmt: skip
    assert variance.returncode == 0, variance.stderr
    runs = list((tmp_path / "var").glob("*.mcap"))
    assert len(runs) == 2 and all(
        read_run(p).info["policy"]["spec"] == f"lerobot:{lerobot['last']}" for p in runs
    )


def test_export_leaves_out_error_trials_and_says_so(lerobot, cli, tmp_path):
    """`export --all` of a run with an error trial writes the others and says how many it
    left out (an error's steps stop at the fault: no episode)."""
    faulty = f"{ROOT / 'tests' / 'fault_policies.py'}:Raise"
    res = cli("run", "--policy", faulty, "--policy-arg", 'task="drawer-close-v3"',
              "--policy-arg", "episode=0", "--policy-arg", "trial=0", "--suite",
              str(lerobot["work"] / "eval.toml"), "--tasks", "drawer-close-v3", "--episodes",
              "1", "--max-error-rate", "1", "-o", "run.mcap", "--quiet", cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    statuses = sorted(read_run(tmp_path / "run.mcap").trials["status"])
    assert statuses == ["error", "ok"]
    out = cli("export", "run.mcap", "--lerobot", "ds", "--all", "--camera-size", "64",
              cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "skipping 1 trials recorded as error or timeout" in out.stderr
    assert out.stdout.startswith("1 episodes, 24 frames")
