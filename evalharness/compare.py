"""Testing the paired tables of runs paired by trial key (`pairing`), per task and pooled:
McNemar and its cluster-robust and population versions, Holm across tasks, the stage tables and
stage tests, and the report `compare`, `report` and `gate` render."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from evalharness.errors import EvalHarnessError
from evalharness.pairing import Pairing as Pairing  # re-exported: compare's input
from evalharness.pairing import pair_runs as pair_runs
from evalharness.policies import CONTROLLED
from evalharness.record.reader import Run
from evalharness.stats.clustered import (
    ClusteredResult,
    cluster_robust,
    cluster_robust_difference,
    durkalski,
    obuchowski,
    sign_flip,
    sign_flip_min_p,
)
from evalharness.stats.confseq import DIFF_METHOD, RATE_METHOD, difference_bounds, rate_bounds
from evalharness.stats.intervals import Interval, tango, wilson
from evalharness.stats.mcnemar import DEFAULT_THRESHOLD, McNemarResult, mcnemar, smallest_p
from evalharness.stats.multiplicity import holm

POOLED = "pooled"  # the table of every paired trial (not a mean over tasks)


INFERENCES = ("scenes", "population")
QUESTIONS = {
    "scenes": "these scenes: is the success rate on the benchmark's fixed scenes different?"
    " (McNemar, conditional on the scenes)",
    "population": "scene population: would it differ on new scenes from the same generator?"
    " (cluster sign-flip test and cluster-robust t intervals over scenes)",
}


@dataclass(frozen=True)
class TableResult:
    """The paired comparison of one task (or the pooled table of every trial).

    a, b, c, d: both succeed / only baseline / only other / both fail.
    inference: which question the primary p value answers (QUESTIONS): "scenes" (McNemar on
        the pairs, conditional on the scenes) or "population" (cluster sign-flip over scenes).
    p_value, p_method: the primary, two-sided p and its test; p_holm: Holm-adjusted across
        the tasks of the comparison (the pooled row keeps its raw p). min_p: the smallest p
        the primary test could give with this design (population: 2 / 2^K for K scenes); when
        it is >= alpha the test cannot reject whatever happens.
    rate_base, rate_other, diff (other - baseline): Wilson and Tango score intervals for
        "scenes", cluster-robust (CR1) t intervals over scenes for "population".
    mcnemar and clustered (Obuchowski, Durkalski, sign-flip): every test, whatever the
        inference; cluster_b, cluster_c: the per-scene discordant counts; cluster_n: the
        pairs per scene.
    """

    task: str
    a: int
    b: int
    c: int
    d: int
    rate_base: Interval
    rate_other: Interval
    diff: Interval
    mcnemar: McNemarResult
    p_holm: float
    clustered: tuple[ClusteredResult, ...] = ()
    inference: str = "scenes"
    p_value: float = float("nan")
    p_method: str = ""
    min_p: float = 0.0
    n_clusters: int = 0
    cluster_b: tuple[int, ...] = field(default=(), repr=False)
    cluster_c: tuple[int, ...] = field(default=(), repr=False)
    cluster_n: tuple[int, ...] = field(default=(), repr=False)

    @property
    def n(self) -> int:
        return self.a + self.b + self.c + self.d

    @property
    def p_clustered(self) -> float:
        return self.clustered[0].p_value if self.clustered else float("nan")

    def clustered_p(self, method: str) -> float:
        return next((r.p_value for r in self.clustered if r.method == method), float("nan"))

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "n": self.n,
            "a": self.a,
            "b": self.b,
            "c": self.c,
            "d": self.d,
            "inference": self.inference,
            "question": QUESTIONS[self.inference],
            "success_baseline": self.rate_base.estimate,
            "success_other": self.rate_other.estimate,
            "ci_baseline": [self.rate_base.low, self.rate_base.high],
            "ci_other": [self.rate_other.low, self.rate_other.high],
            "ci_method": self.rate_base.method,
            "ci_confidence": self.rate_base.confidence,
            "diff": self.diff.estimate,
            "diff_ci": [self.diff.low, self.diff.high],
            "diff_ci_method": self.diff.method,
            "p_value": self.p_value,
            "p_method": self.p_method,
            "p_holm": self.p_holm,
            "min_attainable_p": self.min_p,
            "scenes": self.n_clusters,
            "statistic": self.mcnemar.statistic,
            "p_mcnemar": self.mcnemar.p_value,
            "method": self.mcnemar.method,
            "p_clustered": _nan_to_none(self.p_clustered),
            "clustered": {
                r.method: {"statistic": r.statistic, "p_value": r.p_value, "clusters": r.n_clusters}
                for r in self.clustered
            },
        }


def _nan_to_none(x: float) -> float | None:
    return None if x != x else x


@dataclass(frozen=True)
class StageRow:
    """Conditional stage rates of one run: each stage given the previous one (protocol §5).

    n: the trials that report every stage flag of the table (of the paired trials; the trials of
    tasks without one of the flags are not in it). stages: (stage, P(stage | previous stage)),
    the last entry being success given the last stage. overall: the product of the chain, i.e.
    the fraction of the n trials that reached every stage and succeeded (protocol §5: 57.78 x
    51.92 x 85.19 x 86.96 % = 22.22 %). success: the plain success rate of the same n trials;
    it exceeds `overall` when trials succeed without raising a flag."""

    run: str
    n: int
    stages: tuple[tuple[str, float], ...]
    overall: float
    success: float = float("nan")
    tasks: tuple[str, ...] = ()  # the tasks whose trials are in n


@dataclass(frozen=True)
class Comparison:
    """One non-baseline run against the baseline."""

    run: str
    tasks: tuple[TableResult, ...]
    pooled: TableResult
    pairing: Pairing = field(repr=False)
    sequential: dict[str, Any] | None = None  # the other run stopped sequentially: its decision
    noise: str | None = None  # when a side's policy noise was not controlled: what that means


@dataclass(frozen=True)
class TableOptions:
    """How tables are tested: the question (inference), McNemar method and threshold,
    interval confidence, the seed of the sign-flip test."""

    method: str = "auto"
    threshold: int = DEFAULT_THRESHOLD
    confidence: float = 0.95
    seed: int = 0
    clustered: bool = True
    inference: str = "scenes"


def _interval(estimate_low_high: tuple[float, float, float], conf: float, how: str) -> Interval:
    estimate, low, high = estimate_low_high
    return Interval(estimate, low, high, conf, how)


def _table(
    task: str,
    sb: np.ndarray,
    so: np.ndarray,
    clusters: np.ndarray,
    names: np.ndarray,
    opts: TableOptions,
) -> TableResult:
    """Test one paired table; `sb`, `so` are the success vectors (shape (n,)), `clusters` the
    scene (task/episode) of each pair as codes into `names` ("task/episode")."""
    if opts.inference not in INFERENCES:
        raise EvalHarnessError(f"--inference must be one of {', '.join(INFERENCES)}")
    a, b = int(np.sum(sb & so)), int(np.sum(sb & ~so))
    c, d = int(np.sum(~sb & so)), int(np.sum(~sb & ~so))
    n = a + b + c + d
    test = mcnemar(b, c, opts.method, opts.threshold)
    # per scene, in the order of the scene names (clusters are codes into `names`)
    codes, inverse = np.unique(clusters, return_inverse=True)
    rank = np.argsort(np.argsort(np.asarray(names, dtype=object)[codes], kind="stable"))
    slot = rank[inverse]
    size = len(codes)

    def per_scene(values: np.ndarray) -> np.ndarray:
        return np.bincount(slot, weights=values, minlength=size).astype(np.int64)

    bk, ck = per_scene(sb & ~so), per_scene(~sb & so)
    nk = np.bincount(slot, minlength=size).astype(np.int64)
    clustered = (obuchowski(bk, ck), durkalski(bk, ck, nk), sign_flip(bk, ck, opts.seed))
    conf = opts.confidence
    if opts.inference == "scenes":
        rate_b, rate_o = wilson(a + b, n, conf), wilson(a + c, n, conf)
        diff = tango(a, c, b, d, conf)  # other - baseline = (c - b) / n
        p, how, low = test.p_value, test.method, smallest_p(b + c, opts.method, opts.threshold)
    else:
        yb, yo = per_scene(sb), per_scene(so)
        rate_b = _interval(cluster_robust(yb, nk, conf), conf, "cluster-robust t")
        rate_o = _interval(cluster_robust(yo, nk, conf), conf, "cluster-robust t")
        diff = _interval(cluster_robust_difference(yb, yo, nk, conf), conf, "cluster-robust t")
        p, how = clustered[2].p_value, "sign-flip"
        low = sign_flip_min_p(int(np.count_nonzero(bk - ck)))  # a scene with D_k = 0 cannot help
    return TableResult(
        task,
        a,
        b,
        c,
        d,
        rate_b,
        rate_o,
        diff,
        test,
        p,
        clustered,
        opts.inference,
        p,
        how,
        low,
        len(bk),
        tuple(bk.tolist()),
        tuple(ck.tolist()),
        tuple(nk.tolist()),
    )


def compare_pairing(
    pairing: Pairing, run: str = "other", opts: TableOptions | None = None
) -> Comparison:
    """Per-task tables, Holm across tasks (on the primary p), and the pooled table of all
    trials (not a mean of p values). Clusters are scenes: (task, episode)."""
    opts = opts or TableOptions()
    f = pairing.frame
    task_codes, tasks = pd.factorize(f["task"])
    episodes = f["episode"].to_numpy(np.int64)
    width = int(episodes.max()) + 1 if len(episodes) else 1
    cluster_ids = task_codes.astype(np.int64) * width + episodes  # a code per (task, episode)
    used = np.unique(cluster_ids)
    names = np.empty(int(used.max()) + 1 if len(used) else 0, dtype=object)
    task_of = np.asarray(tasks, dtype=object)[used // width].tolist()
    names[used] = [f"{t}/{e}" for t, e in zip(task_of, (used % width).tolist(), strict=True)]
    sb_all, so_all = f["success_base"].to_numpy(bool), f["success_other"].to_numpy(bool)
    by_task = np.argsort(task_codes, kind="stable")
    bounds = np.searchsorted(task_codes[by_task], np.arange(len(tasks) + 1))
    rows_of = {str(t): by_task[bounds[i] : bounds[i + 1]] for i, t in enumerate(tasks.tolist())}
    results = []
    for task in pairing.task_order:
        rows = rows_of[task]
        results.append(_table(task, sb_all[rows], so_all[rows], cluster_ids[rows], names, opts))
    adjusted = holm([r.p_value for r in results])
    results = [replace(r, p_holm=p) for r, p in zip(results, adjusted, strict=True)]
    pooled = _table(POOLED, sb_all, so_all, cluster_ids, names, opts)
    return Comparison(run, tuple(results), pooled, pairing)


def stage_rows(
    label: str, frame: pd.DataFrame, stage_names: Sequence[str], success_col: str = "success"
) -> StageRow | None:
    """Conditional stage rates over the trials that report every stage in `stage_names`;
    the last entry is success given the last stage. None if no trial reports them all."""
    cols = [f"stage.{s}" for s in stage_names]
    if not cols or any(c not in frame.columns for c in cols):
        return None
    sub = frame.dropna(subset=cols)
    if len(sub) == 0:
        return None
    reached = np.ones(len(sub), dtype=bool)
    rates = []
    for name, col in [*zip(stage_names, cols, strict=True), ("success", success_col)]:
        now = reached & sub[col].to_numpy(bool)
        rates.append((name, float(now.sum() / reached.sum()) if reached.sum() else float("nan")))
        reached = now
    overall = float(reached.sum() / len(sub))  # = the product of the chain
    success = float(sub[success_col].to_numpy(bool).mean())
    tasks = tuple(sub["task"].unique()) if "task" in sub.columns else ()
    return StageRow(label, len(sub), tuple(rates), overall, success, tasks)


@dataclass(frozen=True)
class StageTest:
    """Per-stage paired McNemar tests of one run against the baseline (protocol §5), over the
    paired trials that report every stage flag on both sides (n).

    reached: (stage, rate_base, rate_other, McNemarResult) for "reached this stage and every
        earlier one" (unconditional; the last entry is success, i.e. overall).
    chain: (stage, n_pairs, rate_base, rate_other, McNemarResult): the stage given the previous
        one, over the pairs in which both runs reached the previous stage (the conditional
        chain, tested on the pairs where the question is asked of both).
    sequential: the other run stopped sequentially, so these fixed-n p values are not valid
        (the reports print "not valid (sequential run)" instead)."""

    run: str
    n: int
    reached: tuple[tuple[str, float, float, McNemarResult], ...]
    chain: tuple[tuple[str, int, float, float, McNemarResult], ...]
    sequential: bool = False


def stage_tests(
    pairing: Pairing, names: Sequence[str], run: str, method: str, threshold: int
) -> StageTest | None:
    """The per-stage paired tests of a pairing (see StageTest); None without stage flags."""
    f = pairing.frame
    cols = [(f"stage.{s}_base", f"stage.{s}_other") for s in names]
    if not cols or any(c not in f.columns for pair in cols for c in pair):
        return None
    f = f.dropna(subset=[c for pair in cols for c in pair])
    if len(f) == 0:
        return None
    flags_b = [f[b].to_numpy(bool) for b, _ in cols] + [f["success_base"].to_numpy(bool)]
    flags_o = [f[o].to_numpy(bool) for _, o in cols] + [f["success_other"].to_numpy(bool)]
    labels = [*names, "success"]
    reached, chain = [], []
    prev_b = prev_o = np.ones(len(f), dtype=bool)
    for label, fb, fo in zip(labels, flags_b, flags_o, strict=True):
        now_b, now_o = prev_b & fb, prev_o & fo
        test = mcnemar(int((now_b & ~now_o).sum()), int((~now_b & now_o).sum()), method, threshold)
        reached.append((label, float(now_b.mean()), float(now_o.mean()), test))
        both = prev_b & prev_o  # the pairs asked "given the previous stage" on both sides
        k = int(both.sum())
        cb, co = fb[both], fo[both]
        test = mcnemar(int((cb & ~co).sum()), int((~cb & co).sum()), method, threshold)
        rate_b = float(cb.mean()) if k else float("nan")
        rate_o = float(co.mean()) if k else float("nan")
        chain.append((label, k, rate_b, rate_o, test))
        prev_b, prev_o = now_b, now_o
    return StageTest(run, len(f), tuple(reached), tuple(chain))


@dataclass(frozen=True)
class CompareReport:
    """A baseline run compared with one or more other runs."""

    baseline: Run
    comparisons: tuple[Comparison, ...]
    others: tuple[Run, ...]
    stages: tuple[StageRow, ...] = ()
    alpha: float = 0.05
    inference: str = "scenes"
    stage_tests: tuple[StageTest, ...] = ()


def stage_names(frame: pd.DataFrame) -> list[str]:
    """Stage flags in recorded order (columns ``stage.<name>``)."""
    return [c.removeprefix("stage.") for c in frame.columns if c.startswith("stage.")]


def label_runs(runs: Sequence[Run], labels: Sequence[str] = ()) -> list[Run]:
    """Give each run its report label: `labels` in order (one per run, or none), else the file
    stem, lengthened with parent directories until the labels are distinct (`a/run`, `b/run`)."""
    if labels:
        if len(labels) != len(runs):
            raise EvalHarnessError(
                f"--label given {len(labels)} time(s) for {len(runs)} runs: give one per run,"
                " baseline first"
            )
        names = list(labels)
    else:
        depth = 1
        parts = [run.path.with_suffix("").parts for run in runs]
        names = ["/".join(p[-depth:]) for p in parts]
        while len(set(names)) < len(names) and depth < max(len(p) for p in parts):
            depth += 1
            names = ["/".join(p[-depth:]) for p in parts]
    if len(set(names)) < len(names):
        if labels:
            raise EvalHarnessError(f"--label values must be distinct, got {names}")
        names = [f"{name} #{i + 1}" for i, name in enumerate(names)]  # one file given twice
    return [replace(run, name=name) for run, name in zip(runs, names, strict=True)]


def noise_control(run: Run) -> str:
    """Whether the run's policy drew its noise from the trial's seed ("controlled": our own
    policies and protocol) or not ("not controlled": an openpi server samples its own)."""
    return str(run.info.get("noise") or run.info["policy"].get("noise") or CONTROLLED)


def noise_note(baseline: Run, other: Run) -> str | None:
    """None when both runs' policy noise was seeded from the trials; else what the p value
    then means."""
    loose = [r.label for r in (baseline, other) if noise_control(r) != CONTROLLED]
    if not loose:
        return None
    return (
        f"noise not controlled in {' and '.join(loose)} (its server draws the policy's noise):"
        " the pairs share the scenes, not the noise; the paired test stays valid, but it removes"
        " less variance than with common random numbers"
    )


def compare_runs(
    baseline: Run,
    others: Sequence[Run],
    allow_partial: bool = False,
    errors: str = "fail",
    method: str = "auto",
    threshold: int = DEFAULT_THRESHOLD,
    alpha: float = 0.05,
    labels: Sequence[str] = (),
    inference: str = "scenes",
) -> CompareReport:
    """Compare each run in `others` with `baseline` (see `pair_runs`, `compare_pairing`), and
    build the stage table over the baseline's paired trials when stages exist. `labels` name
    the runs in the report (see `label_runs`)."""
    if not 0 < alpha < 1:
        raise EvalHarnessError(f"--alpha must be in (0, 1), got {alpha}")
    baseline, *rest = label_runs([baseline, *others], labels)
    others = rest
    comparisons = []
    for run in others:
        if baseline.sequential is not None:
            raise EvalHarnessError(
                f"{baseline.path} stopped sequentially: compare it as the other run, against"
                " the baseline it was run against"
            )
        decision = _sequential_decision(baseline, run)
        # a sequential run holds the trials its stopping rule chose: pair what it has
        pairing = pair_runs(baseline, run, allow_partial or decision is not None, errors)
        opts = TableOptions(method, threshold, confidence=1 - alpha, inference=inference)
        comparison = compare_pairing(pairing, run.label, opts)
        if decision is not None:  # its n was not fixed: anytime-valid intervals only
            comparison = anytime_valid(comparison, 1 - alpha)
        comparisons.append(
            replace(comparison, sequential=decision, noise=noise_note(baseline, run))
        )
    stages = []
    names = stage_names(baseline.trials)
    tests = []
    for comparison in comparisons if names else []:
        test = stage_tests(comparison.pairing, names, comparison.run, method, threshold)
        if test is not None:
            tests.append(replace(test, sequential=comparison.sequential is not None))
    if names and comparisons:
        keys = comparisons[0].pairing.frame["key"]
        for run in (baseline, *others):
            frame = run.trials
            paired_all = run is baseline or run is others[0]  # keys come from this pairing
            if not (paired_all and len(frame) == len(keys)):  # the baseline's paired trials
                frame = frame[frame["key"].isin(keys)]
            row = stage_rows(run.label, frame, names)
            if row is not None:
                stages.append(row)
    return CompareReport(
        baseline, tuple(comparisons), tuple(others), tuple(stages), alpha, inference, tuple(tests)
    )


def _confidence_sequences(t: TableResult, confidence: float) -> TableResult:
    alpha, n = 1 - confidence, t.n
    share = 1 / n if n else float("nan")
    rates = []
    for successes in (t.a + t.b, t.a + t.c):
        low, high = rate_bounds(successes, n, alpha)
        rates.append(Interval(successes * share, float(low), float(high), confidence, RATE_METHOD))
    low, high = difference_bounds(n, t.b + t.c, t.b, alpha)
    diff = Interval((t.c - t.b) * share, float(low), float(high), confidence, DIFF_METHOD)
    return replace(t, rate_base=rates[0], rate_other=rates[1], diff=diff)


def anytime_valid(comparison: Comparison, confidence: float) -> Comparison:
    """The comparison of a sequential run with its fixed-n intervals (Wilson, Tango,
    cluster-robust) replaced by the anytime-valid confidence sequences of `stats.confseq` at
    the recorded table: every rate, and the difference other - baseline."""
    return replace(
        comparison,
        tasks=tuple(_confidence_sequences(t, confidence) for t in comparison.tasks),
        pooled=_confidence_sequences(comparison.pooled, confidence),
    )


def _sequential_decision(baseline: Run, run: Run) -> dict[str, Any] | None:
    """The other run's sequential decision, checked to be about this baseline."""
    from evalharness.sequential import run_digest

    if run.sequential is None:
        return None
    if run.sequential["baseline_digest"] != run_digest(baseline):
        raise EvalHarnessError(
            f"{run.path} stopped sequentially against {run.sequential['against']}, not against"
            f" {baseline.path}: its decision says nothing about this baseline"
        )
    return run.sequential


