"""`evalharness suites` and `evalharness policies`."""

from __future__ import annotations

import importlib.util

import click

from evalharness.cli import exit_codes


@click.command(epilog=exit_codes(0, 2))
@click.option(
    "--tasks",
    "suite",
    default=None,
    metavar="NAME|FILE",
    help="List the tasks of this suite (a built-in name or a scenario .toml file).",
)
def suites(suite: str | None) -> None:
    """List the built-in suites (scenario files) and the suite adapters, or the tasks of one
    suite."""
    from evalharness.report.tables import render
    from evalharness.scenarios import builtin_scenarios, load_scenario, parse_scenario
    from evalharness.suites import ADAPTERS

    if suite is not None:
        sc = load_scenario(suite)
        click.echo(f"{sc.name} (adapter {sc.adapter}, seed {sc.seed}, {sc.n_trials} trials)")
        rows = [[t.name, t.episodes, t.trials, t.horizon, t.instruction or "-"] for t in sc.tasks]
        headers = ["task", "episodes", "trials", "horizon", "instruction"]
        click.echo(render(headers, rows, align="lrrrl"))
        return

    rows = []
    for name, text in builtin_scenarios().items():
        sc = parse_scenario(text, f"{name}.toml")
        rows.append([name, sc.adapter, len(sc.tasks), sc.n_trials, sc.seed, sc.description])
    click.echo(
        render(["suite", "adapter", "tasks", "trials", "seed", "description"], rows, align="llrrrl")
    )
    click.echo()
    rows = []
    for info in ADAPTERS.values():
        if info.runtime is not None:
            from evalharness.runtime import get_runtime

            ok = get_runtime(info.runtime).status() == "installed"
        else:
            ok = importlib.util.find_spec(info.requires_module) is not None
        rows.append([info.name, "available" if ok else f"missing ({info.requires})", info.summary])
    click.echo(render(["adapter", "status", "benchmark"], rows, align="lll"))


@click.command(epilog=exit_codes(0))
def policies() -> None:
    """List the installed policy plugins (entry-point group evalharness.policies)."""
    from evalharness.policies.loader import list_plugins
    from evalharness.report.tables import render

    rows = [
        [f"plugin:{p.name}", p.status, p.distribution, p.target, p.detail] for p in list_plugins()
    ]
    click.echo(render(["spec", "status", "package", "target", "detail"], rows, align="lllll"))
