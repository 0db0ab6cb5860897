"""`evalharness record`: real-robot trials, recorded by an operator in the terminal, or imported
from a CSV file (see evalharness.manual)."""

from __future__ import annotations

import csv
import io
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import click

from evalharness.cli import exit_codes
from evalharness.errors import BadLines, EvalHarnessError

CSV_COLUMNS = ("policy", "task", "episode", "trial", "stages", "success", "status", "note")


class _RecordGroup(click.Group):
    """`record SCENARIO ...` runs the session; `record import CSV ...` imports."""

    def resolve_command(self, ctx: click.Context, args: list[str]) -> Any:
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            args = ["session", *args]
        return super().resolve_command(ctx, args)


_RECORD_130 = {
    130: "interrupted (Ctrl-C; every outcome entered is kept in the journal; the command that"
    " continues the session is printed)"
}


@click.group(cls=_RecordGroup, epilog=exit_codes(0, 2, 130, meaning=_RECORD_130))
def record() -> None:
    """Record real-robot trials: `record SCENARIO --policies A,B --out-dir DIR` (an operator
    session in the terminal) or `record import OUTCOMES.csv --suite SCENARIO --out-dir DIR`."""


def _split(text: str | None) -> list[str] | None:
    return None if text is None else [p.strip() for p in text.split(",") if p.strip()]


def _load(scenario_path: str, policies: str | None) -> tuple[Any, tuple[str, ...]]:
    from evalharness.manual import check_manual, policies_of
    from evalharness.scenarios import load_scenario

    scenario = load_scenario(scenario_path)
    check_manual(scenario)
    return scenario, policies_of(scenario, _split(policies))


def command_line() -> str:
    """This invocation as a shell command (recorded in run files and pages)."""
    return "evalharness " + " ".join(shlex.quote(a) for a in sys.argv[1:])


@record.command("session", epilog=exit_codes(0, 2, 130, meaning=_RECORD_130))
@click.argument("scenario_path", metavar="SCENARIO")
@click.option("--policies", default=None, metavar="A,B[,C]", help="The policies compared.")
@click.option(
    "--out-dir",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Where the journal, the setup cards and one run file per policy go.",
)
@click.option("--operator", default=None, help="Who records (default: $USER).")
@click.option("--robot", default=None, help="Which robot (default: the scenario's).")
def session(
    scenario_path: str, policies: str | None, out_dir: Path, operator: str | None, robot: str | None
) -> None:
    """An operator session: the schedule one trial at a time, outcomes with single keys.

    \b
    Keys: 0-N last stage reached (0 none), then y/n success when every stage was reached;
    x invalid trial (robot fault / human error, with a reason); n note; u undo the last
    entry; p pause; q quit (run the same command to resume, any day)."""
    import os

    from evalharness.manual import JOURNAL, Journal, now, schedule, write_cards, write_runs
    from evalharness.outputs import ensure_dir

    scenario, names = _load(scenario_path, policies)
    if not sys.stdin.isatty():
        raise EvalHarnessError(
            "the recording session reads single keys from a terminal, and stdin is not one;"
            " for outcomes collected elsewhere use `evalharness record import OUTCOMES.csv`"
        )
    ensure_dir(out_dir)
    journal = Journal(out_dir / JOURNAL)
    _check_same_recording(journal, scenario, names, out_dir)
    journal.append(
        {
            "event": "session",
            "at": now(),
            "operator": operator or os.environ.get("USER") or "unknown",
            "robot": robot or scenario.options.get("robot"),
            "policies": list(names),
            "manifest_digest": scenario.manifest_digest,
            "source": "terminal",
        }
    )
    write_cards(scenario, out_dir / "setup-cards.md")
    command = command_line()
    write_runs(out_dir, scenario, names, journal, command)
    Session(scenario, names, schedule(scenario, names), journal, out_dir, command).run()


def _check_same_recording(journal: Any, scenario: Any, names: tuple[str, ...], out: Path) -> None:
    sessions = journal.sessions()
    if not sessions:
        return
    first = sessions[0]
    if first["manifest_digest"] != scenario.manifest_digest:
        raise EvalHarnessError(
            f"{out} holds a recording of another scenario (or other overrides); use another"
            " --out-dir"
        )
    if first["policies"] != list(names):
        raise EvalHarnessError(
            f"{out} was recorded with --policies {','.join(first['policies'])} (in that order:"
            " the schedule depends on it); resume with the same list, or use another --out-dir"
        )


