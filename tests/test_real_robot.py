"""Real-robot evaluations (`evalharness record`): the counterbalanced schedule, the operator
session driven through a real pty (pexpect) with an undo, a note, an invalid trial and a resume
after kill -9, the CSV import with its validation, and the per-stage paired tests of `compare`
on outcomes built to have the study's G1 stage rates."""

from __future__ import annotations

import json
import signal
import sys
from collections import Counter
from pathlib import Path

import pexpect
import pytest
from conftest import ROOT, run_cli

from evalharness.manual import scene_of, schedule
from evalharness.record.reader import read_run
from evalharness.scenarios import key_string, load_scenario, parse_scenario

G1 = ROOT / "examples" / "real-robot" / "g1-pick-place.toml"
SMALL = """
name = "bench"
adapter = "manual"
seed = 3
episodes = {episodes}
trials = {trials}
horizon = 30
[options]
robot = "arm-1"
grid = {{ side = ["left", "right"], height_cm = [5, 10, 15] }}
[[tasks]]
name = "cup"
instruction = "put the cup on the plate"
"""


def small(tmp_path: Path, episodes: int = 2, trials: int = 1) -> Path:
    path = tmp_path / "bench.toml"
    path.write_text(SMALL.format(episodes=episodes, trials=trials))
    return path


@pytest.mark.parametrize("policies", [("a", "b"), ("a", "b", "c")])
@pytest.mark.parametrize("blocks", [90, 7, 1])
def test_every_policy_takes_every_position_equally_often(tmp_path, policies, blocks):
    text = SMALL.format(episodes=blocks, trials=1).replace("grid = {", "# grid = {")
    scenario = parse_scenario(text, "s.toml")
    slots = schedule(scenario, policies)
    n = len(policies)
    assert len(slots) == blocks * n
    for start in range(0, len(slots), n):  # each block: one trial, every policy once
        block = slots[start : start + n]
        assert len({s.key for s in block}) == 1 and {s.policy for s in block} == set(policies)
        assert [s.position for s in block] == list(range(n))
    counts = Counter((s.policy, s.position) for s in slots)
    values = [counts[(p, k)] for p in policies for k in range(n)]
    assert max(values) - min(values) <= 1  # exactly equal when blocks is a multiple of n
    if blocks % n == 0:
        assert len(set(values)) == 1
    if blocks >= 2 * n:  # randomized: not one fixed order
        assert len({tuple(s.policy for s in slots[i : i + n]) for i in range(0, len(slots), n)}) > 1
    assert schedule(scenario, policies) == slots  # from the seed alone


def test_the_study_sized_schedule_is_balanced_and_seeded():
    scenario = load_scenario(str(G1))
    slots = schedule(scenario, ("gr00t", "early_fusion"))
    first = Counter(s.policy for s in slots if s.position == 0)
    assert first == {"gr00t": 45, "early_fusion": 45}
    other = parse_scenario(G1.read_text().replace("seed = 42", "seed = 43"), "g.toml")
    assert [s.policy for s in schedule(other, ("gr00t", "early_fusion"))] != [
        s.policy for s in slots
    ]


def test_grid_scenes_come_from_the_scene_seed(tmp_path):
    scenario = load_scenario(str(small(tmp_path, episodes=6, trials=2)))
    trials = scenario.trials()
    scenes = {}
    for t in trials:
        scene = scene_of(t)
        assert set(scene) == {"side", "height_cm"}
        assert scenes.setdefault(t.key.episode, scene) == scene  # every trial: its episode's
    assert len({json.dumps(s, sort_keys=True) for s in scenes.values()}) > 1


def spawn(scenario: Path, out: Path) -> pexpect.spawn:
    child = pexpect.spawn(
        sys.executable,
        [
            "-m",
            "evalharness",
            "record",
            str(scenario),
            "--policies",
            "a,b",
            "--out-dir",
            str(out),
            "--operator",
            "tester",
        ],
        encoding="utf-8",
        timeout=60,
        dimensions=(40, 200),
    )
    return child


