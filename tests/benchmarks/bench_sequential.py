"""Sequential vs fixed design (run by `nox -s bench`; not part of the test suite).

For true gaps of 5, 10 and 20 points and discordances from strong common random numbers to
independent trials: the fixed design's pairs for 80 % power (exact McNemar, `plan`), and the
anytime-valid e-process of `run --sequential-against` (Beta(1/2, 1/2) mixture, a look after every
pair) with the smallest budget (a multiple of the fixed n) that reaches the same power, and its
expected number of rollouts. Seeded simulation; prints a Markdown table.
"""

from __future__ import annotations

import numpy as np

from evalharness.stats.power import plan
from evalharness.stats.sequential import e_value

ALPHA, POWER, REPS = 0.05, 0.8, 1500


def sequential(
    p10: float, p01: float, budget: int, rng: np.random.Generator
) -> tuple[float, float]:
    stops, rejected = [], 0
    for _ in range(REPS):
        u = rng.random(budget)
        a_only, b_only = u < p10, (u >= p10) & (u < p10 + p01)
        k, n = np.cumsum(a_only), np.cumsum(a_only | b_only)
        e = np.where(n > 0, e_value(k, np.maximum(n, 1)), 1.0)
        hit = np.flatnonzero(e >= 1 / ALPHA)
        rejected += bool(len(hit))
        stops.append(hit[0] + 1 if len(hit) else budget)
    return rejected / REPS, float(np.mean(stops))


def main() -> None:
    rng = np.random.default_rng(0)
    print(
        "| gap | discordance | fixed pairs (80 %) | sequential budget | its power | E[rollouts] | vs fixed |"
    )
    print("|---|---|---|---|---|---|---|")
    for gap in (0.05, 0.10, 0.20):
        for psi in (gap + 0.05, 2 * gap, 0.46):
            p10, p01 = (psi + gap) / 2, (psi - gap) / 2
            fixed = plan(p10, p01, ALPHA, POWER, "auto").pairs
            for mult in (1.0, 1.25, 1.5, 2.0, 2.5, 3.0):
                budget = int(fixed * mult)
                power, mean_n = sequential(p10, p01, budget, rng)
                if power >= POWER:
                    break
            print(
                f"| {gap:.2f} | {psi:.2f} | {fixed} | {budget} ({mult:g}x) | {power:.3f} |"
                f" {mean_n:.0f} | {mean_n / fixed:.2f} |"
            )


if __name__ == "__main__":
    main()
