"""The CI gate: a pass/fail decision on a paired comparison.

Checks, each with its own verdict, reason and JUnit test case:

* ``infrastructure``: trials that ended in error or timeout, counted per side. They are an
  infrastructure problem (rerun them with ``--retry-errors``), not evidence about the policy:
  the gate excludes their pairs from the regression check by default (``--errors exclude``)
  and fails this check when a side's error rate exceeds ``max_error_rate``.
* the pooled regression (or improvement) check, on the question of the report's inference:
  "scenes" tests the benchmark's fixed scenes (McNemar), "population" new scenes (cluster
  sign-flip). ``alternative="one-sided"`` (the default) tests the required direction at level
  alpha; "two-sided" is the paper's rule (two-sided p < alpha and the sign), whose level for one
  direction is alpha / 2.
* ``margin``: what the pooled interval rules out. No significant regression is not evidence
  of no regression: 4 pairs cannot show one. With ``require="no-regression"`` (a
  non-inferiority question) the gate passes only when the one-sided upper confidence bound of
  the regression (baseline minus candidate; Tango's score interval for "scenes", the
  cluster-robust t interval for "population") is below the tolerated ``margin`` (points); a
  significant regression fails; anything else is INCONCLUSIVE, which fails unless
  ``allow_inconclusive``. With ``require="improvement"`` the gate passes only on a significant
  improvement; when the improvement's upper bound is below the margin, the candidate is shown
  not to improve by as much (FAIL), and otherwise the verdict is INCONCLUSIVE (it fails: an
  improvement must be shown). The bounds are at the level of the test: one-sided alpha, or
  alpha / 2 with ``alternative="two-sided"``.
* with ``per_task``, every task; the Holm family is the pooled check plus the tasks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from evalharness.compare import QUESTIONS, Comparison, TableResult
from evalharness.stats.clustered import cluster_robust_difference, sign_flip, sign_flip_min_p
from evalharness.stats.intervals import tango
from evalharness.stats.mcnemar import (
    DEFAULT_THRESHOLD,
    mcnemar,
    mcnemar_one_sided,
    min_discordant,
    smallest_p,
)
from evalharness.stats.multiplicity import holm

REQUIREMENTS = ("no-regression", "improvement")
ALTERNATIVES = ("one-sided", "two-sided")
DEFAULT_MARGIN = 5.0  # points: the regression a "no-regression" gate tolerates


@dataclass(frozen=True)
class Check:
    """One check: its name, verdict and the reason in words. An inconclusive check could not
    decide (the interval neither rules the margin in nor out): it fails the gate unless
    inconclusive verdicts are allowed, and then it passes as a skipped JUnit case."""

    name: str
    passed: bool
    reason: str
    inconclusive: bool = False


@dataclass(frozen=True)
class GateDecision:
    """The verdict, the checks, and warnings the reader must not miss (incomplete runs,
    dropped or excluded trials, a test that could not have rejected)."""

    passed: bool
    require: str
    alpha: float
    checks: tuple[Check, ...]
    warnings: tuple[str, ...] = ()

    @property
    def verdict(self) -> str:
        """FAIL (a check failed), INCONCLUSIVE (the margin check could not decide; it fails
        the gate unless allowed) or PASS."""
        if any(not c.passed and not c.inconclusive for c in self.checks):
            return "FAIL"
        return "INCONCLUSIVE" if any(c.inconclusive for c in self.checks) else "PASS"

    def to_json(self) -> str:
        """The decision as `gate --json` prints it (verdict, checks, warnings)."""
        import json
        from dataclasses import asdict

        return json.dumps(
            {
                "verdict": self.verdict,
                "passed": self.passed,
                "summary": self.summary,
                "require": self.require,
                "alpha": self.alpha,
                "checks": [asdict(c) for c in self.checks],
                "warnings": list(self.warnings),
            },
            indent=2,
        )

    @property
    def summary(self) -> str:
        verdict = self.verdict
        failed = [c for c in self.checks if not c.passed and not c.inconclusive]
        undecided = [c for c in self.checks if c.inconclusive]
        by_name = {c.name: c for c in self.checks}
        main = by_name.get("margin", by_name["pooled"])  # what decided the pass
        if verdict == "INCONCLUSIVE" and self.passed:
            verdict += " (allowed by --allow-inconclusive)"
        return f"{verdict}: " + (failed or undecided or [main])[0].reason


def _p(t: TableResult, require: str, alternative: str, threshold: int) -> tuple[float, str]:
    """The p value of the gate's question for table t, and how it was computed."""
    if alternative == "two-sided":
        return t.p_value, f"{t.p_method}, two-sided"
    side = "greater" if require == "no-regression" else "less"  # b > c: the baseline better
    if t.inference == "population":
        flip = sign_flip(t.cluster_b, t.cluster_c, alternative=side)
        return flip.p_value, "sign-flip, one-sided"
    test = mcnemar_one_sided(t.b, t.c, side, t.mcnemar.requested, threshold)
    return test.p_value, f"{test.method}, one-sided"