class Session:
    """The interactive loop (single keys from the terminal, `click.getchar`)."""

    def __init__(
        self,
        scenario: Any,
        policies: tuple[str, ...],
        slots: list[Any],
        journal: Any,
        out_dir: Path,
        command: str,
    ) -> None:
        from evalharness.manual import stages_of

        self.scenario, self.policies, self.slots = scenario, policies, slots
        self.journal, self.out_dir, self.command = journal, out_dir, command
        self.stages = stages_of(scenario)
        self.shown_scene: tuple[str, int] | None = None

    def _done(self) -> set[tuple[str, str]]:
        """The slots recorded, less the invalid ones the operator chose to run again."""
        done = {(o["key"], o["policy"]) for o in self.journal.outcomes()}
        return done - self.journal.pending_reruns()

    def _save(self, event: dict[str, Any]) -> None:
        from evalharness.manual import write_runs

        self.journal.append(event)
        write_runs(self.out_dir, self.scenario, self.policies, self.journal, self.command)

    def run(self) -> None:
        from evalharness.manual import now

        total = len(self.slots)
        click.echo(
            f"{self.scenario.name}: {total} trials ({len(self.policies)} policies:"
            f" {', '.join(self.policies)}); setup cards: {self.out_dir / 'setup-cards.md'}"
        )
        while True:
            done = self._done()
            todo = [s for s in self.slots if (s.key, s.policy) not in done]
            if not todo:
                self._finished()
                return
            slot = todo[0]
            try:
                stop = self._one(slot, total - len(todo) + 1, total)
            except (KeyboardInterrupt, click.Abort):  # Ctrl-C at a key or in a text prompt
                self.journal.append({"event": "stop", "at": now()})
                click.echo(f"\ninterrupted: {len(done)} of {total} recorded; {self._resume()}")
                raise SystemExit(130) from None
            if stop:
                self.journal.append({"event": "stop", "at": now()})
                click.echo(f"stopped: {len(self._done())} of {total} recorded; {self._resume()}")
                return

    def _resume(self) -> str:
        return f"to resume: {self.command}"

    def _card(self, slot: Any) -> None:
        from evalharness.manual import setup_card

        scene = (slot.trial.key.task, slot.trial.key.episode)
        if scene != self.shown_scene:
            click.echo("")
            for line in setup_card(slot.trial, self.scenario):
                click.echo(line)
            self.shown_scene = scene

    def _one(self, slot: Any, number: int, total: int) -> bool:
        """Take the outcome of one slot; True to stop the session."""
        from evalharness.manual import INVALID_KINDS, now

        self._card(slot)
        legend = "  ".join(f"{i} {s}" for i, s in enumerate(["none", *self.stages]))
        click.echo(
            f"\n[{number}/{total}] RUN POLICY {slot.policy} on trial {slot.key}"
            f"\n  last stage reached: {legend}"
            "\n  x invalid  n note  u undo  p pause  q quit"
        )
        begin = time.monotonic()
        note = ""
        while True:
            key = click.getchar()
            if key == "\x03":
                raise KeyboardInterrupt
            if key.isdigit() and int(key) <= len(self.stages):
                reached = list(self.stages[: int(key)])
                success = False
                if len(reached) == len(self.stages):
                    click.echo("  success? y/n")
                    success = self._yes_no()
                self._save(
                    {
                        "event": "outcome",
                        "key": slot.key,
                        "policy": slot.policy,
                        "status": "ok",
                        "stages": reached,
                        "success": success,
                        "error": None,
                        "note": note or None,
                        "at": now(),
                        "duration_s": round(time.monotonic() - begin, 1),
                    }
                )
                stages = ", ".join(reached) or "no stage"
                click.echo(
                    f"  recorded: {slot.policy} {slot.key}: {stages};"
                    f" {'success' if success else 'failure'}"
                )
                return False
            if key == "x":
                click.echo("  invalid: r robot fault, h human error, o other")
                kind = ""
                while kind not in INVALID_KINDS:
                    kind = click.getchar()
                reason = click.prompt("  reason", default="", show_default=False).strip()
                error = f"invalid trial ({INVALID_KINDS[kind]})" + (f": {reason}" if reason else "")
                self._save(
                    {
                        "event": "outcome",
                        "key": slot.key,
                        "policy": slot.policy,
                        "status": "error",
                        "stages": [],
                        "success": False,
                        "error": error,
                        "note": note or None,
                        "at": now(),
                        "duration_s": round(time.monotonic() - begin, 1),
                    }
                )
                click.echo(f"  recorded: {slot.policy} {slot.key}: {error}")
                click.echo("  run this trial again now (same setup)? y/n")
                if self._yes_no():
                    self.journal.append({"event": "rerun", "key": slot.key, "policy": slot.policy})
                return False  # the loop comes back to it now when it is to be run again
            if key == "n":
                note = click.prompt("  note", default="", show_default=False).strip()
                click.echo("  (note kept for this trial) outcome key?")
            elif key == "u":
                entries = self.journal.entries()
                if not entries:
                    click.echo("  nothing to undo")
                    continue
                last = entries[-1]
                self._save({"event": "undo", "at": now(), "of": [last["key"], last["policy"]]})
                click.echo(f"  undone: {last['policy']} {last['key']}")
                self.shown_scene = None
                return False
            elif key == "p":
                self.journal.append({"event": "pause", "at": now()})
                click.echo("  paused: press any key to resume")
                click.getchar()
                self.journal.append({"event": "resume", "at": now()})
                begin = time.monotonic()
                click.echo(f"  resumed: RUN POLICY {slot.policy} on trial {slot.key}")
            elif key == "q":
                return True

    def _yes_no(self) -> bool:
        while True:
            key = click.getchar().lower()
            if key == "\x03":
                raise KeyboardInterrupt
            if key in ("y", "n"):
                return key == "y"

    def _finished(self) -> None:
        paths = [str(self.out_dir / f"{p}.mcap") for p in self.policies]
        click.echo(f"\nall {len(self.slots)} trials recorded: {', '.join(paths)}")
        click.echo(f"compare them: evalharness compare {' '.join(paths)} --errors exclude")


