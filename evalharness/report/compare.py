"""Rendering comparisons: terminal table, Markdown, CSV, JSON and HTML; LaTeX in latex.py."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from typing import Any

from evalharness.compare import CompareReport, Comparison, TableResult
from evalharness.record.reader import Run
from evalharness.report.cells import (
    NOT_VALID,
    SEQUENTIAL_INTERVALS,
    STAGE_NOTE,
    STAGE_TEST_NOTE,
    fmt_ci,
    fmt_p,
    primary_p,
    reachable,
    stage_table,
    stage_test_table,
    stage_test_title,
)
from evalharness.report.latex import render_latex
from evalharness.report.tables import md_table, pct, render

FORMATS = ("table", "md", "latex", "csv", "json", "html")


def _describe_run(run: Run) -> str:
    pol = run.info["policy"]
    args = pol.get("args") or {}
    spec = pol["spec"] + (
        " {" + ", ".join(f"{k}={v!r}" for k, v in args.items()) + "}" if args else ""
    )
    ck = f" @ {pol['checkpoint']}" if pol.get("checkpoint") else ""
    state = "" if run.complete and not run.missing else f"; {run.state()}"
    return f"{run.label} ({spec}{ck}, {len(run.trials)} trials{state})"


def _notes(c: Comparison) -> list[str]:
    p = c.pairing
    notes = [f"paired trials: {len(p.frame)}"]
    if p.dropped_base or p.dropped_other:
        notes.append(f"dropped (unpaired): {p.dropped_base} baseline, {p.dropped_other} other")
    notes.append(
        f"errors/timeouts: {p.errors_base} baseline, {p.errors_other} other"
        + (f" ({p.excluded} pairs excluded)" if p.excluded else " (counted as failures)")
    )
    notes += [
        f"NOT TESTED: task {task}: all its {n} pairs excluded (error/timeout on a side)"
        for task, n in p.vanished
    ]
    if c.noise is not None:
        notes.append("NOISE: " + c.noise)
    if c.sequential is not None:
        from evalharness.sequential import describe

        notes.append(
            "SEQUENTIAL: " + describe(c.sequential) + "; the p columns show 'seq': fixed-n"
            " p values are not valid for a run whose sample size was not fixed; the intervals"
            " (CS) are anytime-valid confidence sequences"
        )
    return notes


def _headers(report: CompareReport, c: Comparison | None = None) -> list[str]:
    conf = f"{100 * (1 - report.alpha):g}%"
    scenes = report.inference == "scenes"
    sequential = c is not None and c.sequential is not None
    rate = f"[{conf} {'CS' if sequential else 'Wilson' if scenes else 'CR-t'}]"
    return [
        "task",
        "n",
        f"baseline % {rate}",
        f"other % {rate}",
        "a",
        "b",
        "c",
        "d",
        f"diff pts [{conf} {'CS' if sequential else 'Tango' if scenes else 'CR-t'}]",
        "p (these scenes)" if scenes else "p (population)",
        "test",
        "p_holm",
        "p_mcnemar" if not scenes else "p_obu",
        "p_flip" if scenes else "scenes",
    ]


def _row(t: TableResult, alpha: float, pooled: bool = False) -> list[str]:
    # the star follows the decision the report supports: Holm across tasks, the raw p pooled
    decided = t.p_value if pooled else t.p_holm
    mark = "*" if reachable(t, alpha) and decided < alpha else ""
    scenes = t.inference == "scenes"
    return [
        t.task,
        str(t.n),
        f"{pct(t.rate_base.estimate)} {fmt_ci(t.rate_base.low, t.rate_base.high)}",
        f"{pct(t.rate_other.estimate)} {fmt_ci(t.rate_other.low, t.rate_other.high)}",
        str(t.a),
        str(t.b),
        str(t.c),
        str(t.d),
        f"{100 * t.diff.estimate:+.1f} {fmt_ci(t.diff.low, t.diff.high)}",
        primary_p(t, alpha) + mark,
        t.p_method,
        fmt_p(t.p_holm) if reachable(t, alpha) else "-",
        fmt_p(t.p_clustered) if scenes else fmt_p(t.mcnemar.p_value),
        fmt_p(t.clustered_p("sign-flip")) if scenes else str(t.n_clusters),
    ]


def _rows(report: CompareReport, c: Comparison) -> list[list[str]]:
    rows = [*(_row(t, report.alpha) for t in c.tasks), _row(c.pooled, report.alpha, True)]
    if c.sequential is not None:  # no fixed-n p for a run whose sample size was not fixed
        for row in rows:
            row[9], row[11] = "seq", "seq"
            row[12] = row[13] = "-" if report.inference == "scenes" else row[12]
    return rows


def footnote(report: CompareReport) -> str:
    """What the table's columns are, and which question its p answers."""
    text = _fixed_footnote(report)
    sequential = [c.sequential is not None for c in report.comparisons]
    if all(sequential):  # no fixed-n interval is printed: the sentence on them goes
        text = text.replace(_FIXED_INTERVALS, "").replace(_FIXED_CR1, "")
    elif any(sequential):
        text = text.replace(" Rates: Wilson", " Rates of a fixed-n run: Wilson")
        text = text.replace(
            " Intervals: cluster-robust", " Intervals of a fixed-n run: cluster-robust"
        )
    if any(sequential):
        text += " CS: " + SEQUENTIAL_INTERVALS + "."
    return text


