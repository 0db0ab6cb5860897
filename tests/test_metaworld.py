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