def next_trial(child: pexpect.spawn) -> tuple[int, str, str]:
    child.expect(r"\[(\d+)/4\] RUN POLICY (\w+) on trial (\S+)")
    return int(child.match.group(1)), child.match.group(2), child.match.group(3)


def test_an_operator_session_with_undo_invalid_and_resume_after_kill(tmp_path):
    scenario = small(tmp_path)
    out = tmp_path / "rec"
    child = spawn(scenario, out)
    child.expect("SCENE  task cup, episode 0")
    entered = {}
    number, policy1, key1 = next_trial(child)
    assert number == 1
    child.send("4")
    child.expect("success\\? y/n")
    child.send("y")
    child.expect("recorded: .*success")
    entered[(policy1, key1)] = ("ok", ["approach", "grasp", "lift", "place"], True)

    number, policy2, key2 = next_trial(child)
    assert number == 2 and key2 == key1 and policy2 != policy1  # the block's other policy
    child.send("p")  # a break: nothing is recorded while paused
    child.expect("paused: press any key to resume")
    child.send(" ")
    child.expect(f"resumed: RUN POLICY {policy2} on trial {key2}")
    child.send("1")
    child.expect("recorded: .*approach; failure")
    number, policy3, key3 = next_trial(child)
    assert number == 3
    child.send("u")  # the last entry was wrong
    child.expect(f"undone: {policy2} {key2}")
    number, again, key = next_trial(child)
    assert (number, again, key) == (2, policy2, key2)
    child.send("n")
    child.expect("note")
    child.sendline("gripper slipped")
    child.send("3")
    child.expect("recorded: .*approach, grasp, lift; failure")
    entered[(policy2, key2)] = ("ok", ["approach", "grasp", "lift"], False)

    number, policy3, key3 = next_trial(child)
    assert number == 3
    child.send("x")
    child.expect("robot fault")
    child.send("r")
    child.expect("reason")
    child.sendline("e-stop pressed")
    child.expect("run this trial again now")
    child.send("n")
    entered[(policy3, key3)] = ("error", [], False)
    number, policy4, key4 = next_trial(child)
    assert number == 4
    child.kill(signal.SIGKILL)  # the operator's laptop dies
    child.wait()

    child = spawn(scenario, out)  # the next day: the same command resumes
    child.expect("SCENE  task cup, episode 1")
    assert next_trial(child) == (4, policy4, key4)
    child.send("0")
    child.expect("all 4 trials recorded")
    child.expect(pexpect.EOF)
    child.wait()
    assert child.exitstatus == 0
    entered[(policy4, key4)] = ("ok", [], False)

    for policy in ("a", "b"):
        run = read_run(out / f"{policy}.mcap")
        assert run.complete and len(run.trials) == 2
        for _, row in run.trials.iterrows():
            status, reached, success = entered[(policy, row["key"])]
            assert row["status"] == status and bool(row["success"]) == success
            if status == "ok":
                got = [s for s in ("approach", "grasp", "lift", "place") if row[f"stage.{s}"]]
                assert got == reached
            else:
                assert row["error"] == "invalid trial (robot fault): e-stop pressed"
        manual = run.info["manual"]
        assert [s["operator"] for s in manual["sessions"]] == ["tester", "tester"]
        assert manual["robot"] == "arm-1" and len(manual["schedule"]) == 2
    notes = read_run(out / f"{policy2}.mcap").info["manual"]["notes"]
    assert notes == {key2: "gripper slipped"}
    events = [
        json.loads(line)["event"] for line in (out / "session.jsonl").read_text().splitlines()
    ]
    assert events.count("session") == 2 and "pause" in events and "resume" in events
    proc = run_cli(
        "compare",
        str(out / "a.mcap"),
        str(out / "b.mcap"),
        "--errors",
        "exclude",
        "--format",
        "json",
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["comparisons"][0]["paired"] == 1  # the invalid pair excluded


def g1_csv(path: Path) -> None:
    """Outcomes with the study's G1 rates (GR00T-N1.5 vs Early Fusion, 90 paired trials):
    GR00T approach 52, grasp 27, lift 23, place 20, success 20; Early Fusion approach 76,
    grasp 46, lift 41, place 27, success 25 (two placements not counted as successes), paired
    so that 16 trials succeed with GR00T only and 21 with Early Fusion only."""
    keys = [key_string(t.key) for t in load_scenario(str(G1)).trials()]
    assert len(keys) == 90
    stages = ["approach", "grasp", "lift", "place"]

    def levels(spec: list[tuple[int, int]]) -> list[int]:
        return [level for level, count in spec for _ in range(count)]

    g_success = set(range(0, 20))
    e_success = set(range(16, 41))
    g_rest = levels([(3, 3), (2, 4), (1, 25), (0, 38)])  # the 70 trials without success
    e_rest = levels([(4, 2), (3, 14), (2, 5), (1, 30), (0, 14)])  # the 65 without
    lines = ["policy,task,episode,trial,stages,success,status,note"]
    for policy, successes, rest in (
        ("gr00t", g_success, g_rest),
        ("early_fusion", e_success, e_rest),
    ):
        rest_iter = iter(rest)
        for i, key in enumerate(keys):
            level = 4 if i in successes else next(rest_iter)
            _, task, episode, trial = key.split("/")
            lines.append(
                f"{policy},{task},{episode},{trial},{';'.join(stages[:level])},"
                f"{int(i in successes)},ok,"
            )
    path.write_text("\n".join(lines) + "\n")


def test_import_reproduces_the_study_g1_stage_table_with_p_values(tmp_path):
    outcomes = tmp_path / "g1.csv"
    g1_csv(outcomes)
    out = tmp_path / "g1"
    proc = run_cli("record", "import", str(outcomes), "--suite", str(G1), "--out-dir", str(out))
    assert proc.returncode == 0, proc.stderr
    proc = run_cli(
        "compare", str(out / "gr00t.mcap"), str(out / "early_fusion.mcap"), "--format", "json"
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    rows = {s["run"]: s for s in report["stages"]}
    pct = {run: [round(100 * v, 2) for v in s["conditional"].values()] for run, s in rows.items()}
    assert pct["gr00t"] == [57.78, 51.92, 85.19, 86.96, 100.0]
    assert pct["early_fusion"] == [84.44, 60.53, 89.13, 65.85, 92.59]
    assert round(100 * rows["gr00t"]["overall"], 2) == 22.22
    assert round(100 * rows["early_fusion"]["success"], 2) == 27.78
    test = report["stage_tests"][0]
    reached = {r["stage"]: r for r in test["reached"]}
    assert reached["approach"]["p_value"] < 0.001  # the study: p < 0.001
    # overall 27.78 % vs 22.22 %: b = 16, c = 21, Yates (b + c >= 25): the study's p = 0.511
    assert (reached["success"]["b"], reached["success"]["c"]) == (16, 21)
    assert reached["success"]["method"] == "yates"
    assert round(reached["success"]["p_value"], 3) == 0.511
    # the conditional chain is tested on the pairs where both reached the previous stage
    chain = {r["stage"]: r for r in test["chain"]}
    assert chain["approach"]["pairs"] == 90 and chain["grasp"]["pairs"] <= 52
    text = run_cli("compare", str(out / "gr00t.mcap"), str(out / "early_fusion.mcap")).stdout
    assert "stage tests: early_fusion vs baseline (n = 90 paired trials)" in text
    assert "chain: pairs" in text and "success (overall)" in text


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda rows: rows.__setitem__(1, rows[1].replace("gr00t,", "groot,", 1)),
            ":2: unknown policy 'groot'",
        ),
        (
            lambda rows: rows.__setitem__(3, rows[3].replace(",bottle,", ",cup,", 1)),
            ":4: unknown task 'cup'",
        ),
        (
            lambda rows: rows.__setitem__(2, rows[2].replace(",bottle,0,1,", ",bottle,9,1,", 1)),
            ":3: trial g1-pick-place/bottle/9/1 is not in",
        ),
        (
            lambda rows: rows.__setitem__(2, rows[1]),
            ":3: duplicate: gr00t g1-pick-place/bottle/0/0 is also on line 2",
        ),
        (lambda rows: rows.pop(5), "1 planned trial(s) missing"),
        (
            lambda rows: rows.__setitem__(
                1, rows[1].replace("approach;grasp;lift;place", "approach;lift", 1)
            ),
            ":2: stage 'lift' reached after 'grasp' was not",
        ),
        (
            lambda rows: rows.__setitem__(1, rows[1].replace(",1,ok,", ",maybe,ok,", 1)),
            ":2: success must be",
        ),
        (
            lambda rows: rows.__setitem__(
                1, rows[1].replace("approach;grasp;lift;place,1", "approach,1", 1)
            ),
            ":2: success without stage 'grasp'",
        ),
        (
            lambda rows: rows.__setitem__(0, rows[0].replace(",note", "", 1)),
            "missing column(s) note",
        ),
    ],
)
def test_import_refuses_bad_lines_and_writes_nothing(tmp_path, edit, message):
    outcomes = tmp_path / "g1.csv"
    g1_csv(outcomes)
    rows = outcomes.read_text().splitlines()
    edit(rows)
    outcomes.write_text("\n".join(rows) + "\n")
    out = tmp_path / "g1"
    proc = run_cli("record", "import", str(outcomes), "--suite", str(G1), "--out-dir", str(out))
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