def _min_p(t: TableResult, alternative: str, threshold: int) -> float:
    sides = "two-sided" if alternative == "two-sided" else "greater"
    if t.inference == "population":
        return sign_flip_min_p(_informative(t), sides)  # scenes with D_k = 0 cannot help
    return smallest_p(t.b + t.c, t.mcnemar.requested, threshold, sides)


def underpowered(
    t: TableResult,
    alpha: float,
    require: str = "no-regression",
    threshold: int = DEFAULT_THRESHOLD,
    alternative: str = "one-sided",
) -> str | None:
    """Why the table's test could not reject at `alpha` whatever the outcome (even its most
    extreme result under the same method, threshold and sidedness), or None."""
    low = _min_p(t, alternative, threshold)
    if low < alpha:
        return None
    what = (
        "regression could have been detected"
        if require == "no-regression"
        else "improvement could have been shown"
    )
    if t.inference == "population":
        need = next(k for k in range(1, 64) if _min_flip(k, alternative) < alpha)
        return (
            f"UNDERPOWERED: {t.task} has {t.n_clusters} scenes, {_informative(t)} with a"
            f" paired difference; the sign-flip test's smallest p with {_informative(t)} is"
            f" {low:.4g} >= alpha={alpha}, so no {what} about new scenes (at least {need} scenes"
            " with a difference are needed)"
        )
    n = t.b + t.c
    sides = "two-sided" if alternative == "two-sided" else "greater"
    need = min_discordant(alpha, t.mcnemar.requested, threshold, alternative=sides)
    used = mcnemar(n, 0, t.mcnemar.requested, threshold).method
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


def _informative(t: TableResult) -> int:
    """Scenes whose paired difference D_k is not 0 (the others cannot move the sign-flip)."""
    return sum(b != c for b, c in zip(t.cluster_b, t.cluster_c, strict=True))


def _min_flip(k: int, alternative: str) -> float:
    return sign_flip_min_p(k, "two-sided" if alternative == "two-sided" else "greater")


def _describe(t: TableResult, p: float, p_label: str, how: str) -> str:
    return (
        f"{t.task}: baseline {100 * t.rate_base.estimate:.1f}% -> candidate "
        f"{100 * t.rate_other.estimate:.1f}% (diff {100 * t.diff.estimate:+.1f} pts, "
        f"b={t.b} c={t.c}, {p_label}{_gate_p(p)}, {how})"
    )


def _gate_p(p: float) -> str:
    """ "=0.0625", or " < 1e-300" for a p that underflowed (it is not 0)."""
    return " < 1e-300" if p < 1e-300 else f"={p:.4g}"


def _check(t: TableResult, require: str, alpha: float, p: float, p_label: str, how: str) -> Check:
    worse, better = t.c < t.b, t.c > t.b
    significant = p < alpha
    text = _describe(t, p, p_label, how)
    name = t.task
    if require == "no-regression":
        if significant and worse:
            return Check(name, False, f"significant regression at alpha={alpha}: {text}")
        return Check(name, True, f"no significant regression at alpha={alpha}: {text}")
    if significant and better:
        return Check(name, True, f"significant improvement at alpha={alpha}: {text}")
    return Check(name, False, f"improvement not shown at alpha={alpha}: {text}")


def _bound_confidence(alpha: float, alternative: str) -> float:
    """The two-sided confidence whose upper limit is the gate's one-sided bound: its test's
    level, alpha one-sided, or alpha / 2 per side with the two-sided rule."""
    return 1 - alpha if alternative == "two-sided" else 1 - 2 * alpha


