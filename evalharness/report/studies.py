"""Markdown tables and PNG plots of sweeps and variance studies (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evalharness.analysis.summary import POOLED, TASK_MEAN
from evalharness.report.tables import md_table, pct, render
from evalharness.sweep import SweepResult
from evalharness.variance import VarianceRow


def require_plotting() -> None:
    """EvalHarnessError (exit 2) now if the plots cannot be drawn at the end of a study."""
    _pyplot()


def _pyplot() -> Any:
    try:
        import matplotlib
    except ModuleNotFoundError:
        from evalharness.errors import EvalHarnessError

        raise EvalHarnessError("plots need matplotlib: pip install 'evalharness[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def sweep_table(result: SweepResult) -> tuple[list[str], list[list[str]]]:
    tasks = [r.task for r in result.points[0].rows]
    headers = ["epoch", *tasks]
    body = [[str(p.epoch), *(pct(p.rate(t)) for t in tasks)] for p in result.points]
    body.append(
        [
            f"confirm (seed {result.confirm_seed}, epoch {result.best_epoch})",
            *(pct(result.confirmation.rate(t)) for t in tasks),
        ]
    )
    return headers, body


def sweep_markdown(result: SweepResult, command: str) -> str:
    headers, body = sweep_table(result)
    best = next(p for p in result.points if p.epoch == result.best_epoch)
    conf = result.confirmation
    lines = [
        "# Checkpoint sweep",
        "",
        f"Command: `{command}`",
        "",
        "Success rate (%) per epoch and task; the last row re-evaluates the selected checkpoint on"
        " a held-out master seed.",
        "",
        md_table(headers, body),
        "",
        f"Best checkpoint overall: epoch {result.best_epoch}, selected by the pooled success"
        " rate over all trials of the sweep (ties: the earliest epoch). Best per task: "
        + ", ".join(f"{t}: {e}" for t, e in result.best_per_task.items())
        + ".",
        "",
        f"Sweep estimate (best of {len(result.points)}, optimistic by selection):"
        f" {pct(best.rate())}% [{pct(best.pooled.low)}, {pct(best.pooled.high)}]."
        f" Confirmation on seed {result.confirm_seed}: **{pct(conf.rate())}%**"
        f" [{pct(conf.pooled.low)}, {pct(conf.pooled.high)}] (Wilson 95%); quote and compare"
        f" the confirmation run `{conf.run_file.name}`.",
        "",
    ]
    return "\n".join(lines)


def sweep_text(result: SweepResult) -> str:
    headers, body = sweep_table(result)
    best = next(p for p in result.points if p.epoch == result.best_epoch)
    return "\n".join(
        [
            render(headers, body),
            "",
            f"best: epoch {result.best_epoch} (pooled success over all trials"
            f" {pct(best.rate())}%, selected from {len(result.points)});"
            f" confirmation on seed {result.confirm_seed}:"
            f" {pct(result.confirmation.rate())}% -> {result.confirmation.run_file}",
        ]
    )


def sweep_plot(result: SweepResult, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    epochs = [p.epoch for p in result.points]
    for task in [r.task for r in result.points[0].rows if r.task != TASK_MEAN]:
        rows = [next(r for r in p.rows if r.task == task) for p in result.points]
        line = ax.plot(
            epochs,
            [100 * r.rate for r in rows],
            marker="o",
            label=task,
            linewidth=2.5 if task == POOLED else 1.2,
        )
        ax.fill_between(
            epochs,
            [100 * r.low for r in rows],
            [100 * r.high for r in rows],
            alpha=0.12,
            color=line[0].get_color(),
        )
    ax.scatter(
        [result.best_epoch],
        [100 * result.confirmation.rate()],
        marker="*",
        s=160,
        color="black",
        zorder=5,
        label=f"confirmation (seed {result.confirm_seed})",
    )
    ax.set_xlabel("epoch")
    ax.set_ylabel("success rate (%), Wilson 95% bands")
    ax.set_ylim(-2, 102)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def variance_table(rows: Sequence[VarianceRow]) -> tuple[list[str], list[list[str]]]:
    headers = [
        "trials/episode",
        "trials",
        "repeats",
        "mean %",
        "std % (ddof=1)",
        "min %",
        "max %",
        "binomial std %",
        "conditional std %",
        "std 95% CI",
    ]
    body = [
        [
            str(r.trials_per_episode),
            str(r.n_trials),
            str(len(r.rates)),
            pct(r.mean, 2),
            pct(r.std, 2),
            pct(min(r.rates), 2),
            pct(max(r.rates), 2),
            pct(r.binomial_std, 2),
            pct(r.conditional_std, 2),
            "[{}, {}]".format(*(pct(x, 2) for x in r.std_interval())),
        ]
        for r in rows
    ]
    return headers, body


def variance_markdown(rows: Sequence[VarianceRow], command: str, fixed_noise: bool) -> str:
    headers, body = variance_table(rows)
    how = (
        "the noise seed fixed (every repeat identical)"
        if fixed_noise
        else "the policy's noise stream varied per repeat (repeat index in the noise seed)"
    )
    return "\n".join(
        [
            "# Variance over repeated evaluations",
            "",
            f"Command: `{command}`",
            "",
            f"Same scenes, {how}. std is the sample standard deviation over repeats (ddof=1),"
            " with a chi-square 95% interval. Two references: binomial std is sqrt(p(1-p)/N) at"
            " the mean rate (every trial a fresh draw from the pooled rate); conditional std is"
            " sqrt(sum_i T p_i(1-p_i))/N over the scenes' own rates p_i, estimated from all"
            " repeats: the spread of independent trials on these fixed scenes. The conditional"
            " one is the reference for fixed scenes; it is below the binomial one whenever"
            " scenes differ.",
            "",
            md_table(headers, body),
            "",
        ]
    )


def variance_plot(rows: Sequence[VarianceRow], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    n = [r.trials_per_episode for r in rows]
    std = [100 * r.std for r in rows]
    bands = [r.std_interval() for r in rows]
    ax.errorbar(
        n,
        std,
        yerr=[[s - 100 * lo for s, (lo, _) in zip(std, bands, strict=True)],
              [100 * hi - s for s, (_, hi) in zip(std, bands, strict=True)]],
        marker="o",
        capsize=3,
        label="observed std (ddof=1), 95% CI",
    )  # fmt: skip
    ax.plot(
        n,
        [100 * r.conditional_std for r in rows],
        marker="^",
        linestyle=":",
        label="conditional sqrt(sum T p_i(1-p_i))/N",
    )
    ax.plot(
        n,
        [100 * r.binomial_std for r in rows],
        marker="s",
        linestyle="--",
        label="binomial sqrt(p(1-p)/N)",
    )
    ax.set_xlabel("trials per episode")
    ax.set_ylabel("std of the success rate (points)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
