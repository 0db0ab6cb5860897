"""LeRobot policies on LIBERO (`--policy lerobot:DIR --suite <a LIBERO suite>`): the simulator in
the libero runtime, the policy served by the LeRobot runtime, the observation LeRobot's own
LIBERO env would give (tests/libero_probe.py `lerobot-env` compares it with LeRobot's
`LiberoEnv` run on the same trial), then LeRobot's own env and policy processors.

The policy is a real LeRobot-saved one with LIBERO's features, made in the LeRobot runtime with
LeRobot's code: a `DiffusionConfig` with the two cameras and the 8-d state, its weights as
`DiffusionPolicy` initialises them, processors from `make_pre_post_processors` with made-up
dataset statistics, all written by `save_pretrained` (untrained: it acts, not well)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from evalharness.record.reader import read_run
from evalharness.runtime import get_runtime
from tests.test_lerobot import runtime_python

ROOT = Path(__file__).resolve().parents[1]
PROBE = str(Path(__file__).with_name("libero_probe.py"))
LEROBOT = get_runtime("lerobot")
TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"  # LIBERO-Object
SIZE = 64  # the policy's cameras (and the test suite's camera_size)
ACTION_MIN, ACTION_MAX = -0.4, 0.6  # the made-up action statistics (min-max normalised)

SUITE = f"""\
name = "lerobot-libero"
adapter = "libero"
seed = 7
episodes = 2
trials = 1
horizon = 10

[options]
camera_obs = true
cameras = ["agentview", "robot0_eye_in_hand"]
camera_size = {SIZE}

[[tasks]]
name = "{TASK}"
"""

MAKE_POLICY = """
import sys
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors

out, size, low, high = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
torch.manual_seed(0)
image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, size, size))
cfg = DiffusionConfig(
    input_features={
        "observation.images.image": image,
        "observation.images.image2": image,
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
    },
    output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
    down_dims=(32, 64, 128),
    num_inference_steps=8,
    noise_scheduler_type="DDIM",
    crop_shape=None,
    device="cpu",
    push_to_hub=False,
)
policy = DiffusionPolicy(cfg)
def channels(v):
    return torch.full((3, 1, 1), v)
stats = {
    "observation.images.image": {"mean": channels(0.5), "std": channels(0.25)},
    "observation.images.image2": {"mean": channels(0.5), "std": channels(0.25)},
    "observation.state": {
        "min": torch.tensor([-0.5, -0.5, 0.0, -3.2, -3.2, -3.2, -0.05, -0.05]),
        "max": torch.tensor([0.5, 0.5, 1.5, 3.2, 3.2, 3.2, 0.05, 0.05]),
        "mean": torch.zeros(8), "std": torch.ones(8),
    },
    "action": {
        "min": torch.full((7,), low), "max": torch.full((7,), high),
        "mean": torch.zeros(7), "std": torch.ones(7),
    },
}
pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
policy.save_pretrained(out)
pre.save_pretrained(out)
post.save_pretrained(out)
print("saved", out)
"""


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    assert LEROBOT.status() == "installed", "the README's test command installs it"
    assert get_runtime("libero").status() == "installed", "the README's test command installs it"
    out = tmp_path_factory.mktemp("lerobot-libero") / "policy"
    made = runtime_python(MAKE_POLICY, str(out), str(SIZE), str(ACTION_MIN), str(ACTION_MAX))
    assert made.returncode == 0, made.stderr[-3000:]
    config = json.loads((out / "config.json").read_text())
    assert config["type"] == "diffusion"
    assert set(config["input_features"]) == {
        "observation.images.image",
        "observation.images.image2",
        "observation.state",
    }
    return out


SEES_PROBE = """
import json, sys
import numpy as np
import torch
from evalharness.policies import TrialContext
from evalharness.policies.lerobot import LeRobotPolicy

size = int(sys.argv[2])
instruction = "pick up the alphabet soup and place it in the basket"
def ctx(seed, episode):
    return TrialContext("lerobot-libero", "libero", sys.argv[3], episode, 0, instruction, 1, seed,
        np.random.default_rng(seed), -np.ones(7), np.ones(7), 20,
        {"camera_obs": True, "camera_size": size})