def upper_bound(t: TableResult, alpha: float, alternative: str, regression: bool) -> float:
    """The one-sided upper confidence bound, at the gate's level, of the regression (baseline
    minus candidate) or, with ``regression=False``, of the improvement (candidate minus
    baseline), as a fraction: Tango's score interval over the pairs ("scenes") or the
    cluster-robust t interval over scenes ("population"). 1 when there are no pairs."""
    confidence = _bound_confidence(alpha, alternative)
    if t.n == 0:
        return 1.0
    worse, better = (t.cluster_b, t.cluster_c) if regression else (t.cluster_c, t.cluster_b)
    if t.inference == "population":
        return cluster_robust_difference(better, worse, t.cluster_n, confidence)[2]
    b, c = (t.b, t.c) if regression else (t.c, t.b)
    return tango(t.a, b, c, t.d, confidence).high


def pairs_for_margin(
    t: TableResult, margin: float, alpha: float, alternative: str, regression: bool = True
) -> int | None:
    """About how many pairs would bring the upper bound below `margin` (a fraction) if the
    table kept its proportions (the same rates and discordance): for "scenes" the smallest
    such n found by scaling the table; for "population" the scenes scaled by the squared ratio
    of the interval's half-width to the room left. None when the estimate itself is at or
    beyond the margin (more trials would not help)."""
    if t.n == 0:
        return None
    estimate = (t.b - t.c) / t.n if regression else (t.c - t.b) / t.n
    if estimate >= margin:
        return None
    if t.inference == "population":
        half = upper_bound(t, alpha, alternative, regression) - estimate
        scale = (half / (margin - estimate)) ** 2
        return max(t.n, math.ceil(t.n * scale))
    confidence = _bound_confidence(alpha, alternative)
    b, c = (t.b, t.c) if regression else (t.c, t.b)

    def bound(n: int) -> float:
        k = n / t.n
        bb, cc = round(b * k), round(c * k)
        aa = round(t.a * k)
        return tango(aa, bb, cc, max(0, n - aa - bb - cc), confidence).high

    low, high = t.n, t.n
    while bound(high) >= margin:
        low, high = high, high * 2
        if high > 10**8:
            return None
    while low < high:  # the smallest n in (low, high] with the bound below the margin
        mid = (low + high) // 2
        if bound(mid) < margin:
            high = mid
        else:
            low = mid + 1
    return high


def _margin_check(
    t: TableResult,
    pooled: Check,
    require: str,
    alpha: float,
    alternative: str,
    margin: float,
    allow_inconclusive: bool,
) -> Check | None:
    """The pooled interval against the margin when the pooled test did not decide (see the
    module doc): for no-regression its own check (non-inferior, or INCONCLUSIVE); for an
    improvement that was not shown, the pooled check again, as FAIL (ruled out) or
    INCONCLUSIVE. None when the test decided (a significant regression, or improvement)."""
    regression = require == "no-regression"
    if pooled.passed != regression:
        return None
    m = margin / 100
    level = f"{100 * (1 + _bound_confidence(alpha, alternative)) / 2:g}%"  # one-sided
    method = "cluster-robust t" if t.inference == "population" else "Tango"
    bound = upper_bound(t, alpha, alternative, regression)
    what = "regression" if regression else "improvement"
    says = f"the {what} is at most {100 * bound:.1f} pts (one-sided {level} bound, {method})"
    if bound < m:
        if regression:
            return Check("margin", True, f"non-inferior within --margin {margin:g} pts: {says}")
        return Check(
            "pooled",
            False,
            f"{pooled.reason}; an improvement of --margin {margin:g} pts or"
            f" more is ruled out: {says}",
        )
    need = pairs_for_margin(t, m, alpha, alternative, regression)
    scenes = t.inference == "population"
    scale = (
        f"; about {math.ceil(need * t.n_clusters / t.n) if scenes else need}"
        f" {'scenes' if scenes else 'pairs'} with these rates would make it reachable"
        if need is not None
        else ""
    )
    if not regression:
        return Check(
            "pooled",
            False,
            f"{pooled.reason}; an improvement of --margin {margin:g} pts or more is"
            f" not ruled out: {says}{scale}",
            inconclusive=True,
        )
    text = (
        f"no significant regression, and none of --margin {margin:g} pts or more"
        f" ruled out: {says}, {t.n} pairs (b={t.b} c={t.c}){scale}"
    )
    if allow_inconclusive:
        return Check("margin", True, text, inconclusive=True)
    return Check("margin", False, text + "; --allow-inconclusive passes it", inconclusive=True)