def test_what_record_cannot_do_is_refused(tmp_path):
    scenario = small(tmp_path)
    cases = [
        (
            ["record", str(scenario), "--policies", "a,b", "--out-dir", str(tmp_path / "o")],
            "not one",
        ),
        (
            ["record", str(scenario), "--policies", "a", "--out-dir", str(tmp_path / "o")],
            "at least two",
        ),
        (
            ["record", "smoke", "--policies", "a,b", "--out-dir", str(tmp_path / "o")],
            'adapter = "manual"',
        ),
        (["run", "--policy", "plugin:oracle", "--suite", str(scenario)], "evalharness record"),
    ]
    for args, message in cases:
        proc = run_cli(*args)  # stdin is not a terminal here
        assert proc.returncode == 2, (args, proc.stderr)
        assert message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "o").exists()


def test_the_journal_survives_a_torn_line_and_remembers_a_promised_rerun(tmp_path):
    from evalharness.manual import Journal

    path = tmp_path / "session.jsonl"
    journal = Journal(path)
    key = "bench/cup/0/0"
    journal.append({"event": "session", "policies": ["a", "b"]})
    invalid = {
        "event": "outcome",
        "key": key,
        "policy": "a",
        "status": "error",
        "stages": [],
        "success": False,
        "error": "invalid trial (robot fault)",
    }
    journal.append(invalid)
    journal.append({"event": "rerun", "key": key, "policy": "a"})
    with open(path, "a") as fh:
        fh.write('{"event": "outcome", "key": "ben')  # killed while writing: never acknowledged
    journal = Journal(path)
    assert [e["event"] for e in journal.events] == ["session", "outcome", "rerun"]
    assert journal.pending_reruns() == {(key, "a")}  # killed before the re-run: still to do
    journal.append({**invalid, "status": "ok", "error": None, "stages": ["approach"]})
    assert journal.pending_reruns() == set()
    journal.append({"event": "undo"})  # the re-run's entry was wrong: it is to do again
    assert journal.pending_reruns() == {(key, "a")}
    assert [e["event"] for e in Journal(path).events][-2:] == ["outcome", "undo"]  # no torn bytes