def report_warnings(report: CompareReport) -> list[str]:
    """What a reader of the comparison must not miss: incomplete run files, trials dropped by
    --allow-partial, pairs excluded for errors, tasks that exclusion emptied."""
    out = []
    for run in (report.baseline, *report.others):
        if (not run.complete or run.missing) and run.sequential is None:
            out.append(f"run {run.label} is incomplete: {run.state()}")
    for run, c in zip(report.others, report.comparisons, strict=True):
        p = c.pairing
        if c.sequential is not None:
            out.append(
                f"run {run.label} stopped sequentially: its fixed-n p values are not valid"
                " (the sample size was not fixed); the decision is the "
                + (
                    "group-sequential test's"
                    if c.sequential.get("design") == "group-sequential"
                    else "e-process's"
                )
            )
        if p.dropped_base or p.dropped_other:
            why = "not run by the sequential run" if c.sequential else "--allow-partial"
            out.append(
                f"{len(p.frame)} trials paired; dropped as unpaired ({why}):"
                f" {p.dropped_base} of {report.baseline.label}, {p.dropped_other} of {run.label}"
            )
        for task, n in p.vanished:
            out.append(
                f"task {task} is not tested: all its {n} pairs were excluded for errors or"
                " timeouts (--errors exclude)"
            )
    return out
