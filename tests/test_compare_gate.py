"""`evalharness compare` and `gate` on real run files, in real subprocesses."""

import json
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from conftest import ROOT
from helpers import SCENARIO, write_run

from evalharness.compare import Pairing, TableOptions, compare_pairing
from evalharness.gate import decide


def make(path, rate, seed=0, **kwargs):
    """A run whose trial outcomes are Bernoulli(rate), seeded per trial key."""

    def outcome(trial):
        rng = np.random.default_rng([seed, trial.key.episode, trial.key.trial, len(trial.key.task)])
        return bool(rng.random() < rate), "ok"

    write_run(path, kwargs.pop("outcome", outcome), **kwargs)
    return path


@pytest.fixture
def runs(tmp_path):
    return {
        "base": make(tmp_path / "base.mcap", 0.9, seed=1),
        "same": make(tmp_path / "same.mcap", 0.9, seed=1),
        "worse": make(tmp_path / "worse.mcap", 0.2, seed=2),
        "better": make(tmp_path / "better.mcap", 1.0, seed=3),
    }


def test_compare_json_has_the_documented_fields(runs, cli):
    proc = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["baseline"]["label"] == "base"
    comp = data["comparisons"][0]
    assert [t["task"] for t in comp["tasks"]] == ["reach-v3", "push-v3"]
    for row in [*comp["tasks"], comp["pooled"]]:
        for field in (
            "task",
            "n",
            "a",
            "b",
            "c",
            "d",
            "success_baseline",
            "success_other",
            "p_value",
            "method",
            "p_holm",
            "p_clustered",
        ):
            assert field in row
        assert row["a"] + row["b"] + row["c"] + row["d"] == row["n"]
    pooled = comp["pooled"]
    assert pooled["task"] == "pooled" and pooled["n"] == 24
    # the pooled row is the test of the pooled table, not a mean of per-task p values
    b = sum(t["b"] for t in comp["tasks"])
    c = sum(t["c"] for t in comp["tasks"])
    assert (pooled["b"], pooled["c"]) == (b, c)
    assert pooled["success_baseline"] > pooled["success_other"]


def test_a_tie_of_every_run_is_not_coloured_in_latex(runs, cli, tmp_path):
    """As on the HTML page: when every run has the same rate on a task, none is 'best'."""
    import shutil

    same = tmp_path / "same.mcap"
    shutil.copy(runs["base"], same)
    proc = cli("compare", str(runs["base"]), str(same), "--format", "latex")
    assert proc.returncode == 0, proc.stderr
    body = proc.stdout[proc.stdout.index(r"\midrule") :]
    assert r"\cellcolor" not in body and r"\textbf" not in body and r"\underline" not in body
    differ = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "latex").stdout
    assert r"\cellcolor{best}" in differ[differ.index(r"\midrule") :]


def test_compare_formats(runs, cli, tmp_path):
    table = cli("compare", str(runs["base"]), str(runs["worse"]), str(runs["better"]))
    assert table.returncode == 0 and table.stdout.count("\npooled ") == 2
    assert "stages:" in table.stdout and "each stage rate is conditional" in table.stdout
    md = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "md")
    assert md.stdout.count("| pooled |") == 1
    latex = cli(
        "compare",
        str(runs["base"]),
        str(runs["worse"]),
        str(runs["better"]),
        "--format",
        "latex",
        "-o",
        str(tmp_path / "t.tex"),
    )
    tex = (tmp_path / "t.tex").read_text()
    assert latex.returncode == 0 and r"\toprule" in tex and r"\bottomrule" in tex
    # three runs, two tasks and the pooled rate: tasks down the rows, a column per run; a cell
    # stacks the rate, its interval and (not the baseline) p with p_Holm (not the pooled rate)
    assert r"Task & base & worse & better \\" in tex
    rows = [
        line.removesuffix(r" \\").split(" & ")
        for line in tex.splitlines()
        if line.startswith(("reach-v3 & ", "push-v3 & ", "Pooled & "))
    ]
    assert [row[0] for row in rows] == ["reach-v3", "push-v3", "Pooled"]
    cell = re.compile(
        r"(?:\\cellcolor\{(best|second)\})?\\begin\{tabular\}\[c\]\{@\{\}c@\{\}\}"
        r"(\\textbf\{|\\underline\{)?\d+\.\d\}?\\\\\{\\scriptsize \[\d+\.\d, \d+\.\d\]\}"
        r"(?:\\\\\{\\scriptsize \$p\$=[\d.e-]+( \([\d.e-]+\))?\})?\\end\{tabular\}"
    )
    for row in rows:
        for run, text in enumerate(row[1:]):
            match = cell.fullmatch(text)
            assert match, text
            assert match.group(1, 2) in (
                (None, None),
                ("best", r"\textbf{"),
                ("second", r"\underline{"),
            )
            assert ("$p$=" in text) == (run > 0), text
            assert (match.group(3) is not None) == (run > 0 and row[0] != "Pooled"), text
    assert all(r"\cellcolor{best}\begin{tabular}[c]{@{}c@{}}\textbf{100.0}" in r[3] for r in rows)
    assert any(r"\cellcolor{second}" in r[1] for r in rows)
    caption = tex[tex.index(r"\caption{") :]
    for words in (
        r"95\% Wilson interval below it",
        "best rate in bold on green, the second underlined on yellow",
        "paired McNemar tests",
        r"and in brackets $p_{Holm}$, Holm-adjusted across tasks",
        "they answer these scenes",
    ):
        assert words in caption, words
    html = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "html")
    # the comparison, the highlighted results, the stages and the stage tests; the provenance
    assert html.returncode == 0 and html.stdout.count("<table>") == 4
    assert html.stdout.count("<table class='prov'>") == 1
    assert "<td>pooled</td>" in html.stdout
    csv = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "csv")
    frame = pd.read_csv(pd.io.common.StringIO(csv.stdout))
    assert list(frame["task"]) == ["reach-v3", "push-v3", "pooled"]