_FIXED_INTERVALS = (
    " Rates: Wilson intervals; diff: Tango's score interval, which inverts the uncorrected score"
    " test, not the exact or Yates p printed (the two can disagree near alpha)."
)
_FIXED_CR1 = " Intervals: cluster-robust (CR1) t intervals over scenes."


def _fixed_footnote(report: CompareReport) -> str:
    from evalharness.compare import QUESTIONS

    a = report.alpha
    common = (
        f" a: both succeed, b: only baseline, c: only other, d: both fail. * = significant at"
        f" alpha={a} after Holm across tasks (the pooled row: its own p). p_holm '-': that"
        f" task's test cannot reach alpha={a} with its pairs whatever the outcome (its smallest"
        " possible p is not below alpha), so no adjusted p is shown (the JSON keeps it). diff:"
        " other - baseline."
    )
    if report.inference == "scenes":
        return (
            f"p answers {QUESTIONS['scenes']}" + common + _FIXED_INTERVALS + " Other tests on"
            " scenes (not for this question): p_obu Obuchowski (chi-square; conservative with"
            " few scenes), p_flip cluster sign-flip permutation."
        )
    need = next(k for k in range(1, 64) if 2.0 / 2**k < a)
    return (
        f"p answers {QUESTIONS['population']}"
        + common
        + _FIXED_CR1
        + f" A sign-flip p needs at least {need} scenes to reach alpha={a}"
        " (its smallest value is 2 / 2^K); with fewer it is shown as n/a. p_mcnemar: the"
        " conditional test of these scenes, for reference."
    )


def _stage_scope(report: CompareReport) -> str:
    covered = report.stages[0].tasks
    all_tasks = [t.task for t in report.comparisons[0].tasks] if report.comparisons else []
    left = [t for t in all_tasks if t not in covered]
    text = f"stage table over {', '.join(covered)}"
    if left:
        text += f"; not in it (a stage flag missing): {', '.join(left)}"
    return text + "; - = no trial reached the previous stage."


def render_text(report: CompareReport) -> str:
    out = [f"baseline: {_describe_run(report.baseline)}"]
    for run, c in zip(report.others, report.comparisons, strict=True):
        out += ["", f"other:    {_describe_run(run)}", *(f"  {n}" for n in _notes(c)), ""]
        out.append(render(_headers(report, c), _rows(report, c), align="lrrrrrrrrrlrrr"))
    out.append("")
    out.append(footnote(report))
    if report.stages:
        headers, body = stage_table(report.stages)
        out += [
            "",
            "stages:",
            render(headers, body, align="l" + "r" * (len(headers) - 1)),
            STAGE_NOTE,
            _stage_scope(report),
        ]
    for test in report.stage_tests:
        headers, body = stage_test_table(test)
        out += [
            "",
            stage_test_title(test) + ":",
            render(headers, body, align="l" + "r" * (len(headers) - 1)),
        ]
    if report.stage_tests:
        out.append(STAGE_TEST_NOTE)
    return "\n".join(out)


