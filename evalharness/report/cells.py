"""The cells every comparison format shares: p values and intervals as text, whether a test
can reach alpha, the stage tables and their notes (text, Markdown, LaTeX, HTML and the report
page all build their tables from these)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from evalharness.compare import StageRow, TableResult
from evalharness.report.tables import pct


def fmt_p(p: float) -> str:
    """A p value as text: 4 decimals, 3 significant digits below 0.001, and "< 1e-300" for one
    that underflowed (it is not 0: no finite sample gives p = 0)."""
    if p != p:
        return "-"
    if p < 1e-300:
        return "< 1e-300"
    return f"{p:.2e}" if p < 1e-3 else f"{p:.4f}"


def fmt_ci(low: float, high: float, scale: float = 100) -> str:
    return f"[{low * scale:.1f}, {high * scale:.1f}]"


def reachable(t: TableResult, alpha: float) -> bool:
    return t.min_p < alpha


def primary_p(t: TableResult, alpha: float) -> str:
    """The primary p, or why there is none: a test that cannot reach alpha prints no p."""
    if not reachable(t, alpha):
        return f"n/a ({t.n_clusters} scenes)" if t.inference == "population" else fmt_p(t.p_value)
    return fmt_p(t.p_value)


def stage_table(rows: Sequence[StageRow]) -> tuple[list[str], list[list[str]]]:
    names = [name for name, _ in rows[0].stages]
    headers = [
        "run",
        "n",
        *[f"{n} | {names[i - 1]}" if i else n for i, n in enumerate(names)],
        "overall (product)",
        "success",
    ]
    body = [
        [r.run, str(r.n), *[pct(v) for _, v in r.stages], pct(r.overall), pct(r.success)]
        for r in rows
    ]
    return headers, body


NOT_VALID = "not valid (sequential run)"

SEQUENTIAL_INTERVALS = (
    "intervals of a sequential run are anytime-valid confidence sequences (rates: the"
    " Beta(1/2, 1/2) mixture; diff: discordance at alpha/10 x share at 9 alpha/10), valid at its"
    " data-dependent stop, where fixed-n Wilson, Tango and cluster-robust intervals are not"
)


def stage_test_table(test: Any) -> tuple[list[str], list[list[str]]]:
    headers = [
        "stage",
        "reached: baseline %",
        "other %",
        "p",
        "chain: pairs",
        "baseline %",
        "other %",
        "p",
    ]
    body = []
    for (name, rb, ro, t), (_, k, cb, co, tc) in zip(test.reached, test.chain, strict=True):
        label = "success (overall)" if name == "success" else name
        p, pc = (
            (NOT_VALID, NOT_VALID)
            if test.sequential  # its sample size was not fixed
            else (f"{fmt_p(t.p_value)} ({t.method})", f"{fmt_p(tc.p_value)} ({tc.method})")
        )
        body.append(
            [
                label,
                pct(rb),
                pct(ro),
                p,
                str(k),
                pct(cb),
                pct(co),
                pc,
            ]
        )
    return headers, body


STAGE_TEST_NOTE = (
    "paired McNemar per stage against the baseline, over the n paired trials that report every"
    " stage flag; reached: the trials that reached this stage and every earlier one"
    " (unconditional; success = overall); chain: the stage given the previous one, tested over"
    " the pairs in which both runs reached the previous stage (the conditional chain)."
)


def stage_test_title(test: Any) -> str:
    seq = "; a sequential run: fixed-n p values not valid" if test.sequential else ""
    return f"stage tests: {test.run} vs baseline (n = {test.n} paired trials{seq})"


STAGE_NOTE = (
    "each stage rate is conditional on the previous stage (x | y: P(x given y)); n: the paired"
    " trials that report every stage flag (tasks without one of the flags are left out);"
    " overall = the product of the chain = trials that reached every stage and succeeded / n;"
    " success: all successes of the same n trials, including any that skipped a flag."
)