def _infrastructure(comparison: Comparison, max_error_rate: float) -> Check:
    pairing = comparison.pairing
    total = len(pairing.frame) + pairing.excluded
    sides = {"baseline": pairing.errors_base, "candidate": pairing.errors_other}
    rates = {k: (v / total if total else 0.0) for k, v in sides.items()}
    counts = ", ".join(f"{v} in the {k} ({100 * rates[k]:.1f}%)" for k, v in sides.items())
    treated = (
        f"their {pairing.excluded} pairs are excluded from the regression check"
        if pairing.excluded
        else "counted as failures in the regression check (--errors fail)"
        if any(sides.values())
        else "none to exclude"
    )
    ok = all(r <= max_error_rate for r in rates.values())
    verdict = "ok" if ok else f"more than --max-error-rate {max_error_rate:g}"
    advice = "" if ok else "; rerun the failed trials with --retry-errors"
    return Check(
        "infrastructure",
        ok,
        f"infrastructure {verdict}: error/timeout trials {counts}; {treated}{advice}",
    )


def decide(
    comparison: Comparison,
    alpha: float = 0.05,
    require: str = "no-regression",
    per_task: bool = False,
    min_discordant_pairs: int = 0,
    fail_underpowered: bool = False,
    notes: tuple[str, ...] = (),
    threshold: int = DEFAULT_THRESHOLD,
    alternative: str = "one-sided",
    max_error_rate: float = 0.0,
    margin: float = DEFAULT_MARGIN,
    allow_inconclusive: bool = False,
) -> GateDecision:
    """Decide (see the module doc). A pooled table whose test could not reject whatever the
    outcome is reported as UNDERPOWERED (a warning); it fails the gate with fail_underpowered,
    and so do fewer than min_discordant_pairs discordant pairs. A task that --errors exclude
    emptied fails its per-task check as "not tested". `notes` join the warnings."""
    if require not in REQUIREMENTS:
        raise ValueError(f"require must be one of {REQUIREMENTS}, got {require!r}")
    if alternative not in ALTERNATIVES:
        raise ValueError(f"alternative must be one of {ALTERNATIVES}, got {alternative!r}")
    if not 0 < alpha < 0.5:
        raise ValueError(f"alpha must be in (0, 0.5), got {alpha}")
    if not 0 < margin <= 100:
        raise ValueError(f"margin must be in (0, 100] points, got {margin}")
    pooled = comparison.pooled
    if comparison.sequential is not None:
        return _decide_sequential(
            comparison, alpha, require, max_error_rate, notes, allow_inconclusive
        )
    tables = [pooled]
    untested: list[Check] = []
    if per_task:
        tables += list(comparison.tasks)
        untested = [
            Check(
                task,
                False,
                f"{task}: not tested: all its {k} pairs were excluded for errors or timeouts"
                " (--errors exclude); no regression can be ruled out in it",
            )
            for task, k in comparison.pairing.vanished
        ]
    raw = [_p(t, require, alternative, threshold) for t in tables]
    family = holm([p for p, _ in raw]) if per_task else [raw[0][0]]
    checks = [_infrastructure(comparison, max_error_rate)]
    for t, (_, how), adjusted in zip(tables, raw, family, strict=False):
        label = "p_holm" if per_task else "p"
        checks.append(_check(t, require, alpha, adjusted, label, how))
    decided = _margin_check(
        pooled, checks[1], require, alpha, alternative, margin, allow_inconclusive
    )
    if decided is not None and decided.name == "pooled":
        checks[1] = decided  # an improvement not shown: ruled out, or inconclusive
    elif decided is not None:
        checks.insert(2, decided)
    checks += untested
    warnings = [f"the p values answer {QUESTIONS[pooled.inference]}", *notes]
    if comparison.noise is not None:
        warnings.append(comparison.noise)
    weak = underpowered(pooled, alpha, require, threshold, alternative)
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
        warnings += [
            f"per task: {w}"
            for w in (
                underpowered(t, alpha, require, threshold, alternative) for t in comparison.tasks
            )
            if w is not None
        ]
    passed = all(c.passed for c in checks)
    return GateDecision(passed, require, alpha, tuple(checks), tuple(warnings))


