"""Sequential designs vs the fixed design, at equal power (run by `nox -s bench`; not part of
the test suite).

For true gaps of 5, 10 and 20 points and discordances from strong common random numbers to
independent trials, and for the two questions (two-sided; one-sided, the baseline better: the
gate's default), each design of `run --sequential-against` gets the smallest budget (max trial
pairs) that reaches the fixed design's power 0.80:

* the anytime-valid e-processes (`--sequential-design mixture|planned|hedged`, a look after
  every pair; planned and hedged planned for the true effect): the budget from their exact
  operating characteristics (`stats.sequential.budget_for_power`);
* the group-sequential design (`--looks 3`, `--looks 5`, O'Brien-Fleming): the budget by
  simulation (`stats.group_sequential.budget_for_power`, 20,000 studies per candidate budget).
  Its statistic is McNemar's uncorrected score Z, less conservative than the exact McNemar of
  the fixed n; "z-test, 1 look" is the fixed-n test of that same statistic (`--looks 1`), the
  fair reference for what the looks cost.

Then each is simulated at its budget, seeded, REPS studies under the effect and REPS under no
difference (the same discordance): power, level (each with its Monte Carlo se), E[N|H1] and
E[N|H0] in trial pairs fed (concordant pairs included), and both as multiples of the fixed n
(exact McNemar, `plan`, of the same sidedness). The e-processes are simulated pair by pair
(not from the exact computation they were planned with). Prints Markdown tables.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from evalharness.stats import group_sequential as gs
from evalharness.stats.power import plan
from evalharness.stats.sequential import EProcess, budget_for_power, planned_share

ALPHA, POWER, REPS = 0.05, 0.8, 4000
ROWS = [(0.05, 0.10), (0.05, 0.46), (0.10, 0.15), (0.10, 0.20), (0.10, 0.46), (0.20, 0.25),
        (0.20, 0.46)]  # fmt: skip
CHUNK = 2_000_000  # uniforms per simulated block


def simulate_e(
    process: EProcess, p10: float, p01: float, budget: int, rng: np.random.Generator
) -> tuple[float, float]:
    """P(reject) and the mean pairs fed, REPS studies pair by pair, looking after each pair."""
    rejected, pairs = 0, 0.0
    rows = max(1, CHUNK // budget)
    for start in range(0, REPS, rows):
        m = min(rows, REPS - start)
        u = rng.random((m, budget))
        disc = u < p10 + p01
        k, n = np.cumsum(u < p10, axis=1), np.cumsum(disc, axis=1)
        hit = np.zeros_like(disc)  # E moves only at a discordant pair: evaluate it there
        hit[disc] = process.log_e(k[disc], n[disc]) >= math.log(1 / ALPHA)
        stopped = hit.any(axis=1)
        rejected += int(stopped.sum())
        pairs += float(np.where(stopped, hit.argmax(axis=1) + 1, budget).sum())
    return rejected / REPS, pairs / REPS


def se(p: float) -> float:
    return math.sqrt(max(p * (1 - p), 1e-9) / REPS)


def row(
    gap: float, psi: float, fixed: int, name: str, budget: int, h1: tuple[float, float],
    h0: tuple[float, float],
) -> str:  # fmt: skip
    (power, n1), (level, n0) = h1, h0
    return (
        f"| {gap:.2f} | {psi:.2f} | {fixed} | {name} | {budget} ({budget / fixed:.2f}x) |"
        f" {power:.3f} ({se(power):.3f}) | {level:.3f} ({se(level):.3f}) |"
        f" {n1:.0f} ({n1 / fixed:.2f}x) | {n0:.0f} ({n0 / fixed:.2f}x) |"
    )


def table(alternative: str, rng: np.random.Generator) -> list[tuple[float, float, float, float]]:
    """Print one table; return (gap, psi, hedged / mixture E[N|H1], ... E[N|H0]) per row."""
    print(f"\n{alternative}:\n")
    print(
        "| gap | discordance | fixed n | design | max pairs | power (se) | level (se) |"
        " E[N|H1] | E[N|H0] |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    ratios = []
    for gap, psi in ROWS:
        p10, p01 = (psi + gap) / 2, (psi - gap) / 2
        fixed = plan(p10, p01, ALPHA, POWER, "auto", alternative=alternative).pairs
        q = planned_share(gap, psi)
        used: dict[str, tuple[float, float]] = {}
        for name in ("mixture", "planned", "hedged"):
            process = EProcess(name, alternative, None if name == "mixture" else q)
            budget, _ = budget_for_power(process, ALPHA, p10, p01, POWER, 2 * fixed)
            h1 = simulate_e(process, p10, p01, budget, rng)
            h0 = simulate_e(process, psi / 2, psi / 2, budget, rng)
            used[name] = (h1[1], h0[1])
            print(row(gap, psi, fixed, name, budget, h1, h0), flush=True)
        for looks in (1, 3, 5):  # 1 look: the fixed-n test of the same statistic
            budget = gs.budget_for_power(looks, ALPHA, alternative, p10, p01, POWER, fixed)
            sims = [
                gs.simulate(looks, budget, ALPHA, alternative, a, b, REPS, rng)
                for a, b in ((p10, p01), (psi / 2, psi / 2))
            ]
            h1, h0 = ((s.power, s.expected_pairs) for s in sims)
            name = f"OBF {looks} looks" if looks > 1 else "z-test, 1 look"
            print(row(gap, psi, fixed, name, budget, h1, h0), flush=True)
        mix, hedged = used["mixture"], used["hedged"]
        ratios.append((gap, psi, hedged[0] / mix[0], hedged[1] / mix[1]))
    return ratios


def main() -> None:
    began = time.monotonic()
    rng = np.random.default_rng(0)
    print(f"alpha {ALPHA}, power {POWER}, {REPS} simulated studies per cell (seed 0)")
    summary = {alt: table(alt, rng) for alt in ("two-sided", "one-sided")}
    print("\nhedged / mixture, expected pairs fed:\n")
    print("| gap | discordance | two-sided H1 | two-sided H0 | one-sided H1 | one-sided H0 |")
    print("|---|---|---|---|---|---|")
    for two, one in zip(summary["two-sided"], summary["one-sided"], strict=True):
        print(
            f"| {two[0]:.2f} | {two[1]:.2f} | {two[2]:.2f} | {two[3]:.2f} | {one[2]:.2f} |"
            f" {one[3]:.2f} |"
        )
    print(f"\n({time.monotonic() - began:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
