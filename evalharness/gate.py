"""The CI gate: a pass/fail decision on a paired comparison."""

from __future__ import annotations

from dataclasses import dataclass

from evalharness.compare import Comparison, TableResult
from evalharness.stats.mcnemar import DEFAULT_THRESHOLD, mcnemar, min_discordant, smallest_p


def smallest_method(n: int, method: str, threshold: int) -> str:
    """The McNemar variant `method` resolves to with n discordant pairs ('exact', 'yates'...)."""
    return mcnemar(n, 0, method, threshold).method


REQUIREMENTS = ("no-regression", "improvement")


@dataclass(frozen=True)
class Check:
    """One checked table: its name, verdict and the reason in words."""

    name: str
    passed: bool
    reason: str


@dataclass(frozen=True)
class GateDecision:
    """The verdict, the checked tables, and warnings the reader must not miss (incomplete
    runs, dropped or excluded trials, a test that could not have rejected)."""

    passed: bool
    require: str
    alpha: float
    checks: tuple[Check, ...]
    warnings: tuple[str, ...] = ()

    @property
    def summary(self) -> str:
        verdict = "PASS" if self.passed else "FAIL"
        failed = [c for c in self.checks if not c.passed]
        return f"{verdict}: " + (failed[0].reason if failed else self.checks[0].reason)


def underpowered(
    t: TableResult,
    alpha: float,
    require: str = "no-regression",
    threshold: int = DEFAULT_THRESHOLD,
) -> str | None:
    """Why the table's test could not reject at `alpha` whatever the outcome (even its most
    extreme split b = n, c = 0 under the same method and threshold), or None."""
    n = t.b + t.c
    low = smallest_p(n, t.mcnemar.requested, threshold)
    if low < alpha:
        return None
    need = min_discordant(alpha, t.mcnemar.requested, threshold)
    used = smallest_method(n, t.mcnemar.requested, threshold)
    what = (
        "regression could have been detected"
        if require == "no-regression"
        else ("improvement could have been shown")
    )
    why = (
        "no discordant pairs (p = 1 by definition)"
        if n == 0
        else f"{n} discordant pairs; with {n} the smallest p value the {used} McNemar test can"
        f" give is {low:.4g} >= alpha={alpha}"
    )
    return (
        f"UNDERPOWERED: {t.task} has {why}, so no {what} (at least {need} discordant pairs are"
        " needed; run more trials, see `evalharness plan`)"
    )


def _describe(t: TableResult, p: float, p_label: str) -> str:
    return (
        f"{t.task}: baseline {100 * t.rate_base.estimate:.1f}% -> candidate "
        f"{100 * t.rate_other.estimate:.1f}% (diff {100 * t.diff.estimate:+.1f} pts, "
        f"b={t.b} c={t.c}, {p_label}={p:.4g}, {t.mcnemar.method})"
    )


def _check(t: TableResult, require: str, alpha: float, use_holm: bool) -> Check:
    p = t.p_holm if use_holm else t.mcnemar.p_value
    label = "p_holm" if use_holm else "p"
    worse, better = t.c < t.b, t.c > t.b
    significant = p < alpha
    text = _describe(t, p, label)
    if require == "no-regression" or use_holm:
        if significant and worse:
            return Check(t.task, False, f"significant regression at alpha={alpha}: {text}")
        return Check(t.task, True, f"no significant regression at alpha={alpha}: {text}")
    if significant and better:
        return Check(t.task, True, f"significant improvement at alpha={alpha}: {text}")
    return Check(t.task, False, f"improvement not shown at alpha={alpha}: {text}")


def decide(
    comparison: Comparison,
    alpha: float = 0.05,
    require: str = "no-regression",
    per_task: bool = False,
    min_discordant_pairs: int = 0,
    fail_underpowered: bool = False,
    notes: tuple[str, ...] = (),
    threshold: int = DEFAULT_THRESHOLD,
) -> GateDecision:
    """Decide on the pooled table (two-sided McNemar; the direction is the sign of c - b).

    no-regression fails when the candidate is significantly worse; improvement fails unless it
    is significantly better. With per_task, each task is also checked for a significant
    regression using Holm-adjusted p values (the family being the tasks); a task that
    --errors exclude emptied cannot be checked (EvalHarnessError). A pooled table whose test
    could not reject whatever the outcome is reported as UNDERPOWERED (a warning); it fails the
    gate with fail_underpowered, and so do fewer than min_discordant_pairs discordant pairs.
    `notes` are carried into the decision's warnings."""
    from evalharness.errors import EvalHarnessError

    if require not in REQUIREMENTS:
        raise ValueError(f"require must be one of {REQUIREMENTS}, got {require!r}")
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    pooled = comparison.pooled
    checks = [_check(pooled, require, alpha, use_holm=False)]
    warnings = list(notes)
    weak = underpowered(pooled, alpha, require, threshold)
    if weak is not None:
        warnings.append(weak)
        if fail_underpowered:
            checks.append(Check("power", False, f"--fail-underpowered: {weak}"))
    n = pooled.b + pooled.c
    if min_discordant_pairs and n < min_discordant_pairs:
        checks.append(
            Check(
                "min-discordant",
                False,
                f"--min-discordant {min_discordant_pairs}: only {n} discordant pairs"
                f" (b={pooled.b} c={pooled.c}); the comparison carries too little evidence",
            )
        )
    if per_task:
        vanished = comparison.pairing.vanished
        if vanished:
            raise EvalHarnessError(
                "cannot decide --per-task: "
                + ", ".join(f"task {t} has no pairs left ({k} excluded)" for t, k in vanished)
                + " after --errors exclude"
            )
        checks += [_check(t, require, alpha, use_holm=True) for t in comparison.tasks]
        warnings += [
            f"per task: {w}"
            for w in (underpowered(t, alpha, require, threshold) for t in comparison.tasks)
            if w is not None
        ]
    passed = all(c.passed for c in checks)
    return GateDecision(passed, require, alpha, tuple(checks), tuple(warnings))


def junit_xml(decision: GateDecision, suite_name: str = "evalharness.gate") -> str:
    """A JUnit XML report: one test case per checked table."""
    from xml.sax.saxutils import escape, quoteattr

    failures = sum(not c.passed for c in decision.checks)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<testsuites name={quoteattr(suite_name)} tests="{len(decision.checks)}" '
        f'failures="{failures}">',
        f'  <testsuite name={quoteattr(suite_name)} tests="{len(decision.checks)}" '
        f'failures="{failures}" errors="0">',
    ]
    if decision.warnings:
        lines.append("    <properties>")
        lines += [
            f'      <property name="warning" value={quoteattr(w)}/>' for w in decision.warnings
        ]
        lines.append("    </properties>")
    for c in decision.checks:
        name = quoteattr(f"{decision.require}[{c.name}]")
        if c.passed:
            lines.append(
                f'    <testcase classname="evalharness.gate" name={name}>'
                f"<system-out>{escape(c.reason)}</system-out></testcase>"
            )
        else:
            lines.append(
                f'    <testcase classname="evalharness.gate" name={name}>'
                f"<failure message={quoteattr(c.reason)}>{escape(c.reason)}</failure>"
                "</testcase>"
            )
    if decision.warnings:
        text = "\n".join(f"WARNING: {w}" for w in decision.warnings)
        lines.append(f"    <system-err>{escape(text)}</system-err>")
    lines += ["  </testsuite>", "</testsuites>", ""]
    return "\n".join(lines)
