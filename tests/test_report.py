"""`evalharness report`: a self-contained HTML page of a real comparison, rendered by headless
Chromium (Debian's `chromium`, which the README's test command installs): the DOM holds what the
page promises, the page logs no console error, and a replay command it lists reproduces its
trial."""

from __future__ import annotations

import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest
from conftest import run_cli

from evalharness.record.reader import read_run


def chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    assert path, "headless Chromium is part of the test setup (README): apt-get install chromium"
    return path


def render(page: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            chromium(),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--enable-logging=stderr",
            "--v=0",
            *extra,
            page.resolve().as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )


class _Dom(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    runs = []
    for noise in ("0", "1.0"):
        out = tmp / f"oracle-{noise}.mcap"
        proc = run_cli(
            "run",
            "--policy",
            "plugin:oracle",
            "--policy-arg",
            f"noise_std={noise}",
            "--suite",
            "smoke",
            "-o",
            str(out),
            "--quiet",
        )
        assert proc.returncode == 0, proc.stderr
        runs.append(out)
    html = tmp / "report.html"
    proc = run_cli("report", str(runs[0]), str(runs[1]), "-o", str(html))
    assert proc.returncode == 0, proc.stderr
    return html, runs


def test_the_page_renders_without_console_errors_and_holds_every_section(page):
    html, runs = page
    proc = render(html, "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line]
    assert console == []
    dom = _Dom()
    dom.feed(proc.stdout)
    ids = {a.get("id") for _, a in dom.tags}
    assert {"runs", "results", "forest", "stages", "failures"} <= ids
    text = " ".join(dom.text)
    frame = read_run(runs[1]).trials
    tasks = read_run(runs[1]).info["suite"]["tasks"]  # in the scenario's order
    # provenance: each run's policy and arguments, suite, manifest, seed, versions, command
    for run in runs:
        info = read_run(run).info
        assert info["suite"]["manifest_digest"][:23] in text
        assert info["versions"]["mujoco"] in text
    assert "plugin:oracle" in text and '"noise_std": 1.0' in text
    # the results table: tasks as columns, best green / second yellow, p in small type, legend
    classes = [a.get("class") for t, a in dom.tags if t == "td"]
    assert "best" in classes
    headers = [h.replace("<wbr>", "") for h in re.findall(r"<th>(.*?)</th>", proc.stdout)]
    assert headers[headers.index("run", 1) + 1 : headers.index("run", 1) + 2 + len(tasks)] == [
        *tasks,
        "pooled",
    ]
    assert "(p=" in text and "best" in text and "second" in text
    # every rate with its interval, as the LaTeX table; headers break between words only
    results = proc.stdout[proc.stdout.index('id="results"') :]
    results = results[: results.index("</table>")]
    assert results.count("<br><small>[") == 2 * (len(tasks) + 1)
    assert (
        "reach-<wbr>v3" in proc.stdout
        and "overflow-wrap:anywhere;min-width" not in html.read_text()
    )
    # the forest plot: one marker per task and the pooled row
    assert sum(1 for t, _ in dom.tags if t == "rect") == len(tasks) + 1
    # every failed trial of the noisy run has its replay command
    failed = frame[(frame["status"] == "ok") & ~frame["success"].astype(bool)]["key"]
    assert len(failed) > 0
    for key in failed:
        assert f"--trial {key}" in text
    assert "--cameras corner" in text and "the corner camera" in text  # what Foxglove shows
    assert "--video videos" in text  # and an mp4 of each failure
    # self-contained: nothing loaded from anywhere
    assert not re.search(r"(src|href)=['\"]?(https?:|//)", html.read_text())
    assert "<script" not in html.read_text()


def test_a_listed_replay_command_reproduces_its_trial(page, tmp_path):
    html, _ = page
    from html import unescape

    command = next(
        unescape(line)
        for line in html.read_text().splitlines()
        if line.startswith("evalharness replay ")
    )
    args = command.split()[1:]
    out = tmp_path / "r.mcap"
    args[args.index("-o") + 1] = str(out)
    args[args.index("--video") + 1] = str(tmp_path / "videos")
    proc = run_cli(*args)
    assert proc.returncode == 0, proc.stderr  # 0 = the replayed outcome equals the recorded one
    assert out.exists()
    key = args[args.index("--trial") + 1]
    assert [p.name for p in (tmp_path / "videos").glob("*.mp4")] == [
        f"{key.replace('/', '_')}-corner-failure.mp4"
    ]


def test_the_page_renders_to_a_screenshot(page, tmp_path):
    html, _ = page
    shot = tmp_path / "shot.png"
    proc = render(html, f"--screenshot={shot}", "--window-size=1280,1600", "--hide-scrollbars")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000


def test_report_refuses_bad_output_and_missing_figures(page, tmp_path):
    _, runs = page
    proc = run_cli("report", str(runs[0]), str(runs[1]), "-o", str(tmp_path / "r.pdf"))
    assert proc.returncode == 2 and "-o must be an .html file" in proc.stderr
    proc = run_cli(
        "report",
        str(runs[0]),
        str(runs[1]),
        "-o",
        str(tmp_path / "r.html"),
        "--sweep",
        str(tmp_path),
    )
    assert proc.returncode == 2 and "has no sweep.png" in proc.stderr


def test_compare_html_has_the_legend_provenance_and_highlighting(page):
    _, runs = page
    proc = run_cli("compare", str(runs[0]), str(runs[1]), "--format", "html")
    assert proc.returncode == 0, proc.stderr
    html = proc.stdout
    assert "<table class='prov'>" in html and "class='best'" in html
    assert "a: both succeed, b: only baseline, c: only other, d: both fail" in html
    assert "p_obu Obuchowski" in html  # the clustered p is explained


def test_the_page_summarises_the_failed_trials(tmp_path, cli):
    """A run with error trials: the page lists their messages with counts (the summary was
    computed from records the report never read, so it was always empty)."""
    from helpers import write_run

    base, other = tmp_path / "base.mcap", tmp_path / "other.mcap"
    write_run(base, lambda t: (True, "ok"))
    write_run(other, lambda t: (True, "error" if t.key.episode == 0 else "ok"))
    out = tmp_path / "page.html"
    proc = cli("report", str(base), str(other), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    assert "failed trials: 8 (1 distinct error message(s))" in text and "ERROR boom" in text


def test_the_forest_plot_draws_each_difference_where_its_numbers_say(tmp_path, cli):
    """Read the numbers off the page: on reach-v3 the candidate gains 50 points, on push-v3 it
    loses 25, pooled +12.5 (the rates are set here). Each row's printed difference is that, and
    its marker sits at that value on the plot's own axis (from the tick labels): right of zero
    for a gain, left for a loss."""
    from helpers import write_run

    base, other = tmp_path / "base.mcap", tmp_path / "other.mcap"
    write_run(base, lambda t: (t.key.trial < 2, "ok"))  # 2 of 4 trials in every episode
    write_run(other, lambda t: (t.key.trial < (4 if t.key.task == "reach-v3" else 1), "ok"))
    out = tmp_path / "page.html"
    proc = cli("report", str(base), str(other), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    svg = re.search(r"<svg[^>]*aria-label='forest plot'.*?</svg>", out.read_text(), re.S).group(0)
    labels = re.findall(r"<text x='[\d.]+' y='([\d.]+)' text-anchor='end'[^>]*>([^<]+)</text>", svg)
    values = dict(
        re.findall(r"<text x='[\d.]+' y='([\d.]+)' font-size='11'[^>]*>([^<]+)</text>", svg)
    )
    marks = {
        float(y) + float(h) / 2: float(x) + float(w) / 2
        for x, y, w, h in re.findall(
            r"<rect x='([-\d.]+)' y='([-\d.]+)' width='([\d.]+)' height='([\d.]+)'", svg
        )
    }
    ticks = [(float(x), float(v)) for x, v in re.findall(
        r"<text x='([\d.]+)' y='[\d.]+' font-size='11' text-anchor='middle'>([+-]?\d+)</text>", svg)]  # fmt: skip
    (x0, v0), (x1, v1) = ticks[0], ticks[-1]

    def at(x: float) -> float:  # the axis value (points) under pixel x
        return v0 + (x - x0) * (v1 - v0) / (x1 - x0)

    expected = {"reach-v3": 50.0, "push-v3": -25.0, "pooled": 12.5}
    seen = {}
    for y, label in labels:
        name = label.strip()
        shown = float(values[y].split()[0])
        mark = marks[float(y) - 4]  # the marker is centred on the row's line, the text 4 px below
        seen[name] = (shown, at(mark))
    assert set(seen) >= set(expected), seen
    for name, diff in expected.items():
        shown, drawn = seen[name]
        assert shown == pytest.approx(diff, abs=0.05), name
        assert drawn == pytest.approx(diff, abs=1.0), name


def test_a_tie_of_all_runs_has_no_best_and_long_names_break_between_words():
    from evalharness.report.html import header, ranks

    assert ranks([0.0, 0.0, 0.0]) == ["", "", ""]  # 0.0 % everywhere is no one's best
    assert ranks([1.0, 1.0, 0.5]) == ["best", "best", "second"]
    assert ranks([0.2, 0.9]) == ["second", "best"]
    name = "KITCHEN_SCENE3_turn_on_the_stove"
    assert header(name) == "KITCHEN_<wbr>SCENE3_<wbr>turn_<wbr>on_<wbr>the_<wbr>stove"
