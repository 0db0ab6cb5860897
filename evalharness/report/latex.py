"""The comparison as a LaTeX (booktabs) table in the study's style, laid out to fit a page.

Contract (README, "compare --format latex"; the tests compile it with pdflatex):
* one cell per (run, task) and the pooled rate: the success rate in % on the first line, its
  interval on the second in small type, and for a run other than the baseline its primary p
  against the baseline and, in brackets, the Holm-adjusted p on a third (the pooled cell: its
  own p only); per task the best rate bold on green, the second underlined on yellow; a run
  that stopped sequentially shows "seq" for its p (no fixed-n p, as the text table) and its
  intervals are anytime-valid confidence sequences (the caption says so);
* tasks (and "Pooled", after a rule) down the rows and runs across the columns, unless there
  are more runs than rows that would make: then runs down the rows and tasks across;
* a table still wider than the line is scaled down to the line width (graphicx's
  \\resizebox), never up;
* the first lines are comments naming the preamble lines the table needs, standard packages
  only (booktabs, graphicx, xcolor with its table option, which loads colortbl), one per line
  after "%   "; every name from the runs is escaped.
"""

from __future__ import annotations

from evalharness.compare import QUESTIONS, CompareReport, TableResult
from evalharness.report.cells import SEQUENTIAL_INTERVALS, fmt_p, primary_p

PREAMBLE = (
    r"\usepackage{booktabs}",
    r"\usepackage{graphicx}",
    r"\usepackage[table]{xcolor}",
    r"\definecolor{best}{HTML}{C8EFC0}",
    r"\definecolor{second}{HTML}{FBF1B3}",
)

_SPECIAL = {
    "\\": r"\textbackslash{}",
    "{": r"\{",
    "}": r"\}",
    "$": r"\$",
    "&": r"\&",
    "#": r"\#",
    "%": r"\%",
    "_": r"\_",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "<": r"\textless{}",
    ">": r"\textgreater{}",
    "|": r"\textbar{}",
}


def _latex_escape(text: str) -> str:
    """`text` as LaTeX text: every character that TeX would read as markup, or print as another
    glyph in the default font encoding (<, >, |), spelled out."""
    return "".join(_SPECIAL.get(ch, ch) for ch in text)


def _cell(lines: list[str], mark: str) -> str:
    """One table cell: `lines` stacked and centred (a nested tabular), coloured by `mark`."""
    stack = r"\begin{tabular}[c]{@{}c@{}}" + r"\\".join(lines) + r"\end{tabular}"
    return (r"\cellcolor{" + mark + "}" if mark else "") + stack


def _cells(report: CompareReport) -> list[list[str]]:
    """cells[i][j]: run i (the baseline first) on task j (the pooled rate last)."""
    runs = [report.baseline, *report.others]
    tables: list[list[TableResult]] = []
    for i, _ in enumerate(runs):
        c = report.comparisons[max(0, i - 1)]
        tables.append([*c.tasks, c.pooled])
    rates = [
        [t.rate_base.estimate if i == 0 else t.rate_other.estimate for t in row]
        for i, row in enumerate(tables)
    ]
    last = len(tables[0]) - 1 if tables else 0
    out = []
    for i, row in enumerate(tables):
        cells = []
        for j, t in enumerate(row):
            ranked = sorted({round(r[j], 10) for r in rates}, reverse=True)
            rate, mark = f"{100 * rates[i][j]:.1f}", ""
            if len(ranked) > 1 and round(rates[i][j], 10) == ranked[0]:  # a tie of all: none
                rate, mark = rf"\textbf{{{rate}}}", "best"
            elif len(ranked) > 1 and round(rates[i][j], 10) == ranked[1]:
                rate, mark = rf"\underline{{{rate}}}", "second"
            ci = t.rate_base if i == 0 else t.rate_other
            lines = [rate, rf"{{\scriptsize [{100 * ci.low:.1f}, {100 * ci.high:.1f}]}}"]
            if i > 0 and report.comparisons[i - 1].sequential is not None:
                lines.append(r"{\scriptsize $p$: seq}")  # not valid after optional stopping
            elif i > 0:
                p = _latex_escape(primary_p(t, report.alpha))
                holm = "" if j == last else f" ({_latex_escape(fmt_p(t.p_holm))})"
                lines.append(rf"{{\scriptsize $p$={p}{holm}}}")
            cells.append(_cell(lines, mark))
        out.append(cells)
    return out