def test_import_reads_spreadsheet_csv_and_refuses_short_rows(tmp_path):
    outcomes = tmp_path / "g1.csv"
    g1_csv(outcomes)
    rows = outcomes.read_text().splitlines()
    rows[0] = ", ".join(rows[0].split(","))  # spaces after the commas of the header
    outcomes.write_text("\ufeff" + "\r\n".join([*rows[:3], "", *rows[3:]]) + "\r\n")  # BOM, CRLF
    out = tmp_path / "g1"
    proc = run_cli("record", "import", str(outcomes), "--suite", str(G1), "--out-dir", str(out))
    assert proc.returncode == 0, proc.stderr
    page = tmp_path / "g1.html"
    proc = run_cli(
        "report", str(out / "gr00t.mcap"), str(out / "early_fusion.mcap"), "-o", str(page)
    )
    assert proc.returncode == 0 and "real-robot trials cannot be replayed" in page.read_text()
    proc = run_cli("replay", str(out / "gr00t.mcap"), "--failures", "-o", str(tmp_path / "r.mcap"))
    assert proc.returncode == 2 and "holds real-robot trials" in proc.stderr, proc.stderr
    for bad, message in (
        ("gr00t,bottle,0", ":2: 8 columns expected"),
        ("gr00t,bottle,0,0,,,ok,", ":2: success must be"),
    ):
        rows = outcomes.read_text(encoding="utf-8-sig").splitlines()
        rows[1] = bad
        outcomes.write_text("\n".join(rows) + "\n")
        proc = run_cli(
            "record", "import", str(outcomes), "--suite", str(G1), "--out-dir", str(tmp_path / "x")
        )
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr and not (tmp_path / "x").exists()