@record.command("import", epilog=exit_codes(0, 2))
@click.argument("csv_path", metavar="OUTCOMES.csv", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--suite", "scenario_path", required=True, metavar="SCENARIO", help="The scenario.")
@click.option("--policies", default=None, metavar="A,B[,C]", help="The policies compared.")
@click.option(
    "--out-dir",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Where the run files (one per policy) go.",
)
def import_cmd(csv_path: Path, scenario_path: str, policies: str | None, out_dir: Path) -> None:
    """Import outcomes collected elsewhere. Columns: policy, task, episode, trial, stages (the
    stages reached, separated by ';'), success (1/0, true/false, yes/no), status (ok, or
    invalid for a robot fault or human error: the note is its reason), note. Every line is
    checked (unknown policy, task or trial, duplicates, missing trials, a stage reached after
    one that was not): on any error nothing is written."""
    from evalharness.manual import JOURNAL, Journal, now, schedule, write_runs
    from evalharness.outputs import ensure_dir

    scenario, names = _load(scenario_path, policies)
    outcomes = read_outcomes(csv_path, scenario, names)
    if (out_dir / JOURNAL).exists():
        raise EvalHarnessError(f"{out_dir} already holds a recording; use another --out-dir")
    ensure_dir(out_dir)
    journal = Journal(out_dir / JOURNAL)
    journal.append(
        {
            "event": "session",
            "at": now(),
            "operator": None,
            "robot": scenario.options.get("robot"),
            "policies": list(names),
            "manifest_digest": scenario.manifest_digest,
            "source": f"import: {csv_path.name}",
        }
    )
    order = {(s.key, s.policy): s.index for s in schedule(scenario, names)}
    for outcome in sorted(outcomes, key=lambda o: order[(o["key"], o["policy"])]):
        journal.append(outcome)
    paths = write_runs(out_dir, scenario, names, journal, command_line())
    click.echo(f"imported {len(outcomes)} trials: {', '.join(str(p) for p in paths.values())}")


def _truthy(text: str) -> bool | None:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "y"):
        return True
    if value in ("0", "false", "no", "n", ""):
        return False
    return None


