"""`evalharness report`: one self-contained HTML page of a comparison (no network, no script:
inline CSS, inline SVG, figures as data URIs).

Sections: the runs' provenance; the study's results table (tasks as columns, a row per run, the
best cell of each column green and the second yellow, each p in small type, with a legend); a
forest plot of the per-task and pooled differences with their intervals; the stage table and the
per-stage tests; sweep and variance figures when given; the error summaries; the replay commands
of the first failed trials of each run (then one `--failures` command).
"""

from __future__ import annotations

import base64
import shlex
from collections.abc import Sequence
from html import escape
from pathlib import Path

from evalharness import __version__
from evalharness.compare import QUESTIONS, CompareReport
from evalharness.record.reader import Run
from evalharness.replay import REPLAY_CAMERA
from evalharness.report.cells import (
    STAGE_NOTE,
    STAGE_TEST_NOTE,
    stage_table,
    stage_test_table,
    stage_test_title,
)
from evalharness.report.html import CSS, decision_table, html_table_of, provenance, results_table

FAILED_SHOWN = 25  # replay commands listed per run (then one --failures command)


def _forest(report: CompareReport) -> str:
    """Per-task and pooled differences (other - baseline, points) with their intervals."""
    rows: list[tuple[str, float, float, float, bool]] = []
    several = len(report.comparisons) > 1
    for c in report.comparisons:
        for t in [*c.tasks, c.pooled]:
            label = f"{c.run}: {t.task}" if several else t.task
            rows.append((label, t.diff.estimate, t.diff.low, t.diff.high, t is c.pooled))
    longest = max((len(r[0]) for r in rows), default=10)
    left = int(min(700, 30 + 6.8 * longest))  # room for the labels (12 px sans-serif)
    right, top, step = 190, 30, 22
    width = left + 520 + right
    height = top + step * len(rows) + 40
    lo = min([-0.1, *(r[2] for r in rows if r[2] == r[2])])
    hi = max([0.1, *(r[3] for r in rows if r[3] == r[3])])

    def x(v: float) -> float:
        return left + (v - lo) / (hi - lo) * (width - left - right)

    parts = [
        f"<svg xmlns='http://www.w3.org/2000/svg' width='{width}' height='{height}'"
        f" viewBox='0 0 {width} {height}' role='img' aria-label='forest plot'>",
        f"<line x1='{x(0):.1f}' y1='{top - 10}' x2='{x(0):.1f}' y2='{height - 30}'"
        " stroke='#888' stroke-dasharray='4 3'/>",
    ]
    for i, (label, est, low, high, pooled) in enumerate(rows):
        y = top + step * i
        color = "#1f4e9c" if not pooled else "#000"
        weight = " font-weight='bold'" if pooled else ""
        parts.append(
            f"<text x='{left - 8}' y='{y + 4}' text-anchor='end' font-size='12'{weight}>"
            f"{escape(label)}</text>"
        )
        if low == low and high == high:
            parts.append(
                f"<line x1='{x(low):.1f}' y1='{y}' x2='{x(high):.1f}' y2='{y}' stroke='{color}'"
                " stroke-width='2'/>"
            )
        if est == est:
            parts.append(
                f"<text x='{width - right + 12}' y='{y + 4}' font-size='11'{weight}>"
                f"{100 * est:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}]</text>"
            )
            size = 6 if pooled else 4
            parts.append(
                f"<rect x='{x(est) - size:.1f}' y='{y - size}' width='{2 * size}'"
                f" height='{2 * size}' fill='{color}'/>"
            )
    axis_y = height - 24
    parts.append(
        f"<line x1='{left}' y1='{axis_y}' x2='{width - right}' y2='{axis_y}' stroke='#444'/>"
    )
    spacing = next(s for s in (0.05, 0.1, 0.2, 0.25, 0.5, 1.0) if (hi - lo) / s <= 8)
    ticks = [k * spacing for k in range(int(lo // spacing), int(hi // spacing) + 2)]
    for v in ticks:
        if lo - 1e-9 <= v <= hi + 1e-9:
            parts.append(
                f"<line x1='{x(v):.1f}' y1='{axis_y}' x2='{x(v):.1f}' y2='{axis_y + 4}'"
                " stroke='#444'/>"
                f"<text x='{x(v):.1f}' y='{axis_y + 16}' font-size='11' text-anchor='middle'>"
                f"{100 * v:+.0f}</text>"
            )
    parts.append("</svg>")
    interval = "Tango score" if report.inference == "scenes" else "cluster-robust (CR1) t"
    sequential = [c.run for c in report.comparisons if c.sequential is not None]
    if sequential:
        interval += f" (for {', '.join(sequential)}: anytime-valid confidence sequence)"
    caption = (
        f"<p class='note'>Difference in success rate, other - baseline (points), per task and"
        f" pooled (bold), with {100 * (1 - report.alpha):g}% {escape(interval)} intervals.</p>"
    )
    return "".join(parts) + caption


def _image(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return (
        f"<p><img alt='{escape(alt)}' src='data:image/png;base64,{data}'"
        " style='max-width:100%'></p>"
    )


def _failed(run: Run) -> str:
    from evalharness.analysis.failures import error_groups, format_error_groups

    frame = run.trials
    parts = []
    lines = format_error_groups(error_groups(run.records))
    if lines:
        parts.append("<pre>" + escape("\n".join(lines)) + "</pre>")
    if len(frame) == 0:
        return "".join(parts)
    failed = frame[(frame["status"] == "ok") & (~frame["success"].astype(bool))]["key"].tolist()
    path = shlex.quote(str(run.path))
    adapter = run.info["suite"]["adapter"]
    if failed and adapter == "manual":
        parts.append(f"<p>{len(failed)} failed trial(s); real-robot trials cannot be replayed.</p>")
    elif failed:
        camera = REPLAY_CAMERA.get(adapter)
        cams = f" --cameras {camera}" if camera else ""
        video = " --video videos" if camera else ""  # an mp4 of the trial beside its file
        commands = [
            f"evalharness replay {path} --trial {shlex.quote(k)} -o"
            f" {shlex.quote('replay-' + k.replace('/', '_') + '.mcap')}{cams}{video}"
            for k in failed[:FAILED_SHOWN]
        ]
        more = len(failed) - FAILED_SHOWN
        if more > 0:
            commands.append(
                f"# ... and {more} more: evalharness replay {path} --failures -o failures.mcap"
                + cams
            )
        what = "the 3D scene, steps, poses" + (
            f" and the {camera} camera, with an mp4 in videos/" if camera else ""
        )
        parts.append(
            f"<p>{len(failed)} failed trial(s); each replays bit for bit ({what}, for"
            " Foxglove):</p><pre>\n" + escape("\n".join(commands)) + "\n</pre>"
        )
    else:
        parts.append("<p>no failed trial</p>")
    return "".join(parts)


def render_page(
    report: CompareReport,
    sweep_dirs: Sequence[Path] = (),
    variance_dirs: Sequence[Path] = (),
    command: str = "",
) -> str:
    runs = [report.baseline, *report.others]
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>evalharness report: {escape(report.baseline.label)} vs"
        f" {escape(', '.join(r.label for r in report.others))}</title>",
        f"<style>{CSS}</style></head><body>",
        f"<h1>{escape(report.baseline.label)} vs"
        f" {escape(', '.join(r.label for r in report.others))}</h1>",
        f"<p class='note'>evalharness {escape(__version__)}"
        + (f"; <code>{escape(command)}</code>" if command else "")
        + f". The p values answer: {escape(QUESTIONS[report.inference])}.</p>",
        "<h2 id='runs'>Runs</h2>",
        provenance(runs),
        "<h2 id='results'>Results</h2>",
        results_table(report),
    ]
    for c in report.comparisons:
        pairing = c.pairing
        if c.noise is not None:
            parts.append(f"<p class='note noise'><b>Noise:</b> {escape(c.noise)}</p>")
        parts.append(
            f"<p class='note'>{escape(c.run)}: {len(pairing.frame)} paired trials; errors/timeouts"
            f" {pairing.errors_base} baseline, {pairing.errors_other} other"
            + (f" ({pairing.excluded} pairs excluded)" if pairing.excluded else " (failures)")
            + (
                f"; dropped {pairing.dropped_base} + {pairing.dropped_other} unpaired"
                if pairing.dropped_base or pairing.dropped_other
                else ""
            )
            + "</p>"
        )
        parts.append(decision_table(c))
    parts += ["<h2 id='forest'>Differences</h2>", _forest(report)]
    if report.stages:
        headers, body = stage_table(report.stages)
        parts += ["<h2 id='stages'>Stages</h2>", html_table_of(headers, body)]
        parts.append(f"<p class='note'>{escape(STAGE_NOTE[0].upper() + STAGE_NOTE[1:])}</p>")
        for test in report.stage_tests:
            headers, body = stage_test_table(test)
            parts += [
                f"<p><b>{escape(stage_test_title(test))}</b></p>",
                html_table_of(headers, body),
            ]
        if report.stage_tests:
            parts.append(
                f"<p class='note'>{escape(STAGE_TEST_NOTE[0].upper() + STAGE_TEST_NOTE[1:])}</p>"
            )
    figures = [(d, "sweep.png", "checkpoint sweep") for d in sweep_dirs]
    figures += [(d, "variance.png", "variance study") for d in variance_dirs]
    if figures:
        parts.append("<h2 id='figures'>Studies</h2>")
        for directory, name, what in figures:
            parts.append(f"<p><b>{escape(what)}</b>: {escape(str(directory))}</p>")
            parts.append(_image(directory / name, what))
    parts.append("<h2 id='failures'>Errors and failed trials</h2>")
    for run in runs:
        parts.append(f"<h3>{escape(run.label)}</h3>{_failed(run)}")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def check_figures(sweep_dirs: Sequence[Path], variance_dirs: Sequence[Path]) -> None:
    from evalharness.errors import EvalHarnessError

    for directory, name in [
        *((d, "sweep.png") for d in sweep_dirs),
        *((d, "variance.png") for d in variance_dirs),
    ]:
        if not (directory / name).is_file():
            raise EvalHarnessError(f"{directory} has no {name} (made by `evalharness {name[:-4]}`)")