def test_quit_saves_and_prints_the_resume_command(tmp_path):
    scenario = small(tmp_path)
    out = tmp_path / "rec"
    child = spawn(scenario, out)
    next_trial(child)
    child.send("2")
    child.expect("recorded: .*approach, grasp; failure")
    next_trial(child)
    child.send("q")
    child.expect(r"stopped: 1 of 4 recorded; to resume: evalharness record")
    child.expect(pexpect.EOF)
    child.wait()
    assert child.exitstatus == 0
    frames = [read_run(out / f"{p}.mcap").trials for p in ("a", "b")]
    assert sum(len(f) for f in frames) == 1
    events = [
        json.loads(line)["event"] for line in (out / "session.jsonl").read_text().splitlines()
    ]
    assert events[-1] == "stop"


def test_import_reports_every_bad_line_in_one_pass(tmp_path):
    """An operator's CSV with three mistakes: every one is named with its line, then nothing
    is written (the README: it checks every line before writing anything)."""
    outcomes = tmp_path / "g1.csv"
    g1_csv(outcomes)
    rows = outcomes.read_text().splitlines()
    rows[1] = rows[1].replace(",1,ok,", ",maybe,ok,", 1)
    rows[3] = rows[3].replace("gr00t", "gr000t", 1)
    rows[6] = rows[6].replace(",ok,", ",oops,", 1)
    outcomes.write_text("\n".join(rows) + "\n")
    out = tmp_path / "g1"
    proc = run_cli("record", "import", str(outcomes), "--suite", str(G1), "--out-dir", str(out))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert [line.split(": ", 1)[0].rsplit(":", 1)[1] for line in lines[:3]] == ["2", "4", "7"]
    assert "success must be" in lines[0] and "unknown policy 'gr000t'" in lines[1]
    assert "status must be ok or invalid" in lines[2]
    assert lines[3] == f"error: {outcomes}: 3 bad lines (listed above); nothing was written"
    assert len(lines) == 4 and "Traceback" not in proc.stderr
    assert not out.exists()
