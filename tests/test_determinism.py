"""The per-suite determinism test, for every built-in simulator: the same trial key gives
bit-identical initial observations and the same outcome, whatever the worker count and
whatever the env ran before."""

import numpy as np
import pytest

from evalharness.executors.local import LocalExecutor, WorkerSpec
from evalharness.policies.oracle import OraclePolicy
from evalharness.rollout import run_trial
from evalharness.scenarios import parse_scenario
from evalharness.suites import load_adapter

SUITES = {
    "metaworld": ("pick-place-v3", "drawer-close-v3", 60),
    "robosuite": ("Lift", "Stack", 40),
}


def plan(adapter):
    a, b, horizon = SUITES[adapter]
    return parse_scenario(
        f'name = "det"\nadapter = "{adapter}"\nseed = 3\nepisodes = 2\ntrials = 2\n'
        f'horizon = {horizon}\n[[tasks]]\nname = "{a}"\n[[tasks]]\nname = "{b}"\n'
    ).trials()


def as_bytes(obs):
    if isinstance(obs, dict):
        return b"".join(k.encode() + np.asarray(v).tobytes() for k, v in sorted(obs.items()))
    return np.asarray(obs).tobytes()


@pytest.fixture(scope="module", params=list(SUITES))
def adapter(request):
    return request.param


def test_initial_observations_are_bit_identical_whatever_ran_before(adapter):
    suite = load_adapter(adapter)
    trials = plan(adapter)
    tasks = sorted({t.key.task for t in trials})
    fresh = {}
    for task in tasks:
        env = suite.make_env(task, {})
        for t in [t for t in trials if t.key.task == task]:
            fresh[t.key] = as_bytes(env.reset(t))
        env.close()
    envs = {task: suite.make_env(task, {}) for task in tasks}
    rng = np.random.default_rng(1)
    for t in [trials[i] for i in rng.permutation(len(trials))]:
        env = envs[t.key.task]
        env.reset(trials[-1] if trials[-1].key.task == t.key.task else trials[0])
        for _ in range(5):  # disturb the state
            env.step(rng.uniform(env.action_low, env.action_high))
        assert as_bytes(env.reset(t)) == fresh[t.key], t.key
    by_episode = {}
    for key, obs in fresh.items():
        by_episode.setdefault((key.task, key.episode), set()).add(obs)
    assert all(len(v) == 1 for v in by_episode.values())  # trials of an episode: same scene
    scenes = [next(iter(v)) for v in by_episode.values()]
    assert len(set(scenes)) == len(scenes)  # different episodes: different scenes


def test_outcomes_do_not_depend_on_worker_count_or_history(adapter):
    trials = plan(adapter)
    spec = WorkerSpec(adapter, "plugin:oracle", None, {"noise_std": 0.6})
    runs = []
    for workers, order in ((1, trials), (2, trials[::-1])):
        records = []
        LocalExecutor(spec, workers=workers).run(order, records.append)
        runs.append({r.key: (r.status, r.success, r.steps, r.stages) for r in records})
    assert runs[0] == runs[1]
    assert all(status == "ok" for status, *_ in runs[0].values())
    # and in-process, each trial alone on a fresh env
    suite = load_adapter(adapter)
    for t in trials[:3]:
        r = run_trial(t, suite.make_env(t.key.task, {}), OraclePolicy(noise_std=0.6), adapter)
        assert (r.status, r.success, r.steps, r.stages) == runs[0][t.key]


def test_a_worker_keeps_a_bounded_number_of_envs_and_the_same_outcomes():
    """A worker closes its least recently used env beyond MAX_CACHED_ENVS (LIBERO-90 has 90
    tasks at ~300 MB an env): the outcomes are those of fresh envs."""
    from evalharness.executors.local import MAX_CACHED_ENVS, run_cached

    tasks = ["reach-v3", "push-v3", "drawer-close-v3", "button-press-topdown-v3", "window-open-v3",
             "door-open-v3"]  # fmt: skip
    trials = parse_scenario(
        'name = "cache"\nadapter = "metaworld"\nseed = 3\nepisodes = 1\ntrials = 1\n'
        "horizon = 40\n" + "".join(f'[[tasks]]\nname = "{t}"\n' for t in tasks)
    ).trials()
    suite = load_adapter("metaworld")
    policy = OraclePolicy(noise_std=0.6)
    envs: dict = {}
    cached = []
    for t in [*trials, trials[0]]:  # the first task again, after it was evicted
        r = run_cached(t, suite, envs, policy, "metaworld")
        cached.append((r.status, r.success, r.steps, r.stages))
        assert len(envs) <= MAX_CACHED_ENVS
    assert [key[0] for key in envs] == [*tasks[-(MAX_CACHED_ENVS - 1) :], tasks[0]]
    for t, got in zip([*trials, trials[0]], cached, strict=True):
        r = run_trial(t, suite.make_env(t.key.task, {}), OraclePolicy(noise_std=0.6), "metaworld")
        assert (r.status, r.success, r.steps, r.stages) == got, t.key
