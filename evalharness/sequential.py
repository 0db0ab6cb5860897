"""Valid early stopping inside a run: `run --sequential-against BASELINE.mcap`.

Contract. The run executes its planned trials in a random order drawn from the master seed
alone (`seeding.trial_order`), never from outcomes, and records it. Each finished trial is
paired with the baseline's trial of the same key; the paired outcomes are fed, in that order
(a trial that finishes early waits for the ones before it), to the anytime-valid e-process of
PROTOCOL section 4 (`stats.sequential.e_value`: a Beta(1/2, 1/2) mixture on the discordant
pairs). The run stops the first time E >= 1/alpha ("rejected", with the direction), or when
`max_trials` trials have been fed ("budget"), or when the plan is exhausted ("completed"). Pairs
with an error or timeout on a side carry no evidence and are skipped (counted as excluded).

The decision goes into the run file as the metadata record ``evalharness.sequential``:
decision, direction, trials fed, discordant pairs, the baseline's wins, E, alpha, and the
baseline's path and run-info digest. `compare` and `gate` report that decision and never a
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
from evalharness.stats.sequential import e_value


def run_digest(run: Run) -> str:
    """The digest of a run file's run info: which baseline a sequential decision is about."""
    return "sha256:" + encode_info(run.info)["sha256"]


@dataclass
class SequentialMonitor:
    """Feeds finished trials, in the run's order, to the e-process; `add` returns the decision
    once there is one."""

    order: list[str]
    baseline: dict[str, tuple[str, bool]]
    alpha: float
    max_trials: int | None
    against: str
    baseline_digest: str
    done: dict[str, tuple[str, bool]] = field(default_factory=dict)
    position: int = 0
    fed: int = 0
    excluded: int = 0
    discordant: int = 0
    baseline_wins: int = 0
    e: float = 1.0
    decision: dict[str, Any] | None = None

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
            self.e = float(e_value(self.baseline_wins, self.discordant))
        if self.e >= 1 / self.alpha:
            self.decision = self._decide("rejected")
        elif self.max_trials is not None and self.fed >= self.max_trials:
            self.decision = self._decide("budget")

    def _decide(self, decision: str) -> dict[str, Any]:
        direction = None
        if decision == "rejected":
            better = 2 * self.baseline_wins > self.discordant
            direction = "baseline better" if better else "candidate better"
        return {
            "decision": decision,
            "direction": direction,
            "trials": self.fed,
            "discordant": self.discordant,
            "baseline_wins": self.baseline_wins,
            "excluded": self.excluded,
            "e_value": self.e,
            "alpha": self.alpha,
            "against": self.against,
            "baseline_digest": self.baseline_digest,
        }


def plan_sequential(
    scenario: Scenario,
    trials: list[Trial],
    against: Path,
    alpha: float,
    max_trials: int | None,
    recovered: Iterable[Mapping[str, Any]] = (),
) -> tuple[list[Trial], SequentialMonitor, dict[str, Any]]:
    """Check the baseline, order the trials, and build the monitor (fed the recovered trials
    of a resumed run). Returns (trials in run order, monitor, the run-info block)."""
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
    order = trial_order(scenario.seed, len(trials))
    ordered = [trials[i] for i in order]
    monitor = SequentialMonitor(
        [key_string(t.key, t.repeat) for t in ordered],
        baseline,
        alpha,
        max_trials,
        str(against),
        run_digest(base),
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
    return ordered, monitor, info


def describe(decision: Mapping[str, Any]) -> str:
    """One line for a sequential decision."""
    what = {
        "rejected": f"stopped: {decision['direction']} (E >= 1/alpha)",
        "budget": "stopped at the --max-trials budget without evidence either way",
        "completed": "ran every planned trial without evidence either way",
    }[decision["decision"]]
    return (
        f"sequential (alpha={decision['alpha']}): {what}; after {decision['trials']} trials,"
        f" {decision['discordant']} discordant pairs ({decision['baseline_wins']} for the"
        f" baseline), E = {decision['e_value']:.4g}, {decision['excluded']} pairs excluded"
        " (error/timeout)"
    )
