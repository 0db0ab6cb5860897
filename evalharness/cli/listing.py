"""`evalharness suites` and `evalharness policies`."""

from __future__ import annotations

import importlib.util

import click


@click.command()
def suites() -> None:
    """List the built-in suites (scenario files) and the suite adapters."""
    from evalharness.report.tables import render
    from evalharness.scenarios import builtin_scenarios, parse_scenario
    from evalharness.suites import ADAPTERS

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
        module = info.requires_module
        ok = importlib.util.find_spec(module) is not None
        rows.append([info.name, "available" if ok else f"missing ({info.requires})", info.summary])
    click.echo(render(["adapter", "status", "benchmark"], rows, align="lll"))


@click.command()
def policies() -> None:
    """List the installed policy plugins (entry-point group evalharness.policies)."""
    from evalharness.policies.loader import list_plugins
    from evalharness.report.tables import render

    rows = [
        [f"plugin:{p.name}", p.status, p.distribution, p.target, p.detail] for p in list_plugins()
    ]
    click.echo(render(["spec", "status", "package", "target", "detail"], rows, align="lllll"))
