"""HTML building blocks of the comparison page and of `evalharness report`: the style sheet, a
table, the runs' provenance and the highlighted results table (tasks as columns)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from html import escape

from evalharness.compare import QUESTIONS, CompareReport, Comparison, TableResult
from evalharness.record.reader import Run
from evalharness.report.cells import SEQUENTIAL_INTERVALS, primary_p, reachable
from evalharness.report.tables import pct

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;
max-width:1200px;color:#222;line-height:1.4}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:2em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.8em 0;font-size:.92em}
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right;vertical-align:top}
td:first-child,th:first-child{text-align:left}
th{background:#f4f4f4;overflow-wrap:normal;word-break:normal;hyphens:none;min-width:4em}
code{overflow-wrap:anywhere}
td.best{background:#c8efc0;font-weight:600}td.second{background:#fbf1b3}
small{color:#555}
.legend span{display:inline-block;padding:0 .6em;margin-right:.6em;border:1px solid #ccc}
.legend .best{background:#c8efc0}.legend .second{background:#fbf1b3}
code{background:#f6f6f6;padding:0 .25em;font-size:.9em}
pre{background:#f6f6f6;padding:.5em;overflow-x:auto;font-size:.85em}
.note{color:#555;font-size:.9em}
table.prov td,table.prov th{text-align:left}.nw{white-space:nowrap}
"""


def header(text: str) -> str:
    """A column header that breaks only between words: after `_`, `-`, `/` (LIBERO's long task
    names), never inside one."""
    out = escape(text)
    for sep in ("_", "-", "/"):
        out = out.replace(sep, sep + "<wbr>")
    return out


def html_table_of(
    headers: Sequence[str], rows: Sequence[Sequence[str]], raw: bool = False, cls: str = ""
) -> str:
    head = "".join(f"<th>{header(h)}</th>" for h in headers)
    body = "".join(
        "<tr>" + "".join(f"<td>{c if raw else escape(str(c))}</td>" for c in row) + "</tr>"
        for row in rows
    )
    attr = f" class='{cls}'" if cls else ""
    return f"<table{attr}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def provenance(runs: Sequence[Run]) -> str:
    rows = []
    for run in runs:
        info = run.info
        pol = info["policy"]
        args = json.dumps(pol.get("args") or {}, sort_keys=True)
        digest = pol.get("checkpoint_digest") or ""
        suite = info["suite"]
        versions = "<br>".join(
            f"<span class='nw'>{escape(k)} {escape(str(v))}</span>"
            for k, v in info.get("versions", {}).items()
        )
        rows.append(
            [
                escape(run.label),
                f"<code>{escape(pol['spec'])}</code><br><small>{escape(args)}</small>",
                escape(pol.get("checkpoint") or "-")
                + (f"<br><small>{escape(digest[:23])}</small>" if digest else ""),
                f"{escape(suite['name'])}<br><small>{escape(suite['manifest_digest'][:23])}"
                f"</small>",
                escape(str(info.get("seed"))),
                f"<small>{versions}</small>",
                f"<small><code>{escape(info.get('command') or '')}</code></small>",
                f"{escape(info.get('started_at') or '')}<br><small>{escape(run.state())}</small>",
            ]
        )
    headers = ["run", "policy", "checkpoint", "suite", "seed", "versions", "command", "started"]
    return html_table_of(headers, rows, raw=True, cls="prov")


def ranks(values: Sequence[float]) -> list[str]:
    """'best' / 'second' / '' per value (the highest, the next distinct value); nothing when
    every value is the same (a tie of all, e.g. 0.0 everywhere, has no best)."""
    distinct = sorted({v for v in values if v == v}, reverse=True)
    marks = {}
    if len(distinct) > 1:
        marks[distinct[0]] = "best"
    if len(distinct) > 1:
        marks[distinct[1]] = "second"
    return [marks.get(v, "") for v in values]


