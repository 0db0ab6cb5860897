"""Valid early stopping inside a run: `run --sequential-against BASELINE.mcap`.

Contract. The run executes its planned trials in a random order drawn from the master seed
alone (`seeding.trial_order`), never from outcomes, and records it. Each finished trial is
paired with the baseline's trial of the same key; the paired outcomes are fed, in that order
(a trial that finishes early waits for the ones before it), to the anytime-valid e-process of
PROTOCOL section 4 (by default `stats.sequential`'s two-sided Beta(1/2, 1/2) mixture on the
discordant pairs; `SequentialDesign` chooses another). The run stops the first time
E >= 1/alpha ("rejected", with the direction), or when `max_trials` trials have been fed
("budget"), or when the plan is exhausted ("completed"). Pairs with an error or timeout on a
side carry no evidence and are skipped (counted as excluded). A group-sequential design
(`--looks K`) is valid at its looks only: the monitor tests only after exactly
``look_positions(K, N)`` trials fed (N the budget), against the Lan-DeMets O'Brien-Fleming
bound of that look (`stats.group_sequential`).

The decision goes into the run file as the metadata record ``evalharness.sequential``:
decision, direction, trials fed, discordant pairs, the baseline's wins, E (None for a
group-sequential design, which records Z, its looks and bounds), alpha, the design, its
sidedness and parameters, and the baseline's path and run-info digest. The run info's
``sequential`` block records the design too (left out for the default, the two-sided mixture
with a look after every pair, so that files written before designs existed still resume), and
`--resume` refuses a different one. `compare` and `gate` report that decision and never a
fixed-n p value for such a run: its sample size was not fixed.

Why the random order: the e-process needs exchangeable arrivals. Fed scene by scene, a run whose
policies differ per scene (but not on average) rejects far above alpha; in a random order every
arriving discordant pair favours either policy with probability 1/2 on average over the scenes
(simulated in the tests).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evalharness.errors import EvalHarnessError
from evalharness.record.reader import Run, read_run, trial_key_string
from evalharness.record.writer import encode_info
from evalharness.scenarios import Scenario, Trial, key_string
from evalharness.seeding import trial_order
from evalharness.stats import group_sequential as gs
from evalharness.stats.sequential import ALTERNATIVES, DESIGNS, EProcess, planned_share

GROUP = "group-sequential"


def run_digest(run: Run) -> str:
    """The digest of a run file's run info: which baseline a sequential decision is about."""
    return "sha256:" + encode_info(run.info)["sha256"]


@dataclass(frozen=True)
class SequentialDesign:
    """How a sequential run decides (parsed once, at the edge, by `design_from_options`).

    design: "mixture" (the default, PROTOCOL section 4), "planned", "hedged" (anytime-valid
    e-processes, `stats.sequential`) or "group-sequential" (`looks` looks, valid at them only).
    alternative: "two-sided" (either policy better) or "one-sided" (the baseline better: the
    question of `gate --require no-regression`). planned_gap, planned_discordance: the effect
    "planned" and "hedged" are planned for (p10 - p01 > 0 and p10 + p01, as `plan` takes)."""

    design: str = "mixture"
    alternative: str = "two-sided"
    planned_gap: float | None = None
    planned_discordance: float | None = None
    looks: int | None = None

    @property
    def process(self) -> EProcess | None:
        """The e-process, or None for the group-sequential design."""
        if self.design == GROUP:
            return None
        share = None
        if self.planned_gap is not None and self.planned_discordance is not None:
            share = planned_share(self.planned_gap, self.planned_discordance)
        return EProcess(self.design, self.alternative, share)

    @property
    def is_default(self) -> bool:
        return self == SequentialDesign()

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"design": self.design, "alternative": self.alternative}
        if self.planned_gap is not None and self.planned_discordance is not None:
            out["planned_gap"] = self.planned_gap
            out["planned_discordance"] = self.planned_discordance
            out["planned_share"] = planned_share(self.planned_gap, self.planned_discordance)
        if self.looks is not None:
            out["looks"] = self.looks
            out["spending"] = "Lan-DeMets O'Brien-Fleming"
        return out


