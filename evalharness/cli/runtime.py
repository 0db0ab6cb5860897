"""`evalharness runtime`: the separate Python environments of suites whose packages conflict
with ours (LIBERO needs robosuite 1.4; see evalharness.runtime)."""

from __future__ import annotations

import click

from evalharness.cli import exit_codes


@click.group(epilog=exit_codes(0, 2))
def runtime() -> None:
    """Install or list the Python runtimes that some suites run their workers in."""


@runtime.command("install", epilog=exit_codes(0, 2))
@click.argument("name")
@click.option("--force", is_flag=True, help="Reinstall even if it is installed.")
def install_cmd(name: str, force: bool) -> None:
    """Create the runtime NAME (e.g. libero) and install its pinned packages."""
    from evalharness.runtime import install

    install(name, force=force, say=lambda line: click.echo(line, err=True))


@runtime.command("list", epilog=exit_codes(0))
def list_cmd() -> None:
    """Show each runtime, where it lives and whether it is installed."""
    from evalharness.report.tables import render
    from evalharness.runtime import RUNTIMES, get_runtime

    rows = []
    for name, spec in RUNTIMES.items():
        rt = get_runtime(name)
        rows.append([name, rt.status(), str(rt.path), spec.summary])
    click.echo(render(["runtime", "status", "path", "packages"], rows, align="llll"))