rng = np.random.default_rng(0)
def raw():
    quat = rng.normal(size=4)
    return {
        "agentview_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "robot0_eef_pos": rng.normal(size=3), "robot0_eef_quat": quat / np.linalg.norm(quat),
        "robot0_eef_mat": rng.normal(size=(3, 3)), "robot0_gripper_qpos": rng.normal(size=2),
        "robot0_gripper_qvel": rng.normal(size=2), "robot0_joint_pos": rng.normal(size=7),
        "robot0_joint_vel": rng.normal(size=7), "state": np.zeros(8),
    }

policy = LeRobotPolicy("lerobot:" + sys.argv[1])
seen, chosen = [], []
policy.reset(ctx(11, 0))
inner = policy.policy
select = inner.select_action
def spy(batch, *a, **k):
    seen.append({k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()})
    out = select(batch, *a, **k)
    chosen.append(out.clone())
    return out
inner.select_action = spy

obs = [raw() for _ in range(5)]
actions = [policy.act(o) for o in obs]
queued = len(inner._queues["action"])
policy.reset(ctx(12, 1))
after_reset = len(inner._queues["action"])
from evalharness.suites.libero import _axis_angle
first = seen[0]
state = np.concatenate([obs[0]["robot0_eef_pos"], _axis_angle(obs[0]["robot0_eef_quat"]),
                        obs[0]["robot0_gripper_qpos"]])
print(json.dumps({
    "keys": sorted(first),
    "task": first["task"],
    "shapes": {k: list(v.shape) for k, v in first.items() if isinstance(v, torch.Tensor)},
    "state": first["observation.state"][0].tolist(),
    "state_expected": state.tolist(),
    "state_min": [-0.5, -0.5, 0.0, -3.2, -3.2, -3.2, -0.05, -0.05],
    "state_max": [0.5, 0.5, 1.5, 3.2, 3.2, 3.2, 0.05, 0.05],
    "image_max_error": max(
        float((first[f"observation.images.{n}"][0] * 0.25 + 0.5
               - torch.from_numpy(np.ascontiguousarray(obs[0][k][::-1, ::-1])).permute(2, 0, 1)
               / 255).abs().max())
        for n, k in (("image", "agentview_image"), ("image2", "robot0_eye_in_hand_image"))),
    "raw_actions": [c[0].tolist() for c in chosen],
    "actions": [a.tolist() for a in actions],
    "queued_before_reset": queued,
    "queued_after_reset": after_reset,
}))
"""


def test_a_lerobot_policy_on_libero_sees_lerobots_processed_observation(policy_dir):
    """In the LeRobot runtime, no simulator: raw LIBERO observations through `LeRobotPolicy`:
    the batch `select_action` gets is LeRobot's, made by LeRobot's own processors: the two
    cameras as `observation.images.image` / `image2`, rotated 180 degrees (LiberoProcessorStep)
    and normalised (the policy's preprocessor), the 8-d state (eef position, axis-angle of its
    quaternion, gripper joints) min-max normalised, the instruction as `task`; the 7-d actions
    are the policy's unnormalised by the postprocessor; `reset` empties the action queue."""
    out = runtime_python(SEES_PROBE, str(policy_dir), str(SIZE), TASK)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    images = ["observation.images.image", "observation.images.image2"]
    assert {*images, "observation.state", "task"} <= set(got["keys"])
    assert "observation.robot_state" not in got["keys"]  # LiberoProcessorStep consumed it
    # row 0 is the trial's (a diffusion policy's select_action runs on zero-padded blocks)
    assert got["task"][0] == "pick up the alphabet soup and place it in the basket"
    assert got["shapes"]["observation.state"][1:] == [8]
    for name in images:
        assert got["shapes"][name][1:] == [3, SIZE, SIZE]
    assert got["image_max_error"] < 1e-6  # our raw frame, rotated by LeRobot, normalised
    low, high = np.array(got["state_min"]), np.array(got["state_max"])
    expected = (np.array(got["state_expected"]) - low) / (high - low) * 2 - 1
    np.testing.assert_allclose(got["state"], expected, rtol=1e-5, atol=1e-5)
    raw = np.array(got["raw_actions"])
    actions = np.array(got["actions"])
    assert actions.shape == (5, 7)
    np.testing.assert_allclose(
        actions, (raw + 1) / 2 * (ACTION_MAX - ACTION_MIN) + ACTION_MIN, rtol=1e-5, atol=1e-6
    )
    assert len({tuple(a) for a in actions}) == 5  # not a constant
    assert got["queued_before_reset"] == 3  # a chunk of 8: 5 used
    assert got["queued_after_reset"] == 0