def design_from_options(
    design: str | None,
    alternative: str,
    planned_gap: float | None,
    planned_discordance: float | None,
    looks: int | None,
    max_trials: int | None,
) -> SequentialDesign:
    """The design `run`'s options ask for; EvalHarnessError (one line) for a combination that
    means nothing. design None: not given (the mixture, or group-sequential with looks)."""
    if alternative not in ALTERNATIVES:
        raise EvalHarnessError(f"--alternative must be one of {ALTERNATIVES}, got {alternative!r}")
    planned = (planned_gap, planned_discordance)
    if looks is not None:
        if design is not None:
            raise EvalHarnessError(
                f"--looks makes a group-sequential design: drop --sequential-design {design}"
            )
        if planned != (None, None):
            raise EvalHarnessError(
                "--planned-gap/--planned-discordance plan the planned and hedged e-processes;"
                " a group-sequential design (--looks) takes its budget from --max-trials (see"
                " `evalharness plan --sequential`)"
            )
        if max_trials is None:
            raise EvalHarnessError(
                "--looks K spreads K looks over a budget: give --max-trials N (see `evalharness"
                " plan --sequential`)"
            )
        if looks > max_trials:
            raise EvalHarnessError(
                f"--looks {looks} needs --max-trials >= {looks}, got {max_trials}"
            )
        return SequentialDesign(GROUP, alternative, looks=looks)
    design = design or "mixture"
    if design not in DESIGNS:
        raise EvalHarnessError(f"--sequential-design must be one of {DESIGNS}, got {design!r}")
    if design == "mixture":
        if planned != (None, None):
            raise EvalHarnessError(
                "--planned-gap/--planned-discordance apply to --sequential-design planned or"
                " hedged (the mixture needs no planned effect)"
            )
        return SequentialDesign("mixture", alternative)
    if planned_gap is None or planned_discordance is None:
        raise EvalHarnessError(
            f"--sequential-design {design} needs the planned effect: --planned-gap G"
            " --planned-discordance PSI (as `evalharness plan` takes them: p10 - p01 and"
            " p10 + p01)"
        )
    if not 0 < planned_gap < planned_discordance:
        raise EvalHarnessError(
            f"--planned-gap must be above 0 and below --planned-discordance (a gap can only come"
            f" from discordant pairs), got {planned_gap:g} and {planned_discordance:g}"
        )
    return SequentialDesign(design, alternative, planned_gap, planned_discordance)


@dataclass
class SequentialMonitor:
    """Feeds finished trials, in the run's order, to the design's test; `add` returns the
    decision once there is one. A group-sequential design tests only at `look_at`."""

    order: list[str]
    baseline: dict[str, tuple[str, bool]]
    alpha: float
    max_trials: int | None
    against: str
    baseline_digest: str
    design: SequentialDesign = field(default_factory=SequentialDesign)
    look_at: tuple[int, ...] = ()
    done: dict[str, tuple[str, bool]] = field(default_factory=dict)
    position: int = 0
    fed: int = 0
    excluded: int = 0
    discordant: int = 0
    baseline_wins: int = 0
    e: float = 1.0
    z: float | None = None
    decision: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.process = self.design.process
        self.bounds: tuple[float, ...] = ()
        if self.design.design == GROUP:
            if not self.look_at:
                budget = min(self.max_trials or len(self.order), len(self.order))
                self.look_at = gs.look_positions(self.design.looks or 1, budget)
            self.bounds = gs.obf_bounds(len(self.look_at), self.alpha, self.design.alternative)

    def add(self, key: str, status: str, success: bool) -> dict[str, Any] | None:
        self.done[key] = (status, bool(success))
        while self.decision is None and self.position < len(self.order):
            current = self.order[self.position]
            if current not in self.done:
                break
            self.position += 1
            self._feed(current)
        if self.decision is None and self.position == len(self.order):
            self.decision = self._decide("completed")
        return self.decision

    def _feed(self, key: str) -> None:
        self.fed += 1
        status, success = self.done[key]
        base_status, base_success = self.baseline[key]
        if status != "ok" or base_status != "ok":
            self.excluded += 1
        elif success != base_success:
            self.discordant += 1
            self.baseline_wins += base_success
            if self.process is not None:
                self.e = float(self.process.e(self.baseline_wins, self.discordant))
        if self._rejects():
            self.decision = self._decide("rejected")
        elif self.max_trials is not None and self.fed >= self.max_trials:
            self.decision = self._decide("budget")

    def _rejects(self) -> bool:
        if self.process is not None:
            return self.e >= 1 / self.alpha
        if self.fed not in self.look_at:
            return False  # valid at its looks only
        b = self.baseline_wins
        self.z = float(gs.z_statistic(b, self.discordant - b))
        bound = self.bounds[self.look_at.index(self.fed)]
        return bool(gs.crosses(self.z, bound, self.design.alternative))

    def _decide(self, decision: str) -> dict[str, Any]:
        direction = None
        if decision == "rejected":
            better = 2 * self.baseline_wins > self.discordant
            one_sided = self.design.alternative == "one-sided"
            direction = "baseline better" if better or one_sided else "candidate better"
        out = {
            "decision": decision,
            "direction": direction,
            "trials": self.fed,
            "discordant": self.discordant,
            "baseline_wins": self.baseline_wins,
            "excluded": self.excluded,
            "e_value": self.e if self.process is not None else None,
            "alpha": self.alpha,
            "against": self.against,
            "baseline_digest": self.baseline_digest,
            **self.design.to_json(),
        }
        if self.process is None:
            looked = [n for n in self.look_at if n <= self.fed]
            out.update(
                look_at=list(self.look_at), bounds=list(self.bounds), z=self.z, looked=len(looked)
            )
        return out