def render_markdown(report: CompareReport) -> str:
    out = [f"**Baseline:** {_describe_run(report.baseline)}"]
    for run, c in zip(report.others, report.comparisons, strict=True):
        out += ["", f"### {_describe_run(run)}", "", *(f"- {n}" for n in _notes(c)), ""]
        out.append(md_table(_headers(report, c), _rows(report, c)))
    out += ["", footnote(report)]
    if report.stages:
        headers, body = stage_table(report.stages)
        out += [
            "",
            "**Stages**",
            "",
            md_table(headers, body),
            "",
            STAGE_NOTE[0].upper() + STAGE_NOTE[1:],
            "",
            _stage_scope(report)[0].upper() + _stage_scope(report)[1:],
        ]
    for test in report.stage_tests:
        headers, body = stage_test_table(test)
        out += ["", f"**{stage_test_title(test)[0].upper() + stage_test_title(test)[1:]}**"]
        out += ["", md_table(headers, body)]
    if report.stage_tests:
        out += ["", STAGE_TEST_NOTE[0].upper() + STAGE_TEST_NOTE[1:]]
    return "\n".join(out) + "\n"


def _html_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    from html import escape

    head = "".join(f"<th>{escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def render_html(report: CompareReport) -> str:
    """A standalone HTML page with the same tables as the Markdown report, plus the runs'
    provenance and the highlighted results table of `evalharness report`."""
    from html import escape

    from evalharness.report.html import CSS, decision_table, provenance, results_table

    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>evalharness compare"
        "</title><style>body{font-family:sans-serif}table{border-collapse:collapse;"
        "margin:1em 0}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
        "td:first-child,th:first-child{text-align:left}</style></head><body>",
        f"<style>{CSS}</style>",
        f"<p><b>Baseline:</b> {escape(_describe_run(report.baseline))}</p>",
        provenance([report.baseline, *report.others]),
        results_table(report) if report.comparisons else "",
    ]
    for run, c in zip(report.others, report.comparisons, strict=True):
        parts.append(
            f"<h3>{escape(_describe_run(run))}</h3><ul>"
            + "".join(f"<li>{escape(n)}</li>" for n in _notes(c))
            + "</ul>"
            + decision_table(c)
        )
        parts.append(_html_table(_headers(report, c), _rows(report, c)))
    parts.append(f"<p>{escape(footnote(report))}</p>")
    if report.stages:
        headers, body = stage_table(report.stages)
        parts.append("<p><b>Stages</b></p>")
        parts.append(_html_table(headers, body))
        parts.append(f"<p>{escape(STAGE_NOTE[0].upper() + STAGE_NOTE[1:])}</p>")
        parts.append(f"<p>{escape(_stage_scope(report))}</p>")
    for test in report.stage_tests:
        headers, body = stage_test_table(test)
        parts.append(f"<p><b>{escape(stage_test_title(test))}</b></p>")
        parts.append(_html_table(headers, body))
    if report.stage_tests:
        parts.append(f"<p>{escape(STAGE_TEST_NOTE[0].upper() + STAGE_TEST_NOTE[1:])}</p>")
    return "\n".join([*parts, "</body></html>", ""])