def _caption(report: CompareReport) -> str:
    esc = _latex_escape
    conf = f"{100 * (1 - report.alpha):g}"
    how = "Wilson" if report.inference == "scenes" else "cluster-robust t"
    pooled = report.comparisons[0].pooled if report.comparisons else None
    test = {
        "exact": "exact McNemar",
        "yates": "McNemar with Yates' correction",
        "midp": "mid-p McNemar",
        "chi2": "McNemar chi-square",
        "none": "McNemar (no discordant pair: p = 1)",
    }
    requested = pooled.mcnemar.requested if pooled else "auto"
    if report.inference == "scenes" and requested == "auto":
        tested = (
            "two-sided paired McNemar tests (exact below the discordant-pair threshold, Yates"
            " above; the pooled rate here: "
            + test.get(pooled.mcnemar.method if pooled else "", "McNemar")
            + ")"
        )
    elif report.inference == "scenes":
        tested = f"two-sided paired {test.get(requested, requested)} tests"
    else:
        tested = "two-sided cluster sign-flip tests over scenes"
    return (
        esc(
            f"Success rate (%) with its {conf}% {how} interval below it; per task the best rate"
            " in bold on green, the second underlined on yellow. Under the other runs' rates, "
        )
        + "$p$: "
        + esc(f"{tested} against {report.baseline.label}, and in brackets ")
        + "$p_{Holm}$"
        + esc(", Holm-adjusted across tasks (the pooled rate has its own ")
        + "$p$"
        + esc(f" only); they answer {QUESTIONS[report.inference]}")
        + _sequential_caption(report)
    )


def _sequential_caption(report: CompareReport) -> str:
    runs = [c.run for c in report.comparisons if c.sequential is not None]
    if not runs:
        return ""
    return _latex_escape(
        f". {', '.join(runs)} stopped sequentially: seq in place of its fixed-n p values (not"
        f" valid for a sample size that was not fixed); {SEQUENTIAL_INTERVALS}"
    )


def render_latex(report: CompareReport) -> str:
    """A booktabs table in a `table` float, laid out as the module docstring says, with a
    caption saying which intervals, which test, the Holm adjustment and which question the p
    values answer."""
    tasks = [t.task for t in report.comparisons[0].tasks] + ["Pooled"] if report.comparisons else []
    runs = [report.baseline, *report.others]
    cells = _cells(report)
    tasks_down = len(runs) <= len(tasks)
    if tasks_down:
        corner, across, down = "Task", [r.label for r in runs], tasks
        grid = [[cells[i][j] for i in range(len(runs))] for j in range(len(tasks))]
    else:
        corner, across, down = "Run", tasks, [r.label for r in runs]
        grid = cells
    body = []
    for k, (name, row) in enumerate(zip(down, grid, strict=True)):
        if k == 0 or (tasks_down and k == len(down) - 1):  # a rule above "Pooled" too
            body.append(r"\midrule")
        else:  # a gap between rows of cells several lines high
            body.append(r"\addlinespace[3pt]")
        body.append(" & ".join([_latex_escape(name), *row]) + r" \\")
    esc = _latex_escape
    return "\n".join(
        [
            "% evalharness compare --format latex; the preamble needs (standard packages):",
            *("%   " + line for line in PREAMBLE),
            r"\begin{table}",
            r"\centering",
            r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%",
            r"\begin{tabular}{l" + "c" * len(across) + "}",
            r"\toprule",
            " & ".join([corner, *(esc(a) for a in across)]) + r" \\",
            *body,
            r"\bottomrule",
            r"\end{tabular}}",
            rf"\caption{{{_caption(report)}}}",
            r"\end{table}",
            "",
        ]
    )
