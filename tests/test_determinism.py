"""The per-suite determinism test, for every built-in simulator: the same trial key gives
bit-identical initial observations and the same outcome, whatever the worker count and
whatever the env ran before. The trials are chosen to end differently (successes after
different step counts, failures, stages reached in some trials only) and are compared step by
step: a digest of every observation and action (`probe_policies.DigestOracle`)."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from probe_policies import DigestOracle

from evalharness.executors.local import LocalExecutor, WorkerSpec
from evalharness.rollout import run_trial
from evalharness.scenarios import parse_scenario
from evalharness.suites import load_adapter

SUITES = {
    "metaworld": ("pick-place-v3", "drawer-close-v3", 120),
    "robosuite": ("Lift", "Stack", 40),
}
DIGEST = f"{Path(__file__).with_name('probe_policies.py')}:DigestOracle"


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


def outcome(r):
    return (r.status, r.success, r.steps, tuple(r.stages.items()), r.metrics["trajectory"])


def test_outcomes_do_not_depend_on_worker_count_or_history(adapter):
    trials = plan(adapter)
    spec = WorkerSpec(adapter, DIGEST, None, {"noise_std": 0.6})
    runs = []
    for workers, order in ((1, trials), (2, trials[::-1])):
        records = []
        LocalExecutor(spec, workers=workers).run(order, records.append)
        runs.append({r.key: outcome(r) for r in records})
    assert runs[0] == runs[1]
    first = runs[0].values()
    assert all(status == "ok" for status, *_ in first)
    # the trials differ (else a wrong seed could not show): every trajectory is its own, and
    # the outcomes (success, steps, stages) are not all alike
    assert len({o[-1] for o in first}) == len(trials)
    assert len({o[:-1] for o in first}) >= 3, sorted(first)
    # and in-process, on one env of the first task
    suite = load_adapter(adapter)
    env = suite.make_env(trials[0].key.task, {})
    for t in trials[:2]:
        r = run_trial(t, env, DigestOracle(noise_std=0.6), adapter)
        assert outcome(r) == runs[0][t.key]
    # negative control: the same trial with another noise seed, or another scene seed, is seen
    t = trials[0]
    for seeds in (
        dataclasses.replace(t.seeds, noise=t.seeds.noise + 1),
        dataclasses.replace(t.seeds, scene=t.seeds.scene + 1),
    ):
        wrong = dataclasses.replace(t, seeds=seeds)
        r = run_trial(wrong, env, DigestOracle(noise_std=0.6), adapter)
        assert r.metrics["trajectory"] != runs[0][t.key][-1]
    env.close()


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
    policy = DigestOracle(noise_std=0.6)
    envs: dict = {}
    cached = []
    for t in [*trials, trials[0]]:  # the first task again, after it was evicted
        r = run_cached(t, suite, envs, policy, "metaworld")
        cached.append(outcome(r))
        assert len(envs) <= MAX_CACHED_ENVS
    assert [key[0] for key in envs] == [*tasks[-(MAX_CACHED_ENVS - 1) :], tasks[0]]
    for t, got in zip([*trials, trials[0]], cached, strict=True):
        r = run_trial(t, suite.make_env(t.key.task, {}), DigestOracle(noise_std=0.6), "metaworld")
        assert outcome(r) == got, t.key