def test_lerobot_libero_observation_is_lerobots_own_env(tmp_path):
    """LeRobot's own `LiberoEnv` (lerobot/envs/libero.py, run in the libero runtime: LeRobot's
    runtime has no LIBERO) and our adapter, on the same trial (init state, scene seed) and the
    same random actions: every leaf of LeRobot's observation (pixels.image, pixels.image2 at
    256 x 256, robot_state.eef.pos / quat / mat, gripper.qpos / qvel, joints.pos / vel) equals
    ours mapped by `libero_observation`, bit for bit, after the reset and after each step; the
    instruction is the env's task_description."""
    runtime = get_runtime("libero")
    # why the probe loads LeRobot's file rather than its package: LeRobot's runtime has no
    # LIBERO, and LeRobot's package does not import beside LIBERO's NumPy 1.26
    assert not (LEROBOT.site_packages / "libero").exists()
    plain = subprocess.run(
        [str(runtime.python), "-I", "-c",
         f"import sys; sys.path.append({str(LEROBOT.site_packages)!r}); import lerobot.envs.libero"],
        capture_output=True, text=True, timeout=300, env=runtime.environ(),
    )  # fmt: skip
    assert plain.returncode != 0 and "pandas" in plain.stderr, plain.stderr[-2000:]
    proc = subprocess.run(
        [str(runtime.python), "-I", PROBE, "lerobot-env", TASK, str(LEROBOT.site_packages), "3"],
        capture_output=True,
        text=True,
        timeout=900,
        env=runtime.environ(),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["task"][0] == got["task"][1]
    assert got["agentview_spread"] > 1.0  # a rendered scene, not a blank frame
    frames = got["frames"]
    assert len(frames) == 4
    expected = {
        "pixels.image": [[256, 256, 3], "uint8"],
        "pixels.image2": [[256, 256, 3], "uint8"],
        "robot_state.eef.pos": [[3], "float64"],
        "robot_state.eef.quat": [[4], "float64"],
        "robot_state.eef.mat": [[3, 3], "float64"],
        "robot_state.gripper.qpos": [[2], "float64"],
        "robot_state.gripper.qvel": [[2], "float64"],
        "robot_state.joints.pos": [[7], "float64"],
        "robot_state.joints.vel": [[7], "float64"],
    }
    for frame in frames:
        assert frame["keys_equal"], frame
        assert {k: v[1:] for k, v in frame["leaves"].items()} == expected
        assert all(v[0] for v in frame["leaves"].values()), frame["leaves"]


def outcomes(path: Path) -> list:
    frame = read_run(path).trials.sort_values("key")
    return [
        (r["key"], r["status"], bool(r["success"]), int(r["steps"]),
         float(r["metric.object_to_target"]))
        for _, r in frame.iterrows()
    ]  # fmt: skip


def test_a_lerobot_policy_runs_a_libero_suite_alike_with_one_and_two_workers(
    policy_dir, cli, tmp_path
):
    """`run --policy lerobot:DIR --suite <LIBERO scenario>`: the simulator in the libero
    runtime's workers, the policy served by the LeRobot runtime; ok trials, the same outcomes
    (to the final object distance) with 1 worker and with 2 workers (a diffusion policy is
    served batched: the two workers' trials share its blocks); the run file records both
    runtimes' versions."""
    suite = tmp_path / "lerobot-libero.toml"
    suite.write_text(SUITE)
    runs = {}
    for name, extra in (
        ("one", ["--workers", "1"]),
        ("two", ["--workers", "2"]),
    ):
        res = cli("run", "--policy", f"lerobot:{policy_dir}", "--suite", str(suite), "-o",
                  f"{name}.mcap", "--quiet", *extra, cwd=tmp_path)  # fmt: skip
        assert res.returncode == 0, res.stderr
        runs[name] = outcomes(tmp_path / f"{name}.mcap")
    assert len(runs["one"]) == 2 and all(o[1] == "ok" and o[3] == 10 for o in runs["one"])
    assert runs["two"] == runs["one"]
    info = read_run(tmp_path / "one.mcap").info
    assert info["versions"]["robosuite"] == "1.4.0"  # the suite: the libero runtime's
    text = json.dumps(info["policy"])
    assert "lerobot" in text and "2.14.1" in text  # the policy: the LeRobot runtime's torch


def test_a_lerobot_policy_libero_input_it_cannot_get_is_one_line_before_any_trial(
    policy_dir, cli, tmp_path
):
    """A policy declaring a state of another size, an input LeRobot's LIBERO env does not
    have, an action of another size; a suite that renders its cameras at another size, not at
    all, or without the wrist camera: one line, exit 2, no run file."""

    def variant(name, change):
        path = tmp_path / name
        shutil.copytree(policy_dir, path)
        config = json.loads((path / "config.json").read_text())
        change(config)
        (path / "config.json").write_text(json.dumps(config))
        return f"lerobot:{path}"

    def suite(name, old, new):
        path = tmp_path / f"{name}.toml"
        text = SUITE.replace(old, new)
        assert text != SUITE
        path.write_text(text)
        return str(path)

    good = str(tmp_path / "good.toml")
    Path(good).write_text(SUITE)
    policy = f"lerobot:{policy_dir}"
    wide = variant("wide", lambda c: c["input_features"]["observation.state"].update(shape=[9]))
    extra = variant(
        "extra",
        lambda c: c["input_features"].update(
            {"observation.images.wrist": {"type": "VISUAL", "shape": [3, SIZE, SIZE]}}
        ),
    )
    four = variant("four", lambda c: c["output_features"]["action"].update(shape=[4]))
    cases = [
        ([wide, good], "observation.state of shape [9]; LeRobot's LIBERO env gives [8]"),
        ([extra, good], "declares input 'observation.images.wrist'"),
        ([four, good], "outputs actions of shape [4]; LIBERO takes 7"),
        ([policy, suite("big", f"camera_size = {SIZE}", "camera_size = 128")],
         f"set camera_size = {SIZE}"),
        ([policy, suite("dark", "camera_obs = true", "camera_obs = false")],
         "does not render it"),
        ([policy, suite("one-camera", ', "robot0_eye_in_hand"]', "]")],
         "reads observation.images.image2 (LIBERO's robot0_eye_in_hand camera)"),
    ]  # fmt: skip
    for i, ((spec, scenario), needle) in enumerate(cases):
        out = f"bad{i}.mcap"
        res = cli("run", "--policy", spec, "--suite", scenario, "-o", out, "--quiet",
                  cwd=tmp_path)  # fmt: skip
        assert res.returncode == 2, (spec, res.stderr)
        assert needle in res.stderr, (needle, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not (tmp_path / out).exists()


def test_every_libero_suite_gives_what_a_lerobot_libero_policy_reads():
    """The shipped LIBERO suites render both cameras at 256 x 256, LeRobot's LiberoEnv's size:
    a policy with LeRobot's LIBERO features at that size passes their checks, one at 64 is
    told which camera_size to set."""
    from evalharness.errors import EvalHarnessError
    from evalharness.policies.lerobot_dir import Feature, LeRobotDir
    from evalharness.scenarios import parse_scenario

    def policy(size: int) -> LeRobotDir:
        image = Feature("VISUAL", (3, size, size))
        inputs = {
            "observation.images.image": image,
            "observation.images.image2": image,
            "observation.state": Feature("STATE", (8,)),
        }
        return LeRobotDir(Path("p"), "diffusion", inputs, {"action": Feature("ACTION", (7,))}, 8)

    names = ["libero-spatial", "libero-object", "libero-goal", "libero-10", "libero-90"]
    for name in names:
        path = ROOT / "scenarios" / f"{name}.toml"
        scenario = parse_scenario(path.read_text(), path.name)
        trials = scenario.trials(0)
        assert scenario.adapter == "libero"
        policy(256).check_trials("libero", trials)
        with pytest.raises(EvalHarnessError, match="set camera_size = 64"):
            policy(64).check_trials("libero", trials)
