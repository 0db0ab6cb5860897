"""Text, JSON and scatter plot of a metric-success correlation (`evalharness correlate`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from evalharness.analysis.correlate import Correlation
from evalharness.report.cells import fmt_p as _p
from evalharness.report.studies import _pyplot
from evalharness.report.tables import render


def correlation_text(result: Correlation) -> str:
    level = f"{100 * result.confidence:g}%"
    rows = [
        [c.name, f"{c.value:+.3f}", f"[{c.low:+.3f}, {c.high:+.3f}]", _p(c.p_value)]
        for c in result.coefficients
    ]
    unit = (
        "episode (metric: mean of its trials; success: its rate)"
        if result.by == "episode"
        else "trial"
    )
    lines = [
        f"{result.metric} vs success, per {unit}: n = {len(result.table)}"
        + (f" ({result.left_out} trials without the metric left out)" if result.left_out else ""),
        render(["coefficient", "value", f"{level} CI", "p (two-sided)"], rows, align="lrrr"),
        "intervals: " + "; ".join(f"{c.name} {c.interval}" for c in result.coefficients),
    ]
    return "\n".join(lines)


def correlation_json(result: Correlation) -> dict[str, Any]:
    return {
        "metric": result.metric,
        "by": result.by,
        "n": len(result.table),
        "left_out_trials": result.left_out,
        "confidence": result.confidence,
        "coefficients": [
            {
                "name": c.name,
                "value": c.value,
                "p_value": c.p_value,
                "low": c.low,
                "high": c.high,
                "interval": c.interval,
            }
            for c in result.coefficients
        ],
        "units": result.table.to_dict(orient="records"),
    }


def correlation_plot(result: Correlation, path: Path) -> None:
    """A scatter of the units (PNG or SVG by the file's suffix), the coefficients in the title."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    table = result.table
    for run, group in table.groupby("run", sort=False):
        ax.scatter(group[result.metric], 100 * group["success"], alpha=0.7, s=28, label=str(run))
    rho, tau = result.coefficients
    ax.set_xlabel(
        f"{result.metric} (mean per {result.by})" if result.by == "episode" else result.metric
    )
    ax.set_ylabel(f"success rate per {result.by} (%)" if result.by == "episode" else "success (%)")
    ax.set_ylim(-4, 104)
    ax.set_title(
        f"{result.metric} vs success, n = {len(table)} {result.by}s\n"
        f"Spearman {rho.value:+.2f} [{rho.low:+.2f}, {rho.high:+.2f}], p = {_p(rho.p_value)};"
        f" Kendall {tau.value:+.2f}",
        fontsize=9,
    )
    if table["run"].nunique() > 1:
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