def test_gate_exit_codes_junit_and_step_summary(runs, cli, tmp_path):
    summary = tmp_path / "summary.md"
    env = {"GITHUB_STEP_SUMMARY": str(summary)}
    junit = tmp_path / "gate.xml"
    worse = cli(
        "gate",
        "--baseline",
        str(runs["base"]),
        "--candidate",
        str(runs["worse"]),
        "--junit",
        str(junit),
        env=env,
    )
    assert worse.returncode == 1, worse.stderr
    assert worse.stdout.startswith("FAIL: significant regression")
    root = ET.parse(junit).getroot()
    assert root.find("testsuite").get("failures") == "1"
    assert "evalharness gate: FAILED" in summary.read_text()
    # 24 identical pairs: no regression seen, but one of 5 points is not ruled out
    same = cli("gate", "--baseline", str(runs["base"]), "--candidate", str(runs["same"]),
               "--junit", str(junit))  # fmt: skip
    assert same.returncode == 1 and same.stdout.startswith("INCONCLUSIVE: no significant")
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert cases["no-regression[margin]"].find("failure") is not None
    assert cases["no-regression[pooled]"].find("failure") is None
    allowed = cli("gate", "--baseline", str(runs["base"]), "--candidate", str(runs["same"]),
                  "--allow-inconclusive", "--junit", str(junit))  # fmt: skip
    assert allowed.returncode == 0, allowed.stdout
    assert allowed.stdout.startswith("INCONCLUSIVE (allowed by --allow-inconclusive)")
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert cases["no-regression[margin]"].find("skipped") is not None
    wide = cli("gate", str(runs["base"]), str(runs["same"]), "--margin", "15")
    assert wide.returncode == 0 and wide.stdout.startswith("PASS: non-inferior within --margin 15")
    improve = cli(
        "gate",
        "--baseline",
        str(runs["base"]),
        "--candidate",
        str(runs["same"]),
        "--require",
        "improvement",
    )
    assert improve.returncode == 1 and "improvement not shown" in improve.stdout
    per_task = cli(
        "gate", "--baseline", str(runs["base"]), "--candidate", str(runs["worse"]), "--per-task"
    )
    assert per_task.returncode == 1 and per_task.stdout.count("FAIL") >= 2