def plan_sequential(
    scenario: Scenario,
    trials: list[Trial],
    against: Path,
    alpha: float,
    max_trials: int | None,
    recovered: Iterable[Mapping[str, Any]] = (),
    design: SequentialDesign | None = None,
) -> tuple[list[Trial], SequentialMonitor, dict[str, Any]]:
    """Check the baseline, order the trials, and build the monitor (fed the recovered trials
    of a resumed run). Returns (trials in run order, monitor, the run-info block)."""
    design = design or SequentialDesign()
    if not 0 < alpha < 1:
        raise EvalHarnessError(f"--alpha must be in (0, 1), got {alpha}")
    if max_trials is not None and max_trials < 1:
        raise EvalHarnessError(f"--max-trials must be >= 1, got {max_trials}")
    base = read_run(against)
    suite = base.info["suite"]
    if (suite["name"], base.info["seed"], suite["manifest_digest"]) != (
        scenario.name,
        scenario.seed,
        scenario.manifest_digest,
    ):
        raise EvalHarnessError(
            f"cannot run sequentially against {against}: it is not a run of the same trial set"
            " (suite, seed and trial manifest must match; the pairs are formed by trial key)"
        )
    if base.sequential is not None:
        raise EvalHarnessError(f"{against} stopped sequentially itself; use a complete baseline")
    baseline = {trial_key_string(r): (str(r["status"]), bool(r["success"])) for r in base.records}
    keys = [key_string(t.key, t.repeat) for t in trials]
    missing = [k for k in keys if k not in baseline]
    if missing:
        raise EvalHarnessError(
            f"the baseline {against} lacks {len(missing)} of the {len(keys)} planned trials"
            f" (e.g. {missing[0]}); complete it first (--resume)"
        )
    if design.looks is not None and design.looks > len(trials):
        raise EvalHarnessError(
            f"--looks {design.looks}: the plan has only {len(trials)} trials to look at"
        )
    order = trial_order(scenario.seed, len(trials))
    ordered = [trials[i] for i in order]
    monitor = SequentialMonitor(
        [key_string(t.key, t.repeat) for t in ordered],
        baseline,
        alpha,
        max_trials,
        str(against),
        run_digest(base),
        design,
    )
    for record in recovered:
        monitor.add(trial_key_string(record), record["status"], record["success"])
    info = {
        "against": str(against),
        "baseline_digest": monitor.baseline_digest,
        "alpha": alpha,
        "max_trials": max_trials,
        "order": "permutation of the plan from SeedSequence(seed, spawn_key=(2,)) (PCG64)",
    }
    if not design.is_default:  # the default is what files without these keys ran
        info.update(design.to_json())
        if monitor.look_at:
            info["look_at"] = list(monitor.look_at)
    return ordered, monitor, info


def describe_design(decision: Mapping[str, Any]) -> str:
    """The design of a recorded decision in words ("" for the default, the two-sided mixture
    with a look after every pair; files written before designs existed ran it)."""
    design = decision.get("design", "mixture")
    alternative = decision.get("alternative", "two-sided")
    side = "one-sided (the baseline better)" if alternative == "one-sided" else "two-sided"
    if design == GROUP:
        looks = ", ".join(str(n) for n in decision["look_at"])
        return f"group-sequential, {side}, looks after {looks} trials (O'Brien-Fleming)"
    if design == "mixture":
        return "" if alternative == "two-sided" else f"mixture, {side}"
    return (
        f"{design} e-process, {side}, planned for a gap of {decision['planned_gap']:g} at"
        f" discordance {decision['planned_discordance']:g}"
    )


def describe(decision: Mapping[str, Any]) -> str:
    """One line for a sequential decision."""
    group = decision.get("design") == GROUP
    crossed = "E >= 1/alpha"
    if group:
        crossed = (
            "Z" if decision["alternative"] == "one-sided" else "|Z|"
        ) + " >= its look's bound"
    what = {
        "rejected": f"stopped: {decision['direction']} ({crossed})",
        "budget": "stopped at the --max-trials budget without evidence either way",
        "completed": "ran every planned trial without evidence either way",
    }[decision["decision"]]
    how = describe_design(decision)
    evidence = (
        f"Z = {decision['z']:.4g} at look {decision['looked']} of {len(decision['look_at'])}"
        if group and decision.get("z") is not None
        else "no look yet"
        if group
        else f"E = {decision['e_value']:.4g}"
    )
    return (
        f"sequential (alpha={decision['alpha']}{', ' + how if how else ''}): {what}; after"
        f" {decision['trials']} trials, {decision['discordant']} discordant pairs"
        f" ({decision['baseline_wins']} for the baseline), {evidence}, {decision['excluded']}"
        " pairs excluded (error/timeout)"
    )
