"""`evalharness serve`: one policy, served to simulator workers over the network."""

from __future__ import annotations

import ipaddress
import json
import os
import socket
from pathlib import Path

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import FiniteFloatRange, policy_options


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


@click.command(epilog=exit_codes(0, 2, 130))
@policy_options
@click.option("--checkpoint", default=None, metavar="PATH", help="Handed to the policy factory.")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to bind.")
@click.option("--port", type=click.IntRange(0, 65535), required=True, help="0: any free port.")
@click.option(
    "--allow-remote",
    is_flag=True,
    help="Allow a --host that is not loopback (anyone who can reach it and has the token can"
    " query the policy).",
)
@click.option(
    "--max-batch",
    type=click.IntRange(min=1),
    default=16,
    show_default=True,
    help="Most act requests answered by one act_batch call.",
)
@click.option(
    "--max-wait-ms",
    type=FiniteFloatRange(min=0),
    default=0.0,
    show_default=True,
    help="How long a batch waits for more requests (it stops early when every open trial"
    " is waiting).",
)
@click.option(
    "--max-message-mb",
    type=FiniteFloatRange(min=0.001),
    default=64.0,
    show_default=True,
    help="Largest frame accepted.",
)
@click.option("--ready-file", type=click.Path(dir_okay=False, path_type=Path), hidden=True)
@click.option("--parent-pid", type=int, default=None, hidden=True)
@click.option(
    "--stats-file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the batching statistics (JSON) here when the server stops.",
)
@click.option("--quiet", is_flag=True, help="Print nothing but errors.")
def serve(
    policy_spec: str,
    policy_args: tuple[str, ...],
    checkpoint: str | None,
    host: str,
    port: int,
    allow_remote: bool,
    max_batch: int,
    max_wait_ms: float,
    max_message_mb: float,
    ready_file: Path | None,
    parent_pid: int | None,
    stats_file: Path | None,
    quiet: bool,
) -> None:
    """Build the policy once and serve it (protocol: msgpack over a websocket, see README)
    to `run --policy remote:HOST:PORT`. Binds loopback by default. Clients must present the
    token: $EVALHARNESS_TOKEN, or one generated here and printed."""
    import asyncio
    import secrets

    from evalharness.errors import EvalHarnessError
    from evalharness.policies.loader import (
        build_policy,
        close_quietly,
        parse_policy_args,
        policy_identity,
    )
    from evalharness.service.local import TOKEN_ENV
    from evalharness.service.server import PolicyServer

    if not allow_remote and not _is_loopback(host):
        raise EvalHarnessError(
            f"--host {host} is not a loopback address: pass --allow-remote to serve the policy"
            " beyond this machine (the token is then the only protection)"
        )
    if policy_spec.startswith("remote:"):
        raise EvalHarnessError("serve builds a local policy; it cannot serve remote: specs")
    args = parse_policy_args(policy_args)
    token = os.environ.get(TOKEN_ENV) or ""
    generated = not token
    if generated:
        token = secrets.token_urlsafe(32)
    policy = build_policy(policy_spec, checkpoint, args)
    identity = policy_identity(policy_spec, checkpoint, args)  # after the import: its sources
    server = PolicyServer(
        policy, identity, token, max_batch, max_wait_ms, int(max_message_mb * (1 << 20))
    )

    def ready(bound: int) -> None:
        if not quiet:
            what = "batched" if server.batched else "one trial at a time (no act_batch)"
            click.echo(f"serving {policy_spec} on ws://{host}:{bound} (protocol 1, {what})")
            click.echo(
                f"token: {token}" if generated else "token: from $EVALHARNESS_TOKEN", err=False
            )
        if ready_file is not None:
            tmp = ready_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"port": bound, "pid": os.getpid()}))
            tmp.replace(ready_file)

    async def main() -> None:
        tasks = [asyncio.create_task(server.serve_forever(host, port, ready))]
        if parent_pid is not None:
            tasks.append(asyncio.create_task(_watch_parent(parent_pid)))
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in done:
            task.result()

    try:
        asyncio.run(main())
    except OSError as exc:
        raise EvalHarnessError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    finally:
        if stats_file is not None:
            stats_file.write_text(json.dumps(server.stats.to_json()))
        close_quietly(policy)


async def _watch_parent(pid: int) -> None:
    """Return when process `pid` is gone (the run that started this service was killed)."""
    import asyncio

    while True:
        await asyncio.sleep(1.0)
        if os.getppid() != pid:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return
