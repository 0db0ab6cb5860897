import pytest

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import builtin_scenarios, load_scenario, parse_scenario

GOOD = """
name = "demo"
adapter = "metaworld"
seed = 3
episodes = 2
trials = 3
horizon = 50
[[tasks]]
name = "reach-v3"
[[tasks]]
name = "push-v3"
trials = 1
horizon = 80
"""


def test_parse_and_plan():
    sc = parse_scenario(GOOD)
    trials = sc.trials()
    assert sc.n_trials == len(trials) == 2 * 3 + 2 * 1
    assert [str(t.key) for t in trials[:4]] == [
        "demo/reach-v3/0/0",
        "demo/reach-v3/0/1",
        "demo/reach-v3/0/2",
        "demo/reach-v3/1/0",
    ]
    assert {t.horizon for t in trials if t.key.task == "push-v3"} == {80}


@pytest.mark.parametrize(
    "text,message",
    [
        (GOOD + "\nepisods = 3\n", "unknown key 'episods' (did you mean 'episodes'?)"),
        (GOOD.replace("trials = 1", "trails = 1"), "unknown key 'trails' (did you mean 'trials'?)"),
        (GOOD.replace("trials = 3", "trials = -1"), "trials must be >= 1, got -1"),
        (GOOD.replace("seed = 3", 'seed = "x"'), "seed must be an integer"),
        (GOOD + '[[tasks]]\nname = "reach-v3"\n', "duplicate task 'reach-v3'"),
        ("name = [", "malformed TOML"),
        (GOOD.replace('adapter = "metaworld"', ""), "missing required key(s): adapter"),
    ],
)
def test_bad_scenarios_are_refused(text, message):
    with pytest.raises(EvalHarnessError) as info:
        parse_scenario(text, "demo.toml")
    assert message in str(info.value)
    assert "\n" not in str(info.value).strip()


def test_narrowing_changes_the_manifest_and_is_recorded():
    sc = parse_scenario(GOOD)
    narrow = sc.narrow(tasks=["push-v3"], episodes=1, trials=2, seed=9)
    assert narrow.task_names == ["push-v3"] and narrow.n_trials == 2 and narrow.seed == 9
    assert narrow.overrides == {"tasks": ["push-v3"], "episodes": 1, "trials": 2, "seed": 9}
    assert narrow.manifest_digest != sc.manifest_digest
    assert (
        sc.narrow(tasks=["push-v3"]).manifest_digest == sc.narrow(tasks=["push-v3"]).manifest_digest
    )
    assert narrow.file_digest == sc.file_digest
    # a narrowed trial keeps the seeds it has in the full plan
    full = {t.key: t.seeds for t in sc.trials()}
    for t in sc.narrow(tasks=["push-v3"], episodes=1).trials():
        assert full[t.key] == t.seeds
    with pytest.raises(EvalHarnessError, match=r"unknown task 'pusj-v3'.*did you mean 'push-v3'"):
        sc.narrow(tasks=["pusj-v3"])
    with pytest.raises(EvalHarnessError, match="episodes must be >= 1"):
        sc.narrow(episodes=0)


def test_builtin_scenarios():
    shipped = builtin_scenarios()
    assert {"metaworld-mt10", "smoke"} <= set(shipped)
    mt10 = load_scenario("metaworld-mt10")
    assert mt10.task_names == [
        "reach-v3",
        "push-v3",
        "pick-place-v3",
        "door-open-v3",
        "drawer-open-v3",
        "drawer-close-v3",
        "button-press-topdown-v3",
        "peg-insert-side-v3",
        "window-open-v3",
        "window-close-v3",
    ]
    with pytest.raises(EvalHarnessError, match=r"unknown suite 'metaworld-mt1O'.*did you mean"):
        load_scenario("metaworld-mt1O")


def test_load_from_path(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(GOOD)
    assert load_scenario(str(path)).name == "demo"
    with pytest.raises(EvalHarnessError, match="scenario file not found"):
        load_scenario(str(tmp_path / "missing.toml"))
