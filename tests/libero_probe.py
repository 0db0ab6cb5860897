"""Run inside the libero runtime's interpreter by tests/test_libero.py (LIBERO cannot be imported
in the main environment): env-level checks on real LIBERO envs, printed as one JSON object.

    <runtime python> -I tests/libero_probe.py determinism SCENARIO.toml NOISE_STD
    <runtime python> -I tests/libero_probe.py loop SCENARIO.toml NOISE_STD
    <runtime python> -I tests/libero_probe.py tasks
    <runtime python> -I tests/libero_probe.py cameras TASK SIZE|default|off STEPS [RESETS]
    <runtime python> -I tests/libero_probe.py raw-obs SCENARIO.toml OUT_DIR
    <runtime python> -I tests/libero_probe.py openpi-seeding TASK
    <runtime python> -I tests/libero_probe.py lerobot-env TASK LEROBOT_SITE_PACKAGES STEPS
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's evalharness

import numpy as np

from evalharness.policies.oracle import OraclePolicy
from evalharness.rollout import run_trial
from evalharness.scenarios import parse_scenario
from evalharness.suites.libero import LiberoSuite, load_init_states, task_table


def scenario_text(tasks: list[str], episodes: int, trials: int, horizon: int) -> str:
    return (
        f'name = "libero-probe"\nadapter = "libero"\nseed = 7\nepisodes = {episodes}\n'
        f"trials = {trials}\nhorizon = {horizon}\n[options]\ncamera_obs = false\n"
        + "".join(f'[[tasks]]\nname = "{t}"\n' for t in tasks)
    )


def plan(tasks: list[str], episodes: int, trials: int, horizon: int):
    return parse_scenario(scenario_text(tasks, episodes, trials, horizon), "probe.toml").trials()


def low_dim_bytes(obs: dict) -> bytes:
    return b"".join(
        k.encode() + np.asarray(v).tobytes()
        for k, v in sorted(obs.items())
        if not k.endswith("_image")
    )


def determinism(path: str, noise: float) -> dict:
    """For each task of the scenario file: initial observations identical on a fresh env and
    after a disturbed history, the trials of an episode one scene, its episodes different; the
    oracle's outcomes in plan order on one env (what `run --workers 2` must reproduce), again in
    reverse order on the same env, and the first trial alone on a fresh env."""
    suite = LiberoSuite()
    suite.without_cameras()
    trials = parse_scenario(Path(path).read_text(), Path(path).name).trials()
    out: dict = {"tasks": {}, "outcomes": {}}
    policy = OraclePolicy(noise_std=noise)
    rng = np.random.default_rng(1)

    def outcome(record) -> list:
        return [record.status, record.success, record.steps, dict(record.stages)]

    for task in dict.fromkeys(t.key.task for t in trials):
        mine = [t for t in trials if t.key.task == task]
        env = suite.make_env(task, mine[0].options)
        fresh = {t.key: low_dim_bytes(env.reset(t)) for t in mine}
        disturbed_equal = True
        for t in [mine[i] for i in rng.permutation(len(mine))[:2]]:
            env.reset(mine[-1])
            for _ in range(5):
                env.step(rng.uniform(env.action_low, env.action_high))
            disturbed_equal &= low_dim_bytes(env.reset(t)) == fresh[t.key]
        by_episode: dict = {}
        for key, obs in fresh.items():
            by_episode.setdefault(key.episode, set()).add(obs)
        forward = [outcome(run_trial(t, env, policy, "libero")) for t in mine]
        backward = [outcome(run_trial(t, env, policy, "libero")) for t in mine[::-1]][::-1]
        env.close()
        env = suite.make_env(task, mine[0].options)
        alone = outcome(run_trial(mine[0], env, policy, "libero"))
        env.close()
        out["tasks"][task] = {
            "disturbed_equal": disturbed_equal,
            "episode_scene_shared": all(len(v) == 1 for v in by_episode.values()),
            "episodes_differ": len({next(iter(v)) for v in by_episode.values()}) == len(by_episode),
            "reverse_equal": forward == backward,
            "alone_equal": forward[0] == alone,
        }
        for t, o in zip(mine, forward, strict=True):
            out["outcomes"][f"{t.key.suite}/{t.key.task}/{t.key.episode}/{t.key.trial}"] = o
    return out


def loop(path: str, noise: float) -> dict:
    """The scenario's trials in plan order with the oracle, one env per task, in this process:
    the baseline the benchmark compares `evalharness run` with."""
    suite = LiberoSuite()
    suite.without_cameras()
    trials = parse_scenario(Path(path).read_text(), Path(path).name).trials()
    policy = OraclePolicy(noise_std=noise)
    begin = time.perf_counter()
    envs: dict = {}
    successes = 0
    for t in trials:
        if t.key.task not in envs:
            envs[t.key.task] = suite.make_env(t.key.task, t.options)
        successes += run_trial(t, envs[t.key.task], policy, "libero").success
    return {"trials": len(trials), "seconds": time.perf_counter() - begin, "successes": successes}


def tasks_check() -> dict:
    """The shipped task table against the installed LIBERO: task map, languages, init states."""
    import libero.libero as libero_pkg

    root = Path(libero_pkg.__file__).parent
    spec = importlib.util.spec_from_file_location(
        "task_map", root / "benchmark" / "libero_suite_task_map.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    task_map = module.libero_task_map
    table = task_table()
    shipped = {s: [t for t, i in table.items() if i["suite"] == s] for s in task_map}
    # LIBERO's own language function, applied to the file names (benchmark/__init__.py)
    source = (root / "benchmark" / "__init__.py").read_text()
    start = source.index("def grab_language_from_filename")
    end = source.index("\n\n", start)
    scope: dict = {}
    exec(source[start:end], scope)
    languages_equal = all(
        scope["grab_language_from_filename"](t + ".bddl") == table[t]["language"] for t in table
    )
    counts = {
        t: len(load_init_states(root / "init_files" / i["suite"] / f"{t}.pruned_init"))
        for t, i in table.items()
    }
    return {
        "task_map_equal": shipped == {s: list(v) for s, v in task_map.items()},
        "languages_equal": languages_equal,
        "init_state_counts": sorted(set(counts.values())),
        "n_tasks": len(table),
    }


def cameras(task: str, size: str, steps: int, resets: int = 1) -> dict:
    """size: the camera size, "default" (the adapter's), or "off" (no cameras). The mean reset
    time over `resets` resets, then the step rate and the last images."""
    suite = LiberoSuite()
    options: dict = {"camera_obs": size != "off"}
    if size not in ("off", "default"):
        options["camera_size"] = int(size)
    env = suite.make_env(task, options)
    trial = plan([task], 1, 1, steps)[0]
    begin = time.perf_counter()
    for _ in range(resets):
        obs = env.reset(trial)
    reset_s = (time.perf_counter() - begin) / resets
    begin = time.perf_counter()
    for _ in range(steps):
        obs = env.step(np.zeros(7)).obs
    elapsed = time.perf_counter() - begin
    images = {
        k: [list(np.asarray(v).shape), str(np.asarray(v).dtype), float(np.asarray(v).std())]
        for k, v in obs.items()
        if k.endswith("_image")
    }
    env.close()
    return {
        "images": images,
        "steps_per_s": steps / elapsed,
        "reset_s": reset_s,
        "keys": sorted(obs),
        "state": [float(x) for x in obs["state"]],
        "eef": [float(x) for x in [*obs["robot0_eef_pos"], *obs["robot0_gripper_qpos"]]],
    }


def raw_obs(path: str, out: str) -> dict:
    """The raw observation each trial of the scenario starts from (after the reset and the wait
    steps), as the adapter hands it to a policy: OUT/<n>.npz, n in plan order, with the
    instruction."""
    suite = LiberoSuite()
    trials = parse_scenario(Path(path).read_text(), Path(path).name).trials()
    envs: dict = {}
    for n, trial in enumerate(trials):
        env = envs.setdefault(trial.key.task, suite.make_env(trial.key.task, trial.options))
        obs = env.reset(trial)
        keys = ("agentview_image", "robot0_eye_in_hand_image", "robot0_eef_pos",
                "robot0_eef_quat", "robot0_gripper_qpos")  # fmt: skip
        np.savez(Path(out) / f"{n}.npz", instruction=env.instruction,
                 **{k: np.asarray(obs[k]) for k in keys})  # fmt: skip
    for env in envs.values():
        env.close()
    return {"trials": len(trials)}


def openpi_seeding(task: str) -> dict:
    """openpi's LIBERO loop written out (examples/libero/main.py@15a9616: one env per task,
    env.seed(7), then for each episode in order env.reset(), env.set_init_state(states[e]), 10
    no-op steps) against the adapter with env_seed = 7 running the same episodes in another
    order: the observations must be identical, images included; and with the default seeding
    (per trial, from the scene seed) they differ."""
    from libero.libero.envs import OffScreenRenderEnv

    from evalharness.suites.libero import NOOP, _libero_root

    info = task_table()[task]
    root = _libero_root()
    states = load_init_states(root / "init_files" / info["suite"] / f"{task}.pruned_init")
    env = OffScreenRenderEnv(
        bddl_file_name=str(root / "bddl_files" / info["suite"] / f"{task}.bddl"),
        camera_heights=256, camera_widths=256,
    )  # fmt: skip
    env.seed(7)
    theirs = []
    for episode in range(2):
        env.reset()
        obs = env.set_init_state(states[episode])
        for _ in range(10):
            obs, _, _, _ = env.step(NOOP)
        theirs.append(obs)
    env.close()
    suite = LiberoSuite()
    out: dict = {}
    for seeding in (7, "scene"):
        text = scenario_text([task], 2, 1, 10).replace("camera_obs = false", "camera_obs = true")
        text = text.replace("[options]\n", f"[options]\nenv_seed = {json.dumps(seeding)}\n")
        trials = parse_scenario(text, "probe.toml").trials()
        ours = suite.make_env(task, trials[0].options)
        equal = {}
        for trial in (trials[1], trials[0]):  # episode 1 first: the cache, not the order, decides
            obs = ours.reset(trial)
            ref = theirs[trial.key.episode]
            equal[trial.key.episode] = {
                k: bool(np.array_equal(np.asarray(obs[k]), np.asarray(ref[k])))
                for k in (
                    "agentview_image",
                    "robot0_eye_in_hand_image",
                    "robot0_eef_pos",
                    "robot0_gripper_qpos",
                )
            }
        ours.close()
        out[str(seeding)] = equal
    return out


def _lerobot_libero_module(site: str):
    """LeRobot's own ``lerobot/envs/libero.py`` (the LeRobot runtime's file, unmodified), run
    here, on this runtime's LIBERO, robosuite, MuJoCo and NumPy: the LeRobot runtime has no
    LIBERO, and LeRobot's package does not import here (its pandas is built for NumPy 2). The
    module imports ``lerobot.processor`` only for the type alias ``RobotObservation`` (a dict),
    which a stub provides; torch (for ``torch.load`` of the init states) comes from the LeRobot
    runtime, after this runtime's packages on the path."""
    import importlib.util
    import types

    sys.path.append(site)
    package = types.ModuleType("lerobot")
    package.__path__ = []
    processor = types.ModuleType("lerobot.processor")
    processor.RobotObservation = dict  # type: ignore[attr-defined]
    sys.modules.update({"lerobot": package, "lerobot.processor": processor})
    path = Path(site) / "lerobot" / "envs" / "libero.py"
    spec = importlib.util.spec_from_file_location("lerobot.envs.libero", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def lerobot_env(task: str, site: str, steps: int) -> dict:
    """LeRobot's LiberoEnv, built as lerobot-eval builds it (``create_libero_envs``: the task's
    suite and index, the episode as ``episode_index``, ``obs_type = "pixels_agent_pos"``, its
    default cameras and 256 x 256), reset with the trial's scene seed, against our adapter on the
    same trial mapped by `libero_observation`: every leaf of the observation, after the reset
    and after each of `steps` random actions given to both."""
    from evalharness.policies.lerobot import libero_observation

    module = _lerobot_libero_module(site)  # torch on the path first: LIBERO's benchmark needs it
    from libero.libero import benchmark

    suite_name = task_table()[task]["suite"]
    libero_suite = benchmark.get_benchmark_dict()[suite_name]()
    task_id = [t.name for t in libero_suite.tasks].index(task)
    trial = plan([task], 2, 1, steps)[1]  # episode 1: init state 1
    theirs = module.LiberoEnv(
        task_suite=libero_suite, task_id=task_id, task_suite_name=suite_name,
        episode_index=trial.key.episode, obs_type="pixels_agent_pos", render_mode="rgb_array",
    )  # fmt: skip
    ours = LiberoSuite().make_env(task, {"camera_obs": True})
    their_obs, _ = theirs.reset(seed=trial.seeds.scene % 2**32)
    our_obs = ours.reset(trial)
    rng = np.random.default_rng(0)
    frames: list = []

    def leaves(tree, prefix=""):
        for key, value in tree.items():
            if isinstance(value, dict):
                yield from leaves(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}", value

    def compare(mine, reference) -> dict:
        a, b = dict(leaves(mine)), dict(leaves(reference))
        out = {"keys_equal": sorted(a) == sorted(b), "leaves": {}}
        for key in sorted(set(a) | set(b)):
            x, y = a.get(key), b.get(key)
            if x is None or y is None:
                out["leaves"][key] = [x is None and y is None, None, None]
            else:
                x, y = np.asarray(x), np.asarray(y)
                out["leaves"][key] = [
                    bool(x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y)),
                    list(y.shape),
                    str(y.dtype),
                ]
        return out

    frames.append(compare(libero_observation(our_obs), their_obs))
    for _ in range(steps):
        action = rng.uniform(-1, 1, 7)
        their_obs, *_ = theirs.step(action)
        frames.append(compare(libero_observation(ours.step(action).obs), their_obs))
    result = {
        "frames": frames,
        "task": [theirs.task_description, ours.instruction],
        "raw_keys": sorted(our_obs),
        "agentview_spread": float(np.asarray(our_obs["agentview_image"]).std()),
    }
    theirs.close()
    ours.close()
    return result


if __name__ == "__main__":
    mode, args = sys.argv[1], sys.argv[2:]
    if mode == "lerobot-env":
        print(json.dumps(lerobot_env(args[0], args[1], int(args[2]))))
        sys.exit(0)
    if mode == "openpi-seeding":
        print(json.dumps(openpi_seeding(args[0])))
        sys.exit(0)
    if mode == "raw-obs":
        print(json.dumps(raw_obs(args[0], args[1])))
        sys.exit(0)
    if mode == "determinism":
        result = determinism(args[0], float(args[1]))
    elif mode == "loop":
        result = loop(args[0], float(args[1]))
    elif mode == "tasks":
        result = tasks_check()
    else:
        result = cameras(args[0], args[1], int(args[2]), int(args[3]) if len(args) > 3 else 1)
    print(json.dumps(result))
