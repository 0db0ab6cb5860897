"""The RoboCasa adapter against RoboCasa's own API, for both RoboCasa generations.

Contract (facts in tests/data/robocasa_contract.json, read from RoboCasa's public git history
at the commits recorded there; no RoboCasa code is in this repository):

- the keyword arguments the adapter gives ``robosuite.make`` (``make_kwargs`` plus the
  ``controller_configs`` added in ``_scene_env``) are ones a RoboCasa pick-and-place env accepts
  (``Kitchen.__init__`` and the task's own parameters) and ones RoboCasa's ``create_env`` passes;
- the ``obj_instance_split`` it passes is one the generation's object sampler accepts, by default
  the held-out split ("B" on v0.x, "target" on v1.x); a scenario's explicit value is checked;
- every task of scenarios/robocasa.toml resolves to a registered pick-and-place task of both
  generations.

The ``test_against_robocasa_tree`` cases re-derive each fact from a real RoboCasa tree when one is
importable (installed, or a source checkout at ``$ROBOCASA_SRC``): its ``create_env`` signature
(and the kwargs it gives ``robosuite.make``), its registry after ``import robocasa``, its object
sampler called with the adapter's split up to where the missing kitchen assets stop it, and
``robosuite.make`` with the adapter's kwargs. Without a tree (CI: RoboCasa is not on PyPI) the
cases are reported as skipped (the adapter is still checked against the recorded facts by the
tests above, and `test_the_recorded_facts_name_their_sources` checks that every recorded fact
names the release commit it was read at).
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import json
import os
import re
import sys
import traceback
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import load_scenario
from evalharness.suites import robocasa as rc

CONTRACT = json.loads((Path(__file__).parent / "data" / "robocasa_contract.json").read_text())
GENERATIONS = {"v0": 0, "v1": 1}
SHA = re.compile(r"^[0-9a-f]{40}$")
RELEASE = re.compile(r"^\d+\.\d+\.\d+$")
SCENE = (6, 9)


def facts(gen: str) -> dict[str, Any]:
    return CONTRACT["generations"][gen]


def adapter_kwargs(env_name: str, generation: int) -> dict[str, Any]:
    """What the adapter passes to ``robosuite.make`` for the study's scenario: make_kwargs plus
    the controller_configs that ``_scene_env`` adds (its value needs robosuite; the name is
    what is checked here)."""
    options = load_scenario("robocasa").options
    return {**rc.make_kwargs(env_name, SCENE, options, generation), "controller_configs": {}}


def registry(gen: str) -> list[str]:
    return list(facts(gen)["pick_and_place_tasks"]["names"])


# --- (a) the adapter against the recorded contract (always run) ---------------------------------


@pytest.mark.parametrize("gen", sorted(GENERATIONS))
def test_kwargs_are_accepted_by_the_recorded_kitchen_env(gen):
    f = facts(gen)
    kitchen = set(f["kitchen_init"]["params"])
    assert not f["kitchen_init"]["var_keyword"]  # so an unknown name is a TypeError, not ignored
    task_params = f["task_params"]["params"]
    base = facts(gen)["pick_and_place_tasks"]["base"]
    for task in load_scenario("robocasa").task_names:
        env_name = rc.resolve_task(task, registry(gen))
        kwargs = adapter_kwargs(env_name, GENERATIONS[gen])
        accepted = kitchen | set(task_params[base]) | set(task_params[env_name])
        passed = set(kwargs) - {"env_name"}  # robosuite.make's own first argument
        assert passed <= accepted, f"{gen} {env_name}: not accepted: {sorted(passed - accepted)}"
        # and nothing that RoboCasa's own create_env does not pass to robosuite.make
        assert set(kwargs) <= set(f["create_env"]["robosuite_make_kwargs"])


@pytest.mark.parametrize("gen", sorted(GENERATIONS))
def test_default_split_is_the_recorded_held_out_split(gen):
    split = facts(gen)["obj_instance_split"]
    assert rc.HELD_OUT_SPLIT[GENERATIONS[gen]] == split["held_out"]
    assert tuple(split["accepted"]) == rc.SPLITS[GENERATIONS[gen]]
    kwargs = rc.make_kwargs(
        registry(gen)[0], SCENE, load_scenario("robocasa").options, GENERATIONS[gen]
    )
    assert kwargs["obj_instance_split"] == split["held_out"]
    assert kwargs["obj_instance_split"] in split["accepted"]


def test_scenario_pins_no_version_specific_split():
    options = load_scenario("robocasa").options
    for gen, generation in GENERATIONS.items():
        value = rc.make_kwargs("X", SCENE, options, generation)["obj_instance_split"]
        assert value == facts(gen)["obj_instance_split"]["held_out"]


@pytest.mark.parametrize("gen", sorted(GENERATIONS))
def test_explicit_split_is_checked_against_the_generation(gen):
    generation = GENERATIONS[gen]
    accepted = facts(gen)["obj_instance_split"]["accepted"]
    other = facts("v1" if gen == "v0" else "v0")["obj_instance_split"]["accepted"]
    for value in accepted:
        kwargs = rc.make_kwargs("X", SCENE, {"obj_instance_split": value}, generation)
        assert kwargs["obj_instance_split"] == value
    for value in [*other, "train", "test", 2, ""]:
        with pytest.raises(EvalHarnessError, match="obj_instance_split") as err:
            rc.make_kwargs("X", SCENE, {"obj_instance_split": value}, generation)
        assert "\n" not in str(err.value)
    with pytest.raises(
        EvalHarnessError, match=r"RoboCasa 1\.0\.1 \(v1\.x\).*counterpart is 'target'"
    ):
        rc.object_split({"obj_instance_split": "B"}, 1, "1.0.1")


def test_generation_is_read_from_the_registry_then_the_version():
    for gen, generation in GENERATIONS.items():
        assert rc.detect_generation([*registry(gen), "Lift", "PickPlace"], "9.9.9") == generation
    for release in CONTRACT["releases"]:  # no pick-and-place names registered: the version decides
        assert (
            rc.detect_generation(["Lift"], release["version"]) == GENERATIONS[release["generation"]]
        )
    # v0.1 before 2024-09 said __version__ = "1.4.1": the registry wins over the number
    assert rc.detect_generation(registry("v0"), "1.4.1") == 0
    with pytest.raises(EvalHarnessError, match="cannot tell which RoboCasa"):
        rc.detect_generation(["Lift"], "unknown")


@pytest.mark.parametrize("gen", sorted(GENERATIONS))
def test_scenario_tasks_resolve_in_the_recorded_registry(gen):
    names = registry(gen)
    resolved = [rc.resolve_task(task, names) for task in load_scenario("robocasa").task_names]
    assert len(set(resolved)) == 8 and set(resolved) <= set(names)
    spelled = rc.V1_NAMES if gen == "v1" else rc.V0_NAMES
    assert set(resolved) == set(spelled.values())


def test_versions_record_the_robocasa_version_and_split(monkeypatch):
    pytest.importorskip("robosuite")
    from robosuite.environments.base import REGISTERED_ENVS

    fake = ModuleType("robocasa")
    fake.__version__ = "1.0.1"
    monkeypatch.setitem(sys.modules, "robocasa", fake)
    for name in registry("v1"):
        monkeypatch.setitem(REGISTERED_ENVS, name, object)
    versions = rc.RoboCasaSuite().versions()
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in versions.items())
    assert versions["robocasa_split"] == "target"
    assert versions["robocasa"] in ("1.0.1", rc.package_version("robocasa"))


def test_robocasa_version_asserts_become_one_line(tmp_path, monkeypatch):
    # RoboCasa asserts exact mujoco/numpy versions at import; a stand-in package that does too
    (tmp_path / "robocasa").mkdir()
    (tmp_path / "robocasa" / "__init__.py").write_text(
        'assert False, "MuJoCo version must be 3.3.1.\\nPlease run pip install mujoco==3.3.1"\n'
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "robocasa", raising=False)
    with pytest.raises(EvalHarnessError, match="refuses to import here: MuJoCo version") as err:
        rc.RoboCasaSuite()
    assert "\n" not in str(err.value)


# --- (b) the contract against a real RoboCasa tree ----------------------------------------------


@pytest.fixture(scope="module")
def robocasa_tree() -> ModuleType | None:
    """RoboCasa itself when a tree is importable (installed, or at $ROBOCASA_SRC), else None.
    A tree that is there but does not import fails the tests (that is a finding, not a skip)."""
    src = os.environ.get("ROBOCASA_SRC")
    if src:
        sys.path.insert(0, str(Path(src).resolve()))
    elif importlib.util.find_spec("robocasa") is None:
        warnings.warn(
            "no RoboCasa tree: the checks against RoboCasa's code are skipped"
            " (set ROBOCASA_SRC to a RoboCasa checkout to run them)",
            stacklevel=1,
        )
        return None
    return importlib.import_module("robocasa")


def _provenance_is_well_formed(fact: str) -> None:
    """Without a tree: every release and recorded fact names a commit and a source file."""
    source = CONTRACT["source"]
    assert SHA.match(source["snapshot"]["commit"])
    assert all(SHA.match(c) for c in source["tags"].values())
    releases = {r["version"]: r for r in CONTRACT["releases"]}
    for r in releases.values():
        assert RELEASE.match(r["version"]) and SHA.match(r["commit"]), r
        assert r["generation"] in GENERATIONS and r["where"]
    assert source["snapshot"]["commit"] in {r["commit"] for r in releases.values()}
    for gen in GENERATIONS:
        recorded = facts(gen)["recorded_from"]
        assert releases[recorded["version"]]["commit"] == recorded["commit"]
        assert releases[recorded["version"]]["generation"] == gen
        if fact in facts(gen):
            assert re.match(r"^robocasa/[\w/]+\.py\b", facts(gen)[fact]["where"])
    for step in CONTRACT["split_history"]:
        assert SHA.match(step["commit"]) and step["accepted"]


def _generation(robocasa: ModuleType) -> tuple[str, int, str]:
    from robosuite.environments.base import REGISTERED_ENVS

    version = rc.installed_version(robocasa)
    generation = rc.detect_generation(list(REGISTERED_ENVS), version)
    return ("v0", "v1")[generation], generation, version


def _accepted_kwargs(cls: type) -> set[str]:
    """The keyword arguments ``cls(**kw)`` accepts: the named parameters of each ``__init__`` up
    the MRO, as long as the one below passes ``**kwargs`` on."""
    names: set[str] = set()
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        params = inspect.signature(init).parameters.values()
        names |= {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return names - {"self"}


def _check_version(robocasa: ModuleType) -> None:
    gen, _, version = _generation(robocasa)
    releases = {r["version"]: r for r in CONTRACT["releases"]}
    assert version in releases, (
        f"RoboCasa {version} is not recorded in tests/data/robocasa_contract.json: re-read its"
        " facts from its source and record them"
    )
    assert releases[version]["generation"] == gen
    assert rc.RoboCasaSuite().versions()["robocasa"] == version
    assert (
        rc.RoboCasaSuite().versions()["robocasa_split"]
        == facts(gen)["obj_instance_split"]["held_out"]
    )


def _check_create_env(robocasa: ModuleType, monkeypatch: pytest.MonkeyPatch) -> None:
    import robosuite
    from robocasa.utils.env_utils import create_env

    gen, generation, _ = _generation(robocasa)
    recorded = facts(gen)["create_env"]
    params = inspect.signature(create_env).parameters.values()
    assert [p.name for p in params if p.kind is not p.VAR_KEYWORD] == recorded["params"]
    assert any(p.kind is p.VAR_KEYWORD for p in params) == recorded["var_keyword"]
    # what create_env itself hands robosuite.make (captured, no env is built)
    captured: dict[str, Any] = {}
    monkeypatch.setattr(robosuite, "make", lambda **kw: captured.update(kw))
    env_name = registry(gen)[0]
    create_env(env_name, obj_instance_split=rc.HELD_OUT_SPLIT[generation])
    assert sorted(captured) == sorted(recorded["robosuite_make_kwargs"])
    assert set(adapter_kwargs(env_name, generation)) <= set(captured)
    assert captured["obj_instance_split"] == rc.HELD_OUT_SPLIT[generation]
    if "split" in recorded["params"]:  # v1.x: its own "held-out" benchmark split
        captured.clear()
        create_env(env_name, split="target")
        assert captured["obj_instance_split"] == facts(gen)["obj_instance_split"]["held_out"]


def _check_kitchen_kwargs(robocasa: ModuleType) -> None:
    from robocasa.environments.kitchen.kitchen import Kitchen
    from robosuite.environments.base import REGISTERED_ENVS

    gen, generation, _ = _generation(robocasa)
    kitchen = facts(gen)["kitchen_init"]
    assert _accepted_kwargs(Kitchen) == set(kitchen["params"])
    for task in load_scenario("robocasa").task_names:
        env_name = rc.resolve_task(task, list(REGISTERED_ENVS))
        accepted = _accepted_kwargs(REGISTERED_ENVS[env_name])
        task_params = facts(gen)["task_params"]["params"]
        base = facts(gen)["pick_and_place_tasks"]["base"]
        assert accepted == set(kitchen["params"]) | set(task_params[base]) | set(
            task_params[env_name]
        ), env_name
        passed = set(adapter_kwargs(env_name, generation)) - {"env_name"}
        assert passed <= accepted, sorted(passed - accepted)


def _check_registry(robocasa: ModuleType) -> None:
    from robosuite.environments.base import REGISTERED_ENVS

    gen, _, _ = _generation(robocasa)
    recorded = facts(gen)["pick_and_place_tasks"]
    module = importlib.import_module(recorded["module"])
    base = getattr(module, recorded["base"])
    real = sorted(
        name
        for name, cls in vars(module).items()
        if isinstance(cls, type) and issubclass(cls, base) and cls is not base
        if REGISTERED_ENVS.get(name) is cls
    )
    assert real == recorded["names"]
    for task in load_scenario("robocasa").task_names:
        assert rc.resolve_task(task, list(REGISTERED_ENVS)) in real


def _check_object_split(robocasa: ModuleType, monkeypatch: pytest.MonkeyPatch) -> None:
    from robocasa.models.objects import kitchen_object_utils as objects

    gen, generation, _ = _generation(robocasa)
    recorded = facts(gen)["obj_instance_split"]
    split = rc.make_kwargs("X", SCENE, load_scenario("robocasa").options, generation)[
        "obj_instance_split"
    ]

    # 1. The real sampler with the real (asset-less or not) registry, up to where assets stop it.
    where = rc._missing_assets(robocasa)
    try:
        _, info = objects.sample_kitchen_object(
            groups="all", graspable=True, rng=np.random.default_rng(0), split=split
        )
    except ValueError as exc:
        assert where is not None, f"assets present, yet the sampler refused {split!r}: {exc!r}"
        last = traceback.extract_tb(exc.__traceback__)[-1]
        # it got past the split branch: the failure is the empty choice (no model files)
        assert not last.filename.endswith("kitchen_object_utils.py"), (last, repr(exc))
    else:
        assert where is None and info["split"] == split

    # 2. Which values the sampler accepts, and that the held-out one takes the tail: one category
    #    given ten placeholder model paths (the helper only picks a path, it does not open it).
    cat = objects.OBJ_CATEGORIES["apple"]["objaverse"]
    paths = [f"/nonexistent/apple_{i}/model.xml" for i in range(10)]
    monkeypatch.setattr(cat, "mjcf_paths", paths)

    def sample(value: str | None) -> set[str]:
        picked = set()
        for seed in range(40):
            _, info = objects.sample_kitchen_object_helper(
                groups="apple",
                obj_registries=("objaverse",),
                split=value,
                rng=np.random.default_rng(seed),
            )
            picked.add(info["mjcf_path"])
        return picked

    candidates = ["A", "B", "pretrain", "target", "train", "test", "all"]
    accepted = []
    for value in candidates:
        try:
            sample(value)
        except ValueError:
            continue
        accepted.append(value)
    assert accepted == recorded["accepted"] == list(rc.SPLITS[generation])
    assert sample(recorded["held_out"]) <= set(paths[5:])  # the held-out instances
    assert sample(split) <= set(paths[5:])
    training = next(v for v in recorded["accepted"] if v != recorded["held_out"])
    assert sample(training) <= set(paths[:5])
    assert sample(None) - set(paths[:5]) and sample(None) - set(paths[5:])


def _check_robosuite_make(robocasa: ModuleType) -> None:
    """``robosuite.make`` with the adapter's kwargs gets through RoboCasa's constructors to the
    first thing missing here (robosuite APIs, then kitchen assets), and the adapter says which."""
    import robosuite
    from robosuite.controllers import load_composite_controller_config
    from robosuite.environments.base import REGISTERED_ENVS

    _, generation, version = _generation(robocasa)
    task = load_scenario("robocasa").task_names[0]
    env_name = rc.resolve_task(task, list(REGISTERED_ENVS))
    options = {**load_scenario("robocasa").options, "camera_obs": False}
    kwargs = rc.make_kwargs(env_name, SCENE, options, generation)
    kwargs["controller_configs"] = load_composite_controller_config(
        controller=None, robot=kwargs["robots"]
    )
    missing = rc.missing_robosuite_apis() if generation >= 1 else []
    try:
        env = robosuite.make(**kwargs)
    except TypeError as exc:  # raised below Kitchen.__init__, which took every adapter kwarg
        assert missing, f"robosuite.make refused the adapter's kwargs: {exc}"
        assert not any(f"'{name}'" in str(exc) for name in kwargs), exc
        assert any(m.split("(")[1].rstrip("=)") in str(exc) for m in missing), (missing, exc)
        with pytest.raises(EvalHarnessError, match="needs robosuite from its master branch") as e:
            rc.RoboCasaTaskEnv(task, options)
        assert "\n" not in str(e.value) and version in str(e.value)
    except (FileNotFoundError, ValueError) as exc:  # a missing fixture, or no object models
        if isinstance(exc, FileNotFoundError):
            assets = os.path.join(os.path.dirname(str(robocasa.__file__)), "models", "assets")
            assert str(exc.filename).startswith(assets), exc
        else:  # the object sampler, past its split check, found nothing to sample
            frames = traceback.extract_tb(exc.__traceback__)
            assert any(f.name == "sample_kitchen_object_helper" for f in frames), exc
            assert not frames[-1].filename.endswith("kitchen_object_utils.py"), exc
            assert rc._missing_assets(robocasa) is not None
        with pytest.raises(EvalHarnessError, match="kitchen assets are missing") as e:
            rc.RoboCasaTaskEnv(task, options)
        assert "\n" not in str(e.value)
    else:
        assert not missing
        env.close()


CHECKS = {
    "version": lambda tree, mp: _check_version(tree),
    "create_env": _check_create_env,
    "kitchen_init": lambda tree, mp: _check_kitchen_kwargs(tree),
    "pick_and_place_tasks": lambda tree, mp: _check_registry(tree),
    "obj_instance_split": _check_object_split,
    "robosuite_make": lambda tree, mp: _check_robosuite_make(tree),
}


@pytest.mark.parametrize("fact", list(CHECKS))
def test_the_recorded_facts_name_their_sources(fact):
    _provenance_is_well_formed(fact)


@pytest.mark.parametrize("fact", list(CHECKS))
def test_against_robocasa_tree(fact, robocasa_tree, monkeypatch):
    if robocasa_tree is None:  # said, not passed: CI has no RoboCasa (it is not on PyPI)
        pytest.skip("no RoboCasa tree here: set ROBOCASA_SRC to a RoboCasa checkout")
    CHECKS[fact](robocasa_tree, monkeypatch)