def test_runs_that_cannot_be_paired_exit_2(runs, cli, tmp_path):
    other_seed = make(
        tmp_path / "seed.mcap", 0.9, scenario_text=SCENARIO.replace("seed = 1", "seed = 2")
    )
    proc = cli("compare", str(runs["base"]), str(other_seed))
    assert proc.returncode == 2 and "seed 1 vs 2" in proc.stderr
    fewer = make(
        tmp_path / "fewer.mcap", 0.9, scenario_text=SCENARIO.replace("episodes = 3", "episodes = 2")
    )
    proc = cli("compare", str(runs["base"]), str(fewer))
    assert proc.returncode == 2 and "different trial sets" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    proc = cli("compare", str(runs["base"]), str(fewer), "--allow-partial", "--format", "json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)["comparisons"][0]
    assert data["paired"] == 16 and data["dropped"] == {"baseline": 8, "other": 0}
    proc = cli("gate", "--baseline", str(runs["base"]), "--candidate", str(tmp_path / "nope.mcap"))
    assert proc.returncode == 2 and "cannot open run file" in proc.stderr


def test_errors_fail_or_exclude(tmp_path, cli):
    base = make(tmp_path / "b.mcap", 1.0)
    flaky = make(
        tmp_path / "f.mcap", 1.0, outcome=lambda t: (True, "error" if t.key.trial == 0 else "ok")
    )
    as_fail = json.loads(cli("compare", str(base), str(flaky), "--format", "json").stdout)
    pooled = as_fail["comparisons"][0]["pooled"]
    assert as_fail["comparisons"][0]["errors"]["other"] == 6 and pooled["b"] == 6
    excl = json.loads(
        cli("compare", str(base), str(flaky), "--format", "json", "--errors", "exclude").stdout
    )
    assert excl["comparisons"][0]["pooled"]["n"] == 18
    assert excl["comparisons"][0]["errors"]["excluded_pairs"] == 6


def test_compare_and_gate_need_no_simulator(runs, tmp_path):
    """Block every simulator import: compare and gate still work on core dependencies."""
    import subprocess

    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('mujoco', 'metaworld', 'robosuite', 'gymnasium', 'torch'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from evalharness.cli import cli\n"
        "cli.main(sys.argv[1:])\n"
    )
    for args in (
        ["compare", str(runs["base"]), str(runs["worse"])],
        ["gate", "--baseline", str(runs["base"]), "--candidate", str(runs["same"])],
    ):
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


def test_gate_false_positive_rate_under_the_null():
    """Seeded simulation: both arms share each trial's success probability. The no-regression
    gate (auto McNemar, alpha 0.05) must fail at most 0.05 + Monte-Carlo error of the time."""
    rng = np.random.default_rng(20261213)
    sims, alpha, failures = 1500, 0.05, 0
    tasks, episodes, trials = 4, 5, 10
    task = np.repeat([f"t{i}" for i in range(tasks)], episodes * trials)
    episode = np.tile(np.repeat(np.arange(episodes), trials), tasks)
    opts = TableOptions(clustered=False)
    for _ in range(sims):
        p = np.repeat(rng.beta(0.8, 0.8, size=tasks * episodes), trials)
        frame = pd.DataFrame(
            {
                "task": task,
                "episode": episode,
                "success_base": rng.random(p.size) < p,
                "success_other": rng.random(p.size) < p,
            }
        )
        pairing = Pairing(frame, tuple(f"t{i}" for i in range(tasks)))
        failures += decide(compare_pairing(pairing, opts=opts), alpha).verdict == "FAIL"
    assert failures / sims <= alpha + 3 * np.sqrt(alpha * (1 - alpha) / sims)


def score_upper(b, c, n, z):
    """The upper limit of Tango's score interval for (b - c) / n, by bisection on the score
    statistic (Tango 1998: the restricted MLE of the 'only baseline' cell)."""

    def stat(delta):
        aa = 2 * n
        bb = -b - c + (2 * n - b + c) * delta
        cc = -c * delta * (1 - delta)
        q = (-bb + np.sqrt(max(bb * bb - 4 * aa * cc, 0.0))) / (2 * aa)
        return (b - c - n * delta) / np.sqrt(n * (2 * q + delta * (1 - delta)))

    lo, hi = (b - c) / n, 1 - 1e-12
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if stat(mid) > -z else (lo, mid)
    return lo


def test_the_readmes_margin_table_is_what_the_bound_gives():
    """Each cell: the smallest n whose one-sided 95% bound with b = c = round(q n / 2) is
    below the margin, recomputed here from the score equation."""
    import re
    from pathlib import Path

    from scipy.stats import norm

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    z = norm.ppf(0.95)
    rows = re.findall(r"^\| (\d) points \| (\d+) \| (\d+) \| (\d+) \|$", readme, re.M)
    assert len(rows) == 2
    for margin, *cells in rows:
        for q, cell in zip((0.0, 0.1, 0.2), cells, strict=True):
            n = next(
                n
                for n in range(2, 5000)
                if score_upper(round(q * n / 2), round(q * n / 2), n, z) < int(margin) / 100
            )
            assert int(cell) == n, (margin, q)


def _identical(tmp_path, name, episodes, trials, rate=0.7):
    text = SCENARIO.replace("episodes = 3", f"episodes = {episodes}").replace(
        "trials = 4", f"trials = {trials}"
    )
    return make(tmp_path / f"{name}.mcap", rate, seed=5, scenario_text=text)


def test_identical_runs_of_400_trials_pass_and_a_collapse_fails(tmp_path, cli):
    """Common random numbers make identical runs the common CI case: 400 identical pairs rule
    out a regression of 5 points (Tango's one-sided 95% upper bound for b = c = 0 is 1 -
    n / (n + z^2) ~ 0.7 points), so the gate passes. A candidate that collapses from 100 % to
    0 % on 4 pairs is not significant (one-sided exact p = 1/16) but far from non-inferior:
    it must not pass."""
    from scipy.stats import norm

    base = _identical(tmp_path, "base400", 20, 10)
    same = _identical(tmp_path, "same400", 20, 10)
    proc = cli("gate", str(base), str(same))
    assert proc.returncode == 0, proc.stdout
    z = norm.ppf(0.95)
    bound = 100 * z**2 / (400 + z**2)  # Tango's upper limit for b = c = 0 (score equation)
    assert f"the regression is at most {bound:.1f} pts" in proc.stdout, proc.stdout
    assert proc.stdout.startswith("PASS: non-inferior within --margin 5 pts")
    # the collapse: 2 tasks x 2 scenes x 1 trial, all succeed -> all fail
    ok = _identical(tmp_path, "ok4", 2, 1, rate=1.0)
    hang = _identical(tmp_path, "hang4", 2, 1, rate=0.0)
    junit = tmp_path / "gate.xml"
    collapsed = cli("gate", str(ok), str(hang), "--junit", str(junit))
    assert collapsed.returncode == 1, collapsed.stdout
    assert collapsed.stdout.startswith("INCONCLUSIVE"), collapsed.stdout
    assert "b=4 c=0" in collapsed.stdout
    root = ET.parse(junit).getroot()
    assert root.find("testsuite").get("failures") == "1"
    # the same with the population question: its cluster-robust bound
    pop = cli("gate", str(base), str(same), "--inference", "population")
    assert pop.returncode == 0 and "cluster-robust t" in pop.stdout, pop.stdout
    refused = cli("gate", str(ok), str(hang), "--require", "improvement", "--allow-inconclusive")
    assert refused.returncode == 2 and "an improvement must be shown" in refused.stderr


def test_the_margin_bound_matches_an_independent_tango_and_the_pairs_needed(tmp_path):
    """The gate's bound is the upper limit of Tango's score interval at 1 - 2 alpha, solved
    here from the score equation by bisection (not by the harness's code); the pairs it says
    would make the margin reachable do, and one pair fewer does not."""
    from scipy.stats import norm

    from evalharness.gate import pairs_for_margin, upper_bound

    rows = [
        {"task": "t", "episode": e, "success_base": sb, "success_other": so}
        for e, (sb, so) in enumerate([(1, 1)] * 50 + [(1, 0)] * 9 + [(0, 1)] * 6 + [(0, 0)] * 35)
    ]
    frame = pd.DataFrame(rows).astype({"success_base": bool, "success_other": bool})
    table = compare_pairing(Pairing(frame, ("t",)), opts=TableOptions(clustered=False)).pooled
    z = norm.ppf(0.95)
    assert upper_bound(table, 0.05, "one-sided", True) == pytest.approx(
        score_upper(9, 6, 100, z), abs=1e-9
    )
    assert upper_bound(table, 0.05, "one-sided", True) > 0.05
    need = pairs_for_margin(table, 0.05, 0.05, "one-sided")
    assert need is not None and need > 100

    def scaled(n):
        k = n / 100
        return score_upper(round(9 * k), round(6 * k), n, z)

    assert scaled(need) < 0.05 <= scaled(need - 1)


def test_a_holm_p_that_cannot_reach_alpha_is_a_dash_the_legend_explains(runs, cli):
    shown = cli("compare", str(runs["base"]), str(runs["same"]))
    assert shown.returncode == 0, shown.stderr
    rows = [line.split() for line in shown.stdout.splitlines() if line.startswith("reach-v3")]
    assert rows and rows[0][-3] == "-"  # identical runs: b = c = 0, p_holm cannot reach alpha
    assert "p_holm '-': that task's test cannot reach alpha=0.05" in " ".join(shown.stdout.split())
    data = json.loads(
        cli("compare", str(runs["base"]), str(runs["same"]), "--format", "json").stdout
    )
    assert data["comparisons"][0]["tasks"][0]["p_holm"] == 1.0


# -- the LaTeX table, compiled: it must fit a page ---------------------------------------------

MT10 = (ROOT / "scenarios" / "metaworld-mt10.toml").read_text()
PDFLATEX_SETUP = (
    "pdflatex is part of the test setup (the README's test command installs it): apt-get install"
    " -y --no-install-recommends texlive-latex-base texlive-latex-recommended"
)


def compile_latex(table: str, tmp_path) -> dict[str, float | str]:
    """Compile `table` in a plain a4 article with only the preamble lines its header comment
    names; return LaTeX's own measures (pt) of its tabular as set (width, height), of the
    tabular as placed, scaled or not (placed), of the page's text area, and the log."""
    pdflatex = shutil.which("pdflatex")
    assert pdflatex, PDFLATEX_SETUP
    preamble = [line[1:].strip() for line in table.splitlines() if line.startswith("%   \\")]
    tabular = table[table.index(r"\begin{tabular}") : table.rindex(r"\end{tabular}") + 13]
    placed = table[table.index(r"\resizebox") : table.rindex(r"\end{tabular}}") + 14]
    document = "\n".join(
        [
            r"\documentclass[a4paper]{article}",
            *preamble,
            r"\newsavebox\settable",
            r"\newsavebox\placedtable",
            r"\begin{document}",
            r"\sbox\settable{" + tabular + "}",
            r"\sbox\placedtable{" + placed + "}",
            r"\typeout{MEASURED width=\the\wd\settable}",
            r"\typeout{MEASURED height=\the\dimexpr\ht\settable+\dp\settable\relax}",
            r"\typeout{MEASURED placed=\the\wd\placedtable}",
            r"\typeout{MEASURED textwidth=\the\textwidth}",
            r"\typeout{MEASURED textheight=\the\textheight}",
            table,
            r"\end{document}",
            "",
        ]
    )
    (tmp_path / "doc.tex").write_text(document)
    proc = subprocess.run(
        [pdflatex, "-halt-on-error", "-interaction=nonstopmode", "doc.tex"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    log = (tmp_path / "doc.log").read_text(errors="replace")
    assert proc.returncode == 0, log[-3000:]
    found = dict(re.findall(r"^MEASURED (\w+)=([\d.]+)pt$", log, re.M))
    return {**{k: float(v) for k, v in found.items()}, "log": log}


@pytest.mark.parametrize(
    ("tasks", "rates", "rows", "scaled"),
    [
        (10, [0.9, 0.5, 1.0], "tasks", False),  # MT10 and three runs: tasks down the rows
        (2, [0.9, 0.5, 1.0, 0.8], "runs", False),  # more runs than rows: runs down the rows
        (10, [0.9, 0.5, 1.0, 0.8, 0.7, 0.6], "tasks", True),  # too wide: scaled to the line
    ],
)
def test_the_latex_table_compiles_and_fits_the_page(tmp_path, cli, tasks, rates, rows, scaled):
    """pdflatex measures the table in a plain a4 article: its natural width fits the text
    width for MT10 and three runs (the former layout, runs down the rows and a column per
    task, was 1978pt wide against 345pt), one too wide is scaled down to it, and none
    overflows the margin or the page."""
    kept = MT10.replace("episodes = 10", "episodes = 3").replace("trials = 5", "trials = 4")
    kept = kept.replace('"push-v3"', "'push_v3 {#%&$~^<|>}\\'")  # every character TeX reads
    scenario = "[[tasks]]".join(kept.split("[[tasks]]")[: tasks + 1])
    paths = [
        str(make(tmp_path / f"run_{i}.mcap", rate, seed=i, scenario_text=scenario))
        for i, rate in enumerate(rates)
    ]
    shown = cli("compare", *paths, "--format", "latex")
    assert shown.returncode == 0, shown.stderr
    table = shown.stdout
    measured = compile_latex(table, tmp_path)
    log = measured["log"]
    assert "Overfull \\hbox" not in log and "Float too large" not in log, log[-3000:]
    width, line = measured["width"], measured["textwidth"]
    assert (width > line) == scaled, measured  # MT10 and three runs fit as they are set
    assert measured["placed"] == pytest.approx(line if scaled else width, abs=0.05), measured
    assert measured["height"] <= 0.8 * measured["textheight"], measured  # room for the caption
    first = table[table.index(r"\midrule") :].splitlines()[1]
    assert first.startswith("reach-v3 &" if rows == "tasks" else r"run\_0 &"), first
    assert ("\\midrule\nPooled & " in table) == (rows == "tasks")
    assert (
        r"push\_v3 \{\#\%\&\$\textasciitilde{}\textasciicircum{}\textless{}\textbar{}"
        r"\textgreater{}\}\textbackslash{}" in table
    )
