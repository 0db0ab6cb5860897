import textwrap

import pytest

from evalharness.errors import EvalHarnessError
from evalharness.policies.loader import (
    build_policy,
    list_plugins,
    parse_policy_args,
    resolve_policy,
)
from evalharness.policies.oracle import OraclePolicy


def test_plugin_spec_resolves_builtin_and_third_party():
    assert resolve_policy("plugin:oracle") is OraclePolicy
    noise = resolve_policy("plugin:testplugin_noise")
    assert noise.__module__ == "evalharness_testplugin"


def test_module_and_file_specs(tmp_path):
    assert resolve_policy("evalharness.policies.oracle:OraclePolicy") is OraclePolicy
    path = tmp_path / "mine.py"
    path.write_text(
        textwrap.dedent("""
        class Mine:
            def __init__(self, checkpoint=None, gain=1.0):
                self.checkpoint, self.gain = checkpoint, gain
            def reset(self, ctx): pass
            def act(self, obs): return [0, 0, 0, 0]
            def close(self): pass
    """)
    )
    policy = build_policy(f"{path}:Mine", "ck.pt", {"gain": 2.5})
    assert (policy.checkpoint, policy.gain) == ("ck.pt", 2.5)


@pytest.mark.parametrize(
    "spec,message",
    [
        (
            "plugin:oracel",
            "unknown policy plugin 'oracel' (did you mean 'oracle'?); installed plugins:",
        ),
        ("plugin:testplugin_broken", "is broken: ImportError"),
        ("oracle", "bad policy spec 'oracle'"),
        ("no_such_module_xyz:Policy", "cannot import policy module 'no_such_module_xyz'"),
        ("evalharness.policies.oracle:Nope", "has no attribute 'Nope'"),
        ("missing/file.py:Policy", "policy file not found"),
    ],
)
def test_bad_specs(spec, message):
    with pytest.raises(EvalHarnessError) as info:
        resolve_policy(spec)
    assert message in str(info.value)


def test_unknown_plugin_lists_installed():
    with pytest.raises(EvalHarnessError) as info:
        resolve_policy("plugin:nope")
    for name in ("oracle", "random", "testplugin_noise"):
        assert name in str(info.value)


def test_file_plugin_that_raises_on_import(tmp_path):
    path = tmp_path / "bad.py"
    path.write_text("raise RuntimeError('kaboom at import')\n")
    with pytest.raises(EvalHarnessError, match="failed to import: RuntimeError: kaboom"):
        resolve_policy(f"{path}:Policy")


def test_bad_arguments():
    with pytest.raises(EvalHarnessError, match="rejected its arguments"):
        build_policy("plugin:oracle", None, {"noise_sd": 0.1})
    with pytest.raises(EvalHarnessError, match="noise_std must be a number >= 0"):
        build_policy("plugin:oracle", None, {"noise_std": -1})


def test_policy_args_are_typed():
    assert parse_policy_args(["a=1", "b=0.5", "c=true", 'd="x y"', "e=plain", "f=[1, 2]"]) == {
        "a": 1,
        "b": 0.5,
        "c": True,
        "d": "x y",
        "e": "plain",
        "f": [1, 2],
    }
    with pytest.raises(EvalHarnessError, match="expected key=value"):
        parse_policy_args(["novalue"])


def test_listing_reports_broken_without_raising():
    status = {p.name: p.status for p in list_plugins()}
    assert status["oracle"] == "ok" and status["testplugin_noise"] == "ok"
    assert status["testplugin_broken"] == "broken"
