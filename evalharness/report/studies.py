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


def sweep_plot(result: SweepResult, path: Path, title: str = "") -> None:
    plt = _pyplot()
    fig = sweep_figure(result, title)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def sweep_figure(result: SweepResult, title: str = "") -> Any:
    """Success per epoch with Wilson 95 % bands, the confirmation (the number to quote) with
    its interval. Up to 3 tasks share one axes (bands only on the pooled line); more get small
    multiples, one panel per task and the pooled panel. Integer epoch ticks; the legend
    outside the data; the title names the policy, N and the best checkpoint."""
    plt = _pyplot()
    epochs = [p.epoch for p in result.points]
    tasks = [r.task for r in result.points[0].rows if r.task not in (TASK_MEAN, POOLED)]
    n = result.points[0].pooled.trials
    confirm = result.confirmation.pooled
    best = next(p for p in result.points if p.epoch == result.best_epoch)
    heading = (
        f"{title + ': ' if title else ''}checkpoint sweep, N = {n} trials per checkpoint"
        f" ({len(tasks)} task{'s' if len(tasks) != 1 else ''})\nbest epoch {result.best_epoch}"
        f" ({best.checkpoint}); confirmation on seed {result.confirm_seed}:"
        f" {100 * confirm.rate:.1f}% [{100 * confirm.low:.1f}, {100 * confirm.high:.1f}]"
    )

    def series(task: str) -> list[Any]:
        return [next(r for r in p.rows if r.task == task) for p in result.points]

    def confirmation(ax: Any, task: str) -> None:
        row = next(r for r in result.confirmation.rows if r.task == task)
        ax.errorbar(
            [result.best_epoch],
            [100 * row.rate],
            yerr=[[100 * (row.rate - row.low)], [100 * (row.high - row.rate)]],
            fmt="*",
            markersize=13,
            color="black",
            capsize=4,
            zorder=5,
            label=f"confirmation, seed {result.confirm_seed} (95% CI)",
        )

    def axes_style(ax: Any) -> None:
        ax.set_xticks(epochs)
        ax.set_xticklabels([str(e) for e in epochs], rotation=45 if len(epochs) > 8 else 0)
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)

    if len(tasks) <= 3:
        fig, ax = plt.subplots(figsize=(8, 4.6))
        for task in tasks:
            ax.plot(epochs, [100 * r.rate for r in series(task)], marker="o", lw=1.2, label=task)
        pooled = series(POOLED)
        line = ax.plot(
            epochs, [100 * r.rate for r in pooled], marker="o", lw=2.6, color="black", alpha=0.75,
            label="pooled (Wilson 95% band)",
        )  # fmt: skip
        ax.fill_between(
            epochs,
            [100 * r.low for r in pooled],
            [100 * r.high for r in pooled],
            alpha=0.12,
            color=line[0].get_color(),
        )
        confirmation(ax, POOLED)
        axes_style(ax)
        ax.set_xlabel("epoch")
        ax.set_ylabel("success rate (%)")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.suptitle(heading, fontsize=9)
    else:
        panels = [*tasks, POOLED]
        cols = 4
        rows = (len(panels) + cols - 1) // cols
        fig, grid = plt.subplots(
            rows, cols, figsize=(3.2 * cols, 2.5 * rows + 0.8), sharex=True, sharey=True,
            squeeze=False,
        )  # fmt: skip
        for ax, task in zip(grid.flat, panels, strict=False):
            data = series(task)
            ax.plot(epochs, [100 * r.rate for r in data], marker="o", ms=3, lw=1.4)
            ax.fill_between(
                epochs, [100 * r.low for r in data], [100 * r.high for r in data], alpha=0.18
            )
            confirmation(ax, task)
            axes_style(ax)
            ax.set_title(task, fontsize=8, fontweight="bold" if task == POOLED else "normal")
        for ax in list(grid.flat)[len(panels) :]:
            ax.axis("off")
        fig.supxlabel("epoch", fontsize=9)
        fig.supylabel("success rate (%), Wilson 95% band", fontsize=9)
        fig.suptitle(heading + "; black star: the confirmation with its 95% CI", fontsize=9)
    fig.tight_layout()
    return fig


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
            "[{}, {}]".format(*(pct(x, 2) for x in r.std_interval()))
            if r.std_estimable
            else "not estimable (" + ("one repeat" if len(r.rates) < 2 else "repeats agree") + ")",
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
            " with a chi-square 95% interval (its upper end capped at 50 points, the largest std a"
            " rate can have; not estimable when every repeat gave the same rate). Two"
            " references: binomial std is sqrt(p(1-p)/N) at"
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


def variance_plot(rows: Sequence[VarianceRow], path: Path, title: str = "") -> None:
    plt = _pyplot()
    fig = variance_figure(rows, title)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def variance_figure(rows: Sequence[VarianceRow], title: str = "") -> Any:
    """The std of the success rate over repeats per trials-per-episode count, with its
    chi-square 95 % interval, and the two references; a spread, so the y axis starts at 0."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.4))
    n = [r.trials_per_episode for r in rows]
    std = [100 * r.std for r in rows]
    bands = [r.std_interval() if r.std_estimable else (r.std, r.std) for r in rows]
    ax.errorbar(
        n,
        std,
        yerr=[[max(s - 100 * lo, 0.0) for s, (lo, _) in zip(std, bands, strict=True)],
              [max(100 * hi - s, 0.0) for s, (_, hi) in zip(std, bands, strict=True)]],
        marker="o",
        capsize=3,
        label="observed std (ddof=1), chi-square 95% CI",
    )  # fmt: skip
    ax.plot(
        n,
        [100 * r.conditional_std for r in rows],
        marker="^",
        linestyle=":",
        label="expected on these scenes: sqrt(sum T p_i(1-p_i))/N",
    )
    ax.plot(
        n,
        [100 * r.binomial_std for r in rows],
        marker="s",
        linestyle="--",
        label="binomial: sqrt(p(1-p)/N)",
    )
    ax.set_xscale("log", base=2)
    ax.set_xticks(n)
    ax.set_xticklabels([str(v) for v in n])
    ax.minorticks_off()
    tops = [100 * hi for _, hi in bands if hi == hi] + [
        v for r in rows for v in (100 * r.binomial_std, 100 * r.conditional_std) if v == v
    ]
    ax.set_ylim(0, max([*tops, 1.0]) * 1.12)
    ax.set_xlabel("trials per episode")
    ax.set_ylabel("std of the success rate (points)")
    repeats = len(rows[0].rates) if rows else 0
    ax.set_title(
        (f"{title}\n" if title else "") + f"spread over {repeats} repeats per count"
        f" (N = {', '.join(str(r.n_trials) for r in rows)} trials per evaluation)",
        fontsize=9,
    )
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