def _decide_sequential(
    comparison: Comparison,
    alpha: float,
    require: str,
    max_error_rate: float,
    notes: tuple[str, ...],
    allow_inconclusive: bool = False,
) -> GateDecision:
    """A candidate that stopped sequentially: the gate's verdict is the e-process's decision
    (at the run's own alpha, of its design and sidedness), never a fixed-n p value. Stopped
    without evidence either way (the budget, or every planned trial) is INCONCLUSIVE. A
    one-sided run answers the no-regression question only."""
    from evalharness.sequential import describe

    seq = comparison.sequential
    assert seq is not None
    if seq.get("alternative") == "one-sided" and require == "improvement":
        raise ValueError(
            "the candidate's sequential test was one-sided for a regression: it cannot show an"
            " improvement"
        )
    worse = seq["decision"] == "rejected" and seq["direction"] == "baseline better"
    better = seq["decision"] == "rejected" and seq["direction"] == "candidate better"
    text = describe(seq)
    if worse:
        check = Check("pooled", False, f"significant regression: {text}")
    elif better:
        what = "significant improvement" if require == "improvement" else "no regression"
        check = Check("pooled", True, f"{what}: {text}")
    elif require == "improvement":
        check = Check("pooled", False, f"INCONCLUSIVE: improvement not shown: {text}", True)
    else:  # no evidence either way: no regression is not shown to be absent
        check = Check(
            "pooled",
            allow_inconclusive,
            f"no evidence either way: {text}"
            + ("" if allow_inconclusive else "; --allow-inconclusive passes it"),
            inconclusive=True,
        )
    warnings = [sequential_question(seq), *notes]
    if seq["alpha"] != alpha:
        warnings.append(f"the sequential test ran at alpha={seq['alpha']}, not --alpha {alpha}")
    checks = (_infrastructure(comparison, max_error_rate), check)
    return GateDecision(all(c.passed for c in checks), require, alpha, checks, tuple(warnings))


def sequential_question(seq: dict[str, Any]) -> str:
    """Which question a sequential candidate's verdict answers, in words."""
    design = seq.get("design", "mixture")
    test = (
        "group-sequential test's decision (at its looks)"
        if design == "group-sequential"
        else f"sequential e-process's decision ({design})"
    )
    question = (
        "one-sided, is the candidate worse than the baseline? (the question of --require"
        " no-regression; it cannot show an improvement)"
        if seq.get("alternative", "two-sided") == "one-sided"
        else "two-sided, does either policy do better?"
    )
    return f"the verdict is the {test}: {question}, on the pooled pairs of these scenes"


def junit_xml(decision: GateDecision, suite_name: str = "evalharness.gate") -> str:
    """A JUnit XML report: one test case per check, the warnings as properties and stderr."""
    from xml.sax.saxutils import escape, quoteattr

    failures = sum(not c.passed for c in decision.checks)
    skipped = sum(c.passed and c.inconclusive for c in decision.checks)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<testsuites name={quoteattr(suite_name)} tests="{len(decision.checks)}" '
        f'failures="{failures}">',
        f'  <testsuite name={quoteattr(suite_name)} tests="{len(decision.checks)}" '
        f'failures="{failures}" errors="0" skipped="{skipped}">',
    ]
    if decision.warnings:
        lines.append("    <properties>")
        lines += [
            f'      <property name="warning" value={quoteattr(w)}/>' for w in decision.warnings
        ]
        lines.append("    </properties>")
    for c in decision.checks:
        name = quoteattr(f"{decision.require}[{c.name}]")
        if c.passed and c.inconclusive:  # allowed: neither a pass nor a failure
            lines.append(
                f'    <testcase classname="evalharness.gate" name={name}>'
                f"<skipped message={quoteattr(c.reason)}/></testcase>"
            )
        elif c.passed:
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