def render_csv(report: CompareReport) -> str:
    """One row per (run, task): counts, rates and intervals, the difference and its interval,
    every p value (primary, Holm, McNemar, clustered) and which question the primary answers."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    fields = [
        "baseline",
        "run",
        "task",
        "inference",
        "n",
        "a",
        "b",
        "c",
        "d",
        "success_baseline",
        "ci_baseline_low",
        "ci_baseline_high",
        "success_other",
        "ci_other_low",
        "ci_other_high",
        "ci_method",
        "diff",
        "diff_low",
        "diff_high",
        "diff_ci_method",
        "p_value",
        "p_method",
        "p_holm",
        "min_attainable_p",
        "scenes",
        "statistic",
        "p_mcnemar",
        "method",
        "p_obuchowski",
        "p_durkalski",
        "p_signflip",
    ]
    writer.writerow(fields)
    for run, c in zip(report.others, report.comparisons, strict=True):
        for t in [*c.tasks, c.pooled]:
            writer.writerow(
                [
                    report.baseline.label,
                    run.label,
                    t.task,
                    t.inference,
                    t.n,
                    t.a,
                    t.b,
                    t.c,
                    t.d,
                    t.rate_base.estimate,
                    t.rate_base.low,
                    t.rate_base.high,
                    t.rate_other.estimate,
                    t.rate_other.low,
                    t.rate_other.high,
                    t.rate_base.method,
                    t.diff.estimate,
                    t.diff.low,
                    t.diff.high,
                    t.diff.method,
                    t.p_value,
                    t.p_method,
                    t.p_holm,
                    t.min_p,
                    t.n_clusters,
                    t.mcnemar.statistic,
                    t.mcnemar.p_value,
                    t.mcnemar.method,
                    t.clustered_p("obuchowski"),
                    t.clustered_p("durkalski"),
                    t.clustered_p("sign-flip"),
                ]
            )
    return buf.getvalue()


def _clean(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


_FIXED_N = ("p_value", "p_holm", "p_mcnemar", "p_clustered", "statistic", "clustered")


def _table_json(t: TableResult, c: Comparison) -> dict[str, Any]:
    data = t.to_json()
    if c.sequential is not None:  # not valid after optional stopping: not presented
        data.update(dict.fromkeys(_FIXED_N))
    return data


def _stage_p(test: Any, sequential: bool) -> dict[str, Any]:
    if sequential:  # a fixed-n p is not valid after optional stopping: not presented
        return {"p_value": None, "method": test.method, "valid": False, "note": NOT_VALID}
    return {"p_value": test.p_value, "method": test.method, "valid": True}


def report_json(report: CompareReport) -> dict[str, Any]:
    def run_json(run: Run) -> dict[str, Any]:
        return {
            "path": str(run.path),
            "label": run.label,
            "policy": run.info["policy"],
            "suite": run.info["suite"]["name"],
            "seed": run.info["seed"],
            "manifest_digest": run.info["suite"]["manifest_digest"],
            "noise": noise_control(run),
        }

    from evalharness.compare import QUESTIONS, noise_control

    return _clean(
        {
            "baseline": run_json(report.baseline),
            "alpha": report.alpha,
            "inference": report.inference,
            "question": QUESTIONS[report.inference],
            "comparisons": [
                {
                    "run": run_json(run),
                    "paired": len(c.pairing.frame),
                    "dropped": {
                        "baseline": c.pairing.dropped_base,
                        "other": c.pairing.dropped_other,
                    },
                    "errors": {
                        "baseline": c.pairing.errors_base,
                        "other": c.pairing.errors_other,
                        "excluded_pairs": c.pairing.excluded,
                    },
                    "sequential": c.sequential,
                    "noise_note": c.noise,
                    "tasks": [_table_json(t, c) for t in c.tasks],
                    "pooled": _table_json(c.pooled, c),
                }
                for run, c in zip(report.others, report.comparisons, strict=True)
            ],
            "stages": [
                {
                    "run": s.run,
                    "n": s.n,
                    "conditional": dict(s.stages),
                    "overall": s.overall,
                    "success": s.success,
                }
                for s in report.stages
            ],
            "stage_tests": [
                {
                    "run": t.run,
                    "n": t.n,
                    "reached": [
                        {
                            "stage": name,
                            "rate_baseline": rb,
                            "rate_other": ro,
                            "b": test.b,
                            "c": test.c,
                            **_stage_p(test, t.sequential),
                        }
                        for name, rb, ro, test in t.reached
                    ],
                    "chain": [
                        {
                            "stage": name,
                            "pairs": k,
                            "rate_baseline": cb,
                            "rate_other": co,
                            "b": test.b,
                            "c": test.c,
                            **_stage_p(test, t.sequential),
                        }
                        for name, k, cb, co, test in t.chain
                    ],
                }
                for t in report.stage_tests
            ],
        }
    )


def render_report(report: CompareReport, fmt: str) -> str:
    if fmt == "table":
        return render_text(report)
    if fmt == "md":
        return render_markdown(report)
    if fmt == "latex":
        return render_latex(report)
    if fmt == "csv":
        return render_csv(report)
    if fmt == "html":
        return render_html(report)
    if fmt == "json":
        return json.dumps(report_json(report), indent=2) + "\n"
    raise ValueError(f"unknown format {fmt!r}")
