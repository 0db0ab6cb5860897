"""Real Meta-World simulations: determinism of resets and of whole trials."""

import dataclasses

import pytest

from evalharness.policies.oracle import OraclePolicy
from evalharness.rollout import run_trial
from evalharness.scenarios import parse_scenario
from evalharness.suites import load_adapter

SCENARIO = """
name = "mw"
adapter = "metaworld"
seed = 11
episodes = 3
trials = 2
horizon = 60
[[tasks]]
name = "pick-place-v3"
[[tasks]]
name = "drawer-close-v3"
"""


@pytest.fixture(scope="module")
def suite():
    return load_adapter("metaworld")


@pytest.fixture(scope="module")
def plan():
    return parse_scenario(SCENARIO).trials()


def test_stage_flags_and_instruction(suite, plan):
    env = suite.make_env("pick-place-v3", {})
    assert env.stage_names == ("near_object", "grasped")
    assert suite.make_env("drawer-close-v3", {}).stage_names == ("near_object",)
    trial = plan[0]
    record = run_trial(dataclasses.replace(trial, horizon=150), env, OraclePolicy(), "metaworld")
    assert record.success and record.stages == {"near_object": True, "grasped": True}
    assert env.instruction == "pick place"


def test_oracle_noise_lowers_success_and_is_reproducible(suite):
    sc = parse_scenario(
        SCENARIO.replace("episodes = 3", "episodes = 4")
        .replace("horizon = 60", "horizon = 150")
        .replace("trials = 2", "trials = 3")
    ).narrow(tasks=["pick-place-v3"])
    env = suite.make_env("pick-place-v3", {})

    def rates(noise):
        recs = [run_trial(t, env, OraclePolicy(noise_std=noise), "metaworld") for t in sc.trials()]
        return [r.success for r in recs], [r.steps for r in recs]

    clean, noisy = rates(0.0), rates(1.5)
    assert sum(clean[0]) == len(clean[0])
    assert sum(noisy[0]) < sum(clean[0])
    assert rates(1.5) == noisy  # same seeds, same outcomes and step counts


def test_unknown_option_is_refused(suite):
    from evalharness.errors import EvalHarnessError

    with pytest.raises(EvalHarnessError, match="unknown option"):
        suite.make_env("reach-v3", {"camera": "left"})


CAMERAS = """
name = "mw-cameras"
adapter = "metaworld"
seed = 3
episodes = 2
trials = 2
horizon = 30
[options]
camera_obs = true
cameras = ["corner", "gripperPOV"]
camera_size = 48
[[tasks]]
name = "reach-v3"
"""


def test_cameras_give_upright_uint8_images_beside_the_state(suite):
    """With camera_obs the observation is {state, <camera>_image}: the 39-d state it always was
    (the same numbers as without cameras) and H x W x 3 uint8 frames, MuJoCo's render flipped
    upright (Meta-World's cameras were made for mujoco-py's bottom-up images); a policy that
    reads no images gets the dict without them."""
    import mujoco
    import numpy as np

    trial = parse_scenario(CAMERAS, "c.toml").trials()[0]
    plain = suite.make_env("reach-v3", {}).reset(trial)
    env = suite.make_env("reach-v3", trial.options)
    obs = env.reset(trial)
    assert set(obs) == {"state", "corner_image", "gripperPOV_image"}
    assert np.array_equal(obs["state"], plain)
    for name in ("corner_image", "gripperPOV_image"):
        assert obs[name].shape == (48, 48, 3) and obs[name].dtype == np.uint8
        assert obs[name].std() > 5  # a scene, not a blank frame
    model, data = env.mujoco()
    raw = mujoco.Renderer(model, 48, 48)
    raw.update_scene(data, camera="corner")
    flags = raw.scene.flags
    flags[mujoco.mjtRndFlag.mjRND_SHADOW] = flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    assert np.array_equal(obs["corner_image"], raw.render()[::-1])
    raw.close()
    moved = env.step(np.array([1.0, 0.0, 0.0, 0.0])).obs  # the hand moves: its camera's view too
    assert set(moved) == set(obs) and not np.array_equal(moved["gripperPOV_image"],
                                                         obs["gripperPOV_image"])  # fmt: skip
    env.close()
    suite.without_cameras()
    try:
        quiet = suite.make_env("reach-v3", trial.options)
        assert set(quiet.reset(trial)) == {"state"}
        quiet.close()
    finally:
        suite.cameras = True


def test_camera_runs_are_identical_across_workers_and_orders(tmp_path, cli):
    """An image-reading policy that digests every observation it gets, pixels included: the
    same digests with 1 and 2 workers; the oracle (which reads no images) runs on the same
    scenario with the outcomes of the camera-less one; a bad camera name is refused before any
    trial."""
    from pathlib import Path

    from evalharness.record.reader import read_run

    suite = tmp_path / "cams.toml"
    suite.write_text(CAMERAS)
    policy = f"{Path(__file__).with_name('probe_policies.py')}:ImageDigestOracle"
    digests = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}.mcap"
        proc = cli("run", "--policy", policy, "--policy-arg", "noise_std=0.5", "--suite",
                   str(suite), "--workers", workers, "-o", str(out), "--quiet")  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        trials = read_run(out).trials.sort_values("key")
        assert set(trials["metric.images"]) == {2.0}
        assert set(trials["metric.image_pixels"]) == {2 * 48 * 48 * 3}
        digests.append(list(zip(trials["key"], trials["metric.trajectory"], strict=True)))
    assert digests[0] == digests[1] and len({d for _, d in digests[0]}) == 4
    outcomes = {}
    for name, text in (("cams", CAMERAS), ("plain", CAMERAS.split("[options]")[0]
                        + "[[tasks]]\nname = \"reach-v3\"\n")):  # fmt: skip
        (tmp_path / f"{name}.toml").write_text(text)
        out = tmp_path / f"oracle-{name}.mcap"
        proc = cli("run", "--policy", "plugin:oracle", "--policy-arg", "noise_std=0.5",
                   "--suite", str(tmp_path / f"{name}.toml"), "-o", str(out), "--quiet")  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        t = read_run(out).trials
        outcomes[name] = sorted(
            zip(t["trial"], t["episode"], t["success"], t["steps"], strict=True)
        )
    assert outcomes["cams"] == outcomes["plain"]
    bad = tmp_path / "bad.toml"
    bad.write_text(CAMERAS.replace('"gripperPOV"', '"gripperCam"'))
    proc = cli(
        "run", "--policy", "plugin:oracle", "--suite", str(bad), "-o", str(tmp_path / "b.mcap")
    )
    assert proc.returncode == 2 and "cameras must be a list of distinct names" in proc.stderr
    assert not (tmp_path / "b.mcap").exists()


def test_the_readmes_image_policy_runs_on_mt10_with_cameras(tmp_path, cli):
    """The README's command, word for word (with an output file): the example image policy
    gets the 64 x 64 frames of `metaworld-mt10-cameras`."""
    import re
    import shlex
    from pathlib import Path

    from evalharness.record.reader import read_run

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    (line,) = re.findall(r"^evalharness run --policy examples/image_policy\.py.*$", readme, re.M)
    out = tmp_path / "image.mcap"
    proc = cli(*shlex.split(line)[1:], "-o", str(out), "--quiet", cwd=root)
    assert proc.returncode == 0, proc.stderr
    trials = read_run(out).trials
    assert len(trials) == 1 and set(trials["status"]) == {"ok"}
    assert set(trials["metric.image_height"]) == {64.0} == set(trials["metric.image_width"])
