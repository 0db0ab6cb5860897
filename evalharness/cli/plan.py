"""`evalharness plan`: how many pairs, scenes and trials a comparison needs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import METHODS, PROBABILITY, FiniteFloatRange

_RATE = FiniteFloatRange(0, 1)


def _rates(value: str | None) -> tuple[float, float] | None:
    from evalharness.errors import EvalHarnessError

    if value is None:
        return None
    try:
        a, b = (float(x) for x in value.split(","))
    except ValueError:
        raise EvalHarnessError(f"--rates takes two success rates A,B, got {value!r}") from None
    if not (0 < a < 1 and 0 < b < 1):
        raise EvalHarnessError(f"--rates must be in (0, 1), got {value!r}")
    return a, b


@click.command(epilog=exit_codes(0, 2))
@click.option("--p10", type=_RATE, default=None, help="P(only the baseline succeeds).")
@click.option("--p01", type=_RATE, default=None, help="P(only the candidate succeeds).")
@click.option(
    "--rates",
    default=None,
    metavar="A,B",
    help="Success rates of baseline and candidate (instead of --p10/--p01).",
)
@click.option(
    "--discordance",
    type=_RATE,
    default=None,
    help="With --rates: P(the two disagree on a trial) (default: independent trials).",
)
@click.option(
    "--alpha",
    type=PROBABILITY,
    default=0.05,
    show_default=True,
    help="Level of the test the plan is for.",
)
@click.option(
    "--power",
    type=PROBABILITY,
    default=0.8,
    show_default=True,
    help="Probability of a significant result under the planned effect.",
)
@click.option(
    "--method",
    type=click.Choice(METHODS),
    default="auto",
    show_default=True,
    help="The McNemar variant whose exact power is computed (as compare's --method).",
)
@click.option("--scenes", type=click.IntRange(min=1), default=None, help="Scenes of the design.")
@click.option(
    "--trials-per-scene",
    type=click.IntRange(min=1),
    default=None,
    help="Trials per scene of the design (with --scenes).",
)
@click.option(
    "--dispersion",
    type=FiniteFloatRange(0, 1, max_open=True),
    default=0.0,
    show_default=True,
    help="Scene heterogeneity: the intra-class correlation of success across scenes.",
)
@click.option(
    "--effect-sd",
    type=FiniteFloatRange(min=0),
    default=0.0,
    show_default=True,
    help="Spread (sd) of the gap between the policies across scenes.",
)
@click.option(
    "--pilot",
    nargs=2,
    type=click.Path(path_type=Path),
    default=None,
    metavar="A.mcap B.mcap",
    help="Estimate rates, dispersion, effect spread and discordance from two paired runs.",
)
@click.option(
    "--budget",
    type=click.IntRange(min=1),
    default=None,
    metavar="ROLLOUTS",
    help="Search the cheapest scenes x trials-per-scene design within this many rollouts.",
)
@click.option(
    "--inference",
    type=click.Choice(["scenes", "population", "both"]),
    default="both",
    show_default=True,
    help="Whose power to simulate: McNemar's (these scenes), the cluster sign-flip test's (the"
    " scene population), or both.",
)
@click.option(
    "--sims",
    type=click.IntRange(min=100),
    default=2000,
    show_default=True,
    help="Simulated studies per power estimate (its Monte Carlo error is printed).",
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Seed of the simulations (the same seed, the same printed plan).",
)
@click.option(
    "--noise",
    type=click.Choice(["controlled", "not-controlled"]),
    default="controlled",
    show_default=True,
    help="Whether both policies draw their noise from the trial's seed (common random numbers;"
    " every plugin and `serve`d policy does). not-controlled (an openpi server): a pair's two"
    " trials share only the scene, so their outcomes are independent given it; --discordance"
    " cannot be set then, and a pilot's is not used.",
)
@click.option(
    "--alternative",
    type=click.Choice(["two-sided", "one-sided"]),
    default="two-sided",
    show_default=True,
    help="Plan for the two-sided test (compare's p) or the one-sided test of the planned"
    " direction (the gate's default); one-sided is planned for pairs (--p10/--p01, --rates).",
)
@click.option(
    "--conservative",
    is_flag=True,
    help="With --pilot: plan for the pilot's least favourable plausible effect (the gap at the"
    " end of its 95% interval nearest 0, the discordance at its upper bound), not its point"
    " estimates.",
)
@click.option(
    "--sequential",
    is_flag=True,
    help="Also plan `run --sequential-against` for the pairs' effect: every design's budget"
    " (--max-trials) for --power, with its expected trial pairs under the effect and under no"
    " difference, and a recommended design with its run options.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the plan as JSON.")
def plan(
    p10: float | None,
    p01: float | None,
    rates: str | None,
    discordance: float | None,
    alpha: float,
    power: float,
    method: str,
    scenes: int | None,
    trials_per_scene: int | None,
    dispersion: float,
    effect_sd: float,
    pilot: tuple[Path, Path] | None,
    budget: int | None,
    inference: str,
    sims: int,
    seed: int,
    noise: str,
    alternative: str,
    conservative: bool,
    sequential: bool,
    as_json: bool,
) -> None:
    """Plan a paired comparison.

    \b
    Pairs: Connor's (1987) formula and the smallest n whose exact power, for the test you will
    run, reaches --power, for the gap p10 - p01 (or from --rates and --discordance); printed as
    compare prints it, diff = candidate - baseline = p01 - p10.
    Scenes (--scenes/--trials-per-scene, --budget or --pilot): power of the harness's own tests
    (McNemar for these scenes, the cluster sign-flip for the scene population) simulated with
    scene heterogeneity (--dispersion, --effect-sd), and with --budget the cheapest design."""
    from evalharness.errors import EvalHarnessError
    from evalharness.stats.design import Effect

    pair_rates = _rates(rates)
    estimated: dict[str, float] = {}
    if conservative and pilot is None:
        raise EvalHarnessError("--conservative plans from a pilot: give --pilot A.mcap B.mcap")
    try:
        if pilot is not None:
            effect, estimated = _pilot_effect(pilot, conservative)
        elif pair_rates is not None:
            effect = Effect(pair_rates[0], pair_rates[1], dispersion, effect_sd, discordance)
        else:
            effect = None
    except ValueError as exc:
        raise EvalHarnessError(str(exc)) from None
    if noise == "not-controlled":
        if discordance is not None:
            raise EvalHarnessError(
                "--discordance with --noise not-controlled: without common noise a pair agrees"
                " only through its scene (--dispersion), so the trials are independent given it"
            )
        if effect is not None and effect.discordance is not None:  # a pilot's estimate
            from dataclasses import replace

            effect = replace(effect, discordance=None)  # independent given the scene
        click.echo(
            "note: noise not controlled: a pair's trials share only their scene, independent"
            " given it (discordance: independent)",
            err=True,
        )
    design_mode = scenes is not None or budget is not None or pilot is not None
    if not design_mode:
        if effect is not None:
            delta = effect.rate_a - effect.rate_b
            psi = effect.discordance or effect.discordance_range[1]
            p10, p01 = (psi + delta) / 2, (psi - delta) / 2
        if p10 is None or p01 is None:
            raise EvalHarnessError("plan needs --p10 and --p01, or --rates A,B")
        _pairs(p10, p01, alpha, power, method, as_json, alternative, sequential, seed)
        return
    if sequential:
        raise EvalHarnessError("--sequential plans pairs (--p10/--p01 or --rates), not scenes")
    if effect is None:
        raise EvalHarnessError("a design with scenes needs --rates A,B or --pilot A.mcap B.mcap")
    if alternative == "one-sided":
        raise EvalHarnessError(
            "--alternative one-sided is planned for pairs (--p10/--p01 or --rates without"
            " scenes) so far; a design with scenes simulates the two-sided tests"
        )
    _design(effect, estimated, scenes, trials_per_scene, budget, inference, alpha, power, sims,
            seed, as_json)  # fmt: skip


MIN_PILOT_DISCORDANT = 20  # below this a pilot's gap and discordance are rough guesses


def _pilot_effect(pilot: tuple[Path, Path], conservative: bool) -> tuple[Any, dict[str, float]]:
    """The planning inputs from two paired pilot runs; a warning when they rest on few
    discordant pairs, and with `conservative` the least favourable plausible effect."""
    from dataclasses import replace

    from evalharness.errors import EvalHarnessError
    from evalharness.pairing import pair_runs
    from evalharness.record.reader import read_run
    from evalharness.stats.design import effect_from_pilot
    from evalharness.stats.intervals import clopper_pearson, tango

    a, b = read_run(pilot[0], records=False), read_run(pilot[1], records=False)
    frame = pair_runs(a, b, allow_partial=True).frame
    frame_a = frame.rename(columns={"success_base": "success"})[
        ["key", "task", "episode", "success"]
    ]
    frame_b = frame.rename(columns={"success_other": "success"})[
        ["key", "task", "episode", "success"]
    ]
    effect, estimated = effect_from_pilot(frame_a, frame_b)
    sa, so = frame["success_base"].astype(bool), frame["success_other"].astype(bool)
    nb, nc = int((sa & ~so).sum()), int((~sa & so).sum())
    n = len(frame)
    both = int((sa & so).sum())
    estimated.update(pilot_b=float(nb), pilot_c=float(nc), pilot_pairs=float(n))
    if nb + nc < MIN_PILOT_DISCORDANT or min(nb, nc) == 0:
        click.echo(
            f"warning: the pilot has {nb + nc} discordant pairs (b={nb} c={nc}): its gap and"
            " discordance are point estimates"
            + (" on a boundary (one side never won)" if min(nb, nc) == 0 else "")
            + ", so the power below is optimistic;"
            + (" this plan is the conservative one" if conservative else " --conservative plans"
               " for the least favourable plausible effect")
            + f" (at least {MIN_PILOT_DISCORDANT} discordant pairs make a pilot informative)",
            err=True,
        )  # fmt: skip
    if not conservative:
        return effect, estimated
    gap = tango(both, nc, nb, n - both - nb - nc)  # candidate - baseline, 95%
    if gap.low <= 0 <= gap.high:
        raise EvalHarnessError(
            f"--conservative: the pilot's gap {100 * gap.estimate:+.1f} pts has a 95% interval"
            f" [{100 * gap.low:.1f}, {100 * gap.high:.1f}] that includes 0: no effect can be"
            " planned from it; plan for the smallest effect that matters with --rates"
        )
    small = gap.low if gap.low > 0 else gap.high  # the end nearest 0
    disc = clopper_pearson(nb + nc, n).high
    rate_b = float(min(max(effect.rate_a + small, 1e-3), 1 - 1e-3))
    cautious = replace(effect, rate_b=rate_b, discordance=None)
    low, high = cautious.discordance_range
    upper = float(min(max(disc, low), high))
    cautious = replace(cautious, discordance=upper)
    estimated.update(conservative_gap=small, conservative_discordance=upper)
    return cautious, estimated


def _pairs(
    p10: float,
    p01: float,
    alpha: float,
    power: float,
    method: str,
    as_json: bool,
    alternative: str = "two-sided",
    sequential: bool = False,
    seed: int = 0,
) -> None:
    from evalharness.errors import EvalHarnessError
    from evalharness.stats.power import plan as make_plan
    from evalharness.stats.power import sequential_plans

    try:
        result = make_plan(p10, p01, alpha, power, method, alternative=alternative)
        designs = (
            sequential_plans(p10, p01, alpha, power, alternative, seed=seed) if sequential else []
        )
    except ValueError as exc:
        raise EvalHarnessError(str(exc)) from None
    connor = int(-(-result.connor // 1))
    if as_json:
        out = {
            "p10": p10, "p01": p01, "diff": p01 - p10, "delta": p10 - p01, "psi": p10 + p01,
            "alpha": alpha, "alternative": alternative, "power": power, "method": method,
            "connor": result.connor, "connor_pairs": connor, "exact_pairs": result.pairs,
            "exact_power": result.exact_power,
        }  # fmt: skip
        if sequential:
            out["sequential"] = [d.to_json() for d in designs]
            out["recommended"] = _recommend(designs, p10, p01, alternative)
        click.echo(json.dumps(out, indent=2))
        return
    click.echo(
        f"diff (candidate - baseline, as compare) = p01 - p10 = {p01 - p10:+.4f}, discordance"
        f" psi = {p10 + p01:.4f}, alpha = {alpha} {alternative}, power = {power}"
    )
    click.echo(f"Connor (normal approximation): {result.connor:.2f} -> {connor} pairs")
    click.echo(f"exact ({method} McNemar): {result.pairs} pairs (power {result.exact_power:.4f})")
    if sequential:
        _print_sequential(designs, result.pairs, p10, p01, alternative, power)


def _recommend(designs: list[Any], p10: float, p01: float, alternative: str) -> dict[str, Any]:
    """The hedged e-process: anytime-valid (stop or extend whenever), near the planned
    design's cost at the planned effect, and it keeps the mixture's quick stop when the effect
    is larger than planned; and its `run` options."""
    hedged = next(d for d in designs if d.design == "hedged")
    options = [
        "--sequential-design", "hedged", "--planned-gap", f"{abs(p10 - p01):.6g}",
        "--planned-discordance", f"{p10 + p01:.6g}", "--max-trials", str(hedged.budget),
    ]  # fmt: skip
    if alternative == "one-sided":
        options += ["--alternative", "one-sided"]
    return {"design": "hedged", "budget": hedged.budget, "run_options": options}


def _print_sequential(
    designs: list[Any], fixed: int, p10: float, p01: float, alternative: str, power: float
) -> None:
    from evalharness.report.tables import render

    rows = [
        [
            d.design if d.looks is None else f"group-sequential, {d.looks} looks",
            f"{d.budget} ({d.budget / fixed:.2f}x)",
            f"{d.power:.3f}",
            f"{d.expected_h1:.0f} ({d.expected_h1 / fixed:.2f}x)",
            f"{d.expected_h0:.0f} ({d.expected_h0 / fixed:.2f}x)",
            d.how,
        ]
        for d in designs
    ]
    click.echo(
        f"\nsequential (run --sequential-against, {alternative}): the budget (--max-trials) for"
        f" power {power}, expected trial pairs under this effect (H1) and under no difference"
        f" (H0), against the fixed {fixed}"
    )
    click.echo(render(["design", "--max-trials", "power", "E[N|H1]", "E[N|H0]", "how"], rows))
    chosen = _recommend(designs, p10, p01, alternative)
    click.echo(
        "recommended: hedged (anytime-valid; near the planned design's cost at this effect, and"
        " the mixture's quick stop when the effect is larger): run ... --sequential-against"
        " BASELINE.mcap " + " ".join(chosen["run_options"])
    )
    click.echo(
        "planned: the fewest rollouts of the anytime-valid designs at this effect, slow when the"
        " effect is smaller than planned; group-sequential (--looks K --max-trials N): valid only"
        " at its K looks, with N fixed in advance"
    )


def _design(
    effect: Any,
    estimated: dict[str, float],
    scenes: int | None,
    trials: int | None,
    budget: int | None,
    inference: str,
    alpha: float,
    target: float,
    sims: int,
    seed: int,
    as_json: bool,
) -> None:
    from evalharness.errors import EvalHarnessError
    from evalharness.report.tables import render
    from evalharness.stats.design import power, search

    kinds = ["scenes", "population"] if inference == "both" else [inference]
    out: dict[str, Any] = {
        "effect": {**effect.__dict__, "rho": effect.rho, "shift": effect.shift},
        "alpha": alpha,
    }
    if estimated:
        out["pilot"] = estimated
    lines = [
        f"rates {effect.rate_a:.3f} -> {effect.rate_b:.3f}, dispersion {effect.dispersion:.3f},"
        f" effect sd {effect.effect_sd:.3f}, discordance"
        f" {f'{effect.discordance:.3f}' if effect.discordance is not None else 'independent'},"
        f" alpha {alpha}, {sims} simulated studies per design"
    ]
    if budget is not None:
        for kind in kinds:
            designs, best = search(effect, budget, kind, alpha, target, sims, seed)
            out[f"search_{kind}"] = {
                "designs": [d.to_json() for d in designs],
                "cheapest": best.to_json() if best else None,
            }
            rows = [[d.scenes, d.trials_per_scene, d.rollouts, f"{d.power:.3f}", f"{d.mc_se:.3f}"]
                    for d in designs]  # fmt: skip
            lines += ["", f"{kind}: designs within {budget} rollouts"]
            lines.append(render(["scenes", "trials/scene", "rollouts", "power", "MC se"], rows))
            lines.append(
                f"cheapest reaching power {target}: {best.scenes} scenes x"
                f" {best.trials_per_scene} trials ({best.rollouts} rollouts)"
                if best
                else f"no design within {budget} rollouts reaches power {target}"
            )
    else:
        if scenes is None or trials is None:
            raise EvalHarnessError("give --scenes and --trials-per-scene, or --budget to search")
        for kind in kinds:
            d = power(effect, scenes, trials, kind, alpha, sims, seed)
            out[kind] = d.to_json()
            lines.append(
                f"{kind}: {scenes} scenes x {trials} trials: power {d.power:.3f}"
                f" (MC se {d.mc_se:.3f}); simulated rates {d.simulated_rate_a:.3f} ->"
                f" {d.simulated_rate_b:.3f}, discordance {d.simulated_discordance:.3f}"
            )
    click.echo(json.dumps(out, indent=2) if as_json else "\n".join(lines))
