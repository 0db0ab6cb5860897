"""robosuite runs for real; RoboCasa's adapter logic is tested without RoboCasa."""

import json

import pytest

from evalharness.errors import EvalHarnessError
from evalharness.record.reader import read_run
from evalharness.scenarios import load_scenario
from evalharness.suites import robocasa


def test_oracle_solves_lift_stack_and_pickplacecan(tmp_path, cli):
    out = tmp_path / "rs.mcap"
    proc = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--suite",
        "robosuite",
        "--tasks",
        "Lift,Stack,PickPlaceCan",
        "--episodes",
        "2",
        "--trials",
        "1",
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    frame = read_run(out).trials
    assert len(frame) == 6 and frame["success"].all()
    for stage in ("stage.approach", "stage.grasped"):
        assert frame[stage].all()
    assert frame.loc[frame["task"] != "Lift", "stage.lifted"].all()
    assert read_run(out).info["versions"]["robosuite"] == "1.5.2"


def test_oracle_opens_the_door(tmp_path, cli):
    out = tmp_path / "door.mcap"
    proc = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--suite",
        "robosuite",
        "--tasks",
        "Door",
        "--episodes",
        "2",
        "--trials",
        "1",
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    frame = read_run(out).trials
    assert (frame["status"] == "ok").all() and frame["success"].any()
    assert frame.loc[frame["success"], "stage.approach"].all()


def test_robocasa_without_robocasa_is_one_clear_line(cli, tmp_path):
    proc = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--suite",
        "robocasa",
        "--out",
        str(tmp_path / "rc.mcap"),
    )
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert "needs 'robocasa', which is not installed" in line and "git clone" in line
    assert not (tmp_path / "rc.mcap").exists()


def test_robocasa_scenario_encodes_the_study_protocol():
    sc = load_scenario("robocasa")
    assert sc.task_names == [
        "PnPCabToCounter",
        "PnPCounterToCab",
        "PnPCounterToMicrowave",
        "PnPCounterToSink",
        "PnPCounterToStove",
        "PnPMicrowaveToCounter",
        "PnPSinkToCounter",
        "PnPStoveToCounter",
    ]
    assert sc.seed == 42 and sc.n_trials == 600
    assert {(t.episodes, t.trials) for t in sc.tasks} == {(5, 15)}
    assert [tuple(s) for s in sc.options["scenes"]] == list(robocasa.SCENES)
    assert tuple(sc.options["cameras"]) == robocasa.CAMERAS


def test_robocasa_task_names_resolve_across_versions():
    v1_registry = [*list(robocasa.V1_NAMES.values()), "Lift"]
    assert robocasa.resolve_task("PnPCounterToCab", v1_registry) == "PickPlaceCounterToCabinet"
    v0_registry = [*list(robocasa.V1_NAMES), "Lift"]
    assert robocasa.resolve_task("PickPlaceSinkToCounter", v0_registry) == "PnPSinkToCounter"
    assert robocasa.resolve_task("PnPSinkToCounter", v0_registry) == "PnPSinkToCounter"
    with pytest.raises(EvalHarnessError, match="not registered"):
        robocasa.resolve_task("PnPFridgeToMoon", v1_registry)


def test_robocasa_scenes_and_kwargs():
    assert [robocasa.scene_for(e) for e in range(5)] == [(1, 1), (2, 2), (4, 4), (6, 9), (7, 10)]
    with pytest.raises(EvalHarnessError, match="episode 5 has no scene"):
        robocasa.scene_for(5)
    options = dict(load_scenario("robocasa").options)
    kwargs = robocasa.make_kwargs("PickPlaceCounterToCabinet", (6, 9), options)
    assert kwargs["layout_and_style_ids"] == [[6, 9]]
    assert kwargs["camera_names"] == list(robocasa.CAMERAS)
    assert kwargs["obj_instance_split"] == "target" and kwargs["robots"] == "PandaOmron"
    v0 = robocasa.make_kwargs("PnPCounterToCab", (6, 9), options, generation=0)
    assert v0["obj_instance_split"] == "B"
    assert kwargs["use_camera_obs"] and kwargs["has_offscreen_renderer"]
    assert kwargs["ignore_done"] and not kwargs["has_renderer"]
    json.dumps(kwargs)  # plain data: recordable
    with pytest.raises(EvalHarnessError, match="unknown option"):
        robocasa.make_kwargs("X", (1, 1), {"camera": "left"})