def results_table(report: CompareReport) -> str:
    """The study's layout: tasks as columns, a row per run, p in small type."""
    first = report.comparisons[0]
    tasks = [t.task for t in first.tasks]
    columns = [*tasks, "pooled"]

    def row_of(c: Comparison) -> dict[str, TableResult]:
        return {**{t.task: t for t in c.tasks}, "pooled": c.pooled}

    tables = [row_of(c) for c in report.comparisons]
    base_rates = [
        tables[0][col].rate_base.estimate if col in tables[0] else float("nan") for col in columns
    ]
    rows: list[list[float]] = [base_rates]
    for table in tables:
        rows.append([table[c].rate_other.estimate if c in table else float("nan") for c in columns])
    marks = [ranks([r[j] for r in rows]) for j in range(len(columns))]
    html = ["<table><thead><tr><th>run</th>"]
    html += [f"<th>{header(c)}</th>" for c in columns]
    html.append("</tr></thead><tbody>")
    labels = [report.baseline.label, *(c.run for c in report.comparisons)]
    for i, (label, rates) in enumerate(zip(labels, rows, strict=True)):
        html.append(f"<tr><td>{escape(label)}{' (baseline)' if i == 0 else ''}</td>")
        for j, col in enumerate(columns):
            mark = marks[j][i]
            cls = f" class='{mark}'" if mark else ""
            cell = pct(rates[j])
            source = tables[0].get(col) if i == 0 else tables[i - 1].get(col)
            if source is not None:  # the rate's interval, as the LaTeX table has it
                ci = source.rate_base if i == 0 else source.rate_other
                cell += f"<br><small>[{pct(ci.low)}, {pct(ci.high)}]</small>"
            if i > 0 and col in tables[i - 1]:
                t = tables[i - 1][col]
                if report.comparisons[i - 1].sequential is not None:
                    # a sequential run: fixed-n p values are not valid after optional stopping
                    cell += " <small>(seq)</small>"
                else:
                    decided = t.p_value if col == "pooled" else t.p_holm
                    star = "*" if reachable(t, report.alpha) and decided < report.alpha else ""
                    cell += f" <small>(p={escape(primary_p(t, report.alpha))}{star})</small>"
            html.append(f"<td{cls}>{cell}</td>")
        html.append("</tr>")
    html.append("</tbody></table>")
    question = QUESTIONS[report.inference]
    test = first.pooled.p_method or first.pooled.mcnemar.method
    html.append(
        "<p class='legend'><span class='best'>best</span><span class='second'>second</span>"
        f" success rate (%) per task and pooled, with its {100 * (1 - report.alpha):g}%"
        f" interval ({'Wilson' if report.inference == 'scenes' else 'cluster-robust t'});"
        " (p=...) the paired p against the baseline"
        f" ({escape(test)} for the pooled row of the first comparison), answering"
        f" {escape(question)}; * significant at alpha={report.alpha} (tasks: after Holm; the"
        " pooled cell: its own p); (seq): a sequential run, whose fixed-n p is not valid."
        + (
            f" The {escape(SEQUENTIAL_INTERVALS)}."
            if any(c.sequential is not None for c in report.comparisons)
            else ""
        )
        + "</p>"
    )
    return "".join(html)


def decision_table(c: Comparison) -> str:
    """A sequential run's decision in full (empty for another run): decision, direction, E
    (or Z), alpha, design, sidedness, trials fed, discordant pairs, the baseline's wins and
    the pairs excluded."""
    seq = c.sequential
    if seq is None:
        return ""
    from evalharness.sequential import GROUP, describe_design

    group = seq.get("design") == GROUP
    evidence = ("Z", seq.get("z")) if group else ("E", seq.get("e_value"))
    rows = [
        ("decision", seq["decision"]),
        ("direction", seq.get("direction") or "none (no evidence either way)"),
        (evidence[0], "-" if evidence[1] is None else f"{evidence[1]:.4g}"),
        ("alpha", f"{seq['alpha']:g}"),
        ("design", describe_design(seq) or "mixture (Beta(1/2, 1/2)), a look after every pair"),
        ("sidedness", seq.get("alternative", "two-sided")),
        ("trials fed", str(seq["trials"])),
        ("discordant pairs", str(seq["discordant"])),
        ("baseline wins", str(seq["baseline_wins"])),
        ("excluded (error/timeout)", str(seq["excluded"])),
    ]
    return f"<p><b>{escape(c.run)}: sequential decision</b></p>" + html_table_of(
        ["", "value"], [list(r) for r in rows], cls="prov decision"
    )