def read_outcomes(path: Path, scenario: Any, policies: tuple[str, ...]) -> list[dict[str, Any]]:
    """The CSV's outcomes as journal entries; EvalHarnessError (with the line) on any problem."""
    from evalharness.manual import check_stage_chain, stages_of
    from evalharness.scenarios import key_string

    stages = stages_of(scenario)
    planned = {key_string(t.key): t for t in scenario.trials()}
    tasks = set(scenario.task_names)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's UTF-8 CSV starts with a BOM
    except (OSError, UnicodeDecodeError) as exc:
        raise EvalHarnessError(f"cannot read {path}: {exc}") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    if reader.fieldnames is not None:
        reader.fieldnames = [name.strip() for name in reader.fieldnames]
    missing_columns = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
    if missing_columns:
        raise EvalHarnessError(
            f"{path}: missing column(s) {', '.join(missing_columns)} (columns:"
            f" {', '.join(CSV_COLUMNS)})"
        )
    seen: dict[tuple[str, str], int] = {}
    out = []
    bad: list[str] = []

    def parse(row: dict[str, Any], number: int) -> dict[str, Any] | None:
        """One row's journal entry, None for a blank line; a problem raises ValueError."""
        if None in row or None in row.values():
            raise ValueError(f"{len(CSV_COLUMNS)} columns expected ({', '.join(CSV_COLUMNS)})")
        if not any(str(v).strip() for v in row.values()):
            return None  # a blank line
        policy, task = row["policy"].strip(), row["task"].strip()
        if policy not in policies:
            raise ValueError(f"unknown policy {policy!r} (policies: {', '.join(policies)})")
        if task not in tasks:
            raise ValueError(f"unknown task {task!r}")
        try:
            episode, trial = int(row["episode"]), int(row["trial"])
        except ValueError:
            raise ValueError("episode and trial must be integers") from None
        key = f"{scenario.name}/{task}/{episode}/{trial}"
        if key not in planned:
            raise ValueError(f"trial {key} is not in the scenario's plan")
        if (key, policy) in seen:
            raise ValueError(f"duplicate: {policy} {key} is also on line {seen[(key, policy)]}")
        seen[(key, policy)] = number
        status = row["status"].strip().lower() or "ok"
        note = (row.get("note") or "").strip()
        if status == "invalid":
            reason = f"invalid trial: {note}" if note else "invalid trial"
            return _entry(key, policy, "error", [], False, reason, None)
        if status != "ok":
            raise ValueError(f"status must be ok or invalid, got {status!r}")
        success = _truthy(row["success"]) if row["success"].strip() else None
        if success is None:
            raise ValueError("success must be 1/0, true/false or yes/no")
        reached = [s.strip() for s in row["stages"].split(";") if s.strip()]
        problem = check_stage_chain(reached, stages, success)
        if problem is not None:
            raise ValueError(problem)
        return _entry(key, policy, "ok", reached, success, None, note or None)

    for row in reader:
        try:
            entry = parse(row, reader.line_num)
        except ValueError as exc:
            bad.append(f"{path}:{reader.line_num}: {exc}")
            continue
        if entry is not None:
            out.append(entry)
    if len(bad) == 1:
        raise EvalHarnessError(bad[0])
    if bad:
        raise BadLines(f"{path}: {len(bad)} bad lines (listed above); nothing was written", bad)
    absent = [(k, p) for k in planned for p in policies if (k, p) not in seen]
    if absent:
        raise EvalHarnessError(
            f"{path}: {len(absent)} planned trial(s) missing, e.g. {absent[0][1]} {absent[0][0]}"
            " (every policy needs every trial of the scenario)"
        )
    return out


def _entry(
    key: str,
    policy: str,
    status: str,
    stages: list[str],
    success: bool,
    error: str | None,
    note: str | None,
) -> dict[str, Any]:
    return {
        "event": "outcome",
        "key": key,
        "policy": policy,
        "status": status,
        "stages": stages,
        "success": success,
        "error": error,
        "note": note,
        "at": None,
        "duration_s": 0.0,
    }
