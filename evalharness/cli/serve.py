"""`evalharness serve`: one policy, served to simulator workers over the network."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import socket
import sys
from pathlib import Path

import click

from evalharness.cli.options import FiniteFloatRange, local_policy_options


def _listen_socket(host: str, port: int, allow_remote: bool) -> socket.socket:
    """Resolve `host` once, check what it resolved to, and bind exactly that address (a second
    lookup could give another one)."""
    from evalharness.errors import EvalHarnessError

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except OSError as exc:
        reason = exc.strerror or exc
        raise EvalHarnessError(f"--host {host}: cannot resolve it ({reason})") from None
    family, kind, proto, _, address = infos[0]
    if not allow_remote and not ipaddress.ip_address(address[0]).is_loopback:
        raise EvalHarnessError(
            f"--host {host} is not a loopback address ({address[0]}): pass --allow-remote to"
            " serve the policy beyond this machine (see the README: use an SSH tunnel)"
        )
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise EvalHarnessError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    return sock


def _more_descriptors() -> None:
    """Raise the soft limit on open files to the hard one (connections are capped by
    --max-connections, not by running out of descriptors)."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < hard:
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))


_SERVE_EXITS = {
    0: "success (stopped because the run that started it is gone)",
    2: "bad input or usage (unknown policy, bad token, address not loopback or in use)",
    130: "stopped by Ctrl-C or SIGTERM (clients are told 1001 going away)",
}


def _into_lerobot_runtime(policy_spec: str) -> None:
    """A LeRobot policy is served by the LeRobot runtime's interpreter: this process becomes
    that one (same arguments, same open descriptors), unless it is that one already."""
    import importlib.util

    from evalharness.policies.lerobot_dir import LeRobotDir, parse_lerobot

    LeRobotDir.load(parse_lerobot(policy_spec))  # a wrong directory: one line, here
    if importlib.util.find_spec("lerobot") is not None:
        return
    from evalharness.runtime import get_runtime
    from evalharness.runtime.base import cli_command

    runtime = get_runtime("lerobot").require("a LeRobot policy")
    command = cli_command(runtime, sys.argv[1:])
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(command[0], command, runtime.environ())  # the token and all else pass on


@click.command(
    epilog="\b\nExit codes:\n"
    + "\n".join(f"  {code:<3} {text}" for code, text in _SERVE_EXITS.items())
    + "\n  70  internal error (a bug; --debug shows the traceback)\n"
)
@local_policy_options
@click.option("--checkpoint", default=None, metavar="PATH", help="Handed to the policy factory.")
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to bind (loopback unless --allow-remote; IPv6 as ::1 or [::1]).",
)
@click.option("--port", type=click.IntRange(0, 65535), default=None, help="0: any free port.")
@click.option(
    "--allow-remote",
    is_flag=True,
    help="Allow a --host that is not loopback. Frames are not encrypted (the token never"
    " crosses the wire): across machines, prefer an SSH tunnel to a loopback server.",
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
    "--instances",
    type=click.IntRange(min=1, max=256),
    default=1,
    show_default=True,
    help="For a policy without act_batch: build it N times and run N trials at a time (each"
    " trial pinned to one instance; others wait their turn).",
)
@click.option(
    "--max-message-mb",
    type=FiniteFloatRange(min=0.001, max=1024),
    default=64.0,
    show_default=True,
    help="Largest frame accepted from an authenticated client.",
)
@click.option(
    "--max-connections",
    type=click.IntRange(min=1, max=65536),
    default=256,
    show_default=True,
    help="Most open connections; more are refused (one log line each).",
)
@click.option(
    "--max-pending",
    type=click.IntRange(min=1, max=65536),
    default=32,
    show_default=True,
    help="Most connections still without their hello; a new one drops the oldest.",
)
@click.option(
    "--idle-timeout",
    type=FiniteFloatRange(min=0.1),
    default=60.0,
    show_default=True,
    metavar="SECONDS",
    help="A trial of a policy without act_batch whose client is silent this long loses its"
    " instance (its client records the trial as error).",
)
@click.option("--ready-file", type=click.Path(dir_okay=False, path_type=Path), hidden=True)
@click.option("--parent-pid", type=int, default=None, hidden=True)
@click.option("--listen-fd", type=int, default=None, hidden=True)
@click.option(
    "--stats-file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the serving statistics (JSON) here when the server stops.",
)
@click.option("--quiet", is_flag=True, help="Print nothing but errors (needs $EVALHARNESS_TOKEN).")
def serve(
    policy_spec: str,
    policy_args: tuple[str, ...],
    checkpoint: str | None,
    host: str,
    port: int | None,
    allow_remote: bool,
    max_batch: int,
    max_wait_ms: float,
    instances: int,
    max_message_mb: float,
    max_connections: int,
    max_pending: int,
    idle_timeout: float,
    ready_file: Path | None,
    parent_pid: int | None,
    listen_fd: int | None,
    stats_file: Path | None,
    quiet: bool,
) -> int:
    """Build the policy once and serve it (protocol: msgpack over a websocket, see README)
    to `run --policy remote:HOST:PORT`. Binds loopback by default. Clients must prove they
    know the token ($EVALHARNESS_TOKEN, or one generated here and printed); it never crosses
    the wire. SIGTERM or Ctrl-C closes every connection (code 1001) and exits 130."""
    import asyncio
    import secrets
    import signal

    from evalharness.errors import EvalHarnessError
    from evalharness.policies.loader import (
        build_policy,
        close_quietly,
        parse_policy_args,
        policy_identity,
    )
    from evalharness.service import protocol as wire
    from evalharness.service.local import TOKEN_ENV
    from evalharness.service.server import PolicyServer

    if policy_spec.startswith("remote:"):
        raise EvalHarnessError(
            "serve builds a local policy (plugin:NAME, module:attr, file.py:attr); a remote:"
            " policy is served already"
        )
    if policy_spec.startswith("lerobot:"):
        _into_lerobot_runtime(policy_spec)
    token = os.environ.get(TOKEN_ENV) or ""
    generated = not token
    if generated and quiet and ready_file is None:
        raise EvalHarnessError(
            f"--quiet would hide the generated token, and no client could connect: set {TOKEN_ENV}"
        )
    if generated:
        token = secrets.token_urlsafe(32)
    try:
        wire.check_token(token)
    except ValueError as exc:
        raise EvalHarnessError(f"${TOKEN_ENV}: {exc}") from None
    host = host.strip()
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if listen_fd is not None:  # `run --policy-service`: the run bound it (no port race)
        sock = socket.socket(fileno=listen_fd)
    else:
        if port is None:
            raise EvalHarnessError("--port is required (0: any free port)")
        sock = _listen_socket(host, port, allow_remote)
    _more_descriptors()
    args = parse_policy_args(policy_args)
    built = [build_policy(policy_spec, checkpoint, args)]
    try:
        identity = policy_identity(policy_spec, checkpoint, args)  # after the import: its sources
        if instances > 1 and callable(getattr(built[0], "act_batch", None)):
            raise EvalHarnessError(
                f"--instances is for a policy without act_batch; {policy_spec} batches, and"
                " serves every worker from one instance"
            )
        built += [build_policy(policy_spec, checkpoint, args) for _ in range(instances - 1)]
        server = PolicyServer(
            built[0],
            identity,
            token,
            max_batch,
            max_wait_ms,
            int(max_message_mb * (1 << 20)),
            instances=built[1:],
            max_connections=max_connections,
            max_pending=max_pending,
            idle_timeout=idle_timeout,
        )

        def ready(bound: int) -> None:
            if not quiet:
                address = f"[{host}]" if ":" in host else host
                what = (
                    "batched"
                    if server.batched
                    else f"no act_batch: {instances} trial(s) at a time, one per instance"
                )
                click.echo(f"serving {policy_spec} on ws://{address}:{bound} (protocol 2, {what})")
                click.echo(f"token: {token}" if generated else "token: from $EVALHARNESS_TOKEN")
            if ready_file is not None:
                tmp = ready_file.with_suffix(".tmp")
                tmp.write_text(json.dumps({"port": bound, "pid": os.getpid()}))
                tmp.replace(ready_file)

        signalled: list[int] = []

        async def main() -> None:
            loop = asyncio.get_running_loop()
            stop = asyncio.Event()

            def on_signal(number: int) -> None:  # on the loop: no exception in a callback
                signalled.append(number)
                stop.set()

            for number in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(number, on_signal, number)
            if parent_pid is not None:
                watcher = asyncio.create_task(_watch_parent(parent_pid))
                watcher.add_done_callback(lambda _: stop.set())
            await server.serve_forever(None, 0, ready, sock=sock, stop=stop)

        try:
            asyncio.run(main())
        except OSError as exc:
            raise EvalHarnessError(
                f"cannot serve on {host}:{port}: {exc.strerror or exc}"
            ) from None
        finally:
            if stats_file is not None:
                stats_file.write_text(json.dumps(server.stats.to_json()))
    finally:
        for policy in built:
            close_quietly(policy)
    if signalled and not quiet:
        click.echo(f"stopped by {signal.Signals(signalled[0]).name}", err=True)
    return 130 if signalled else 0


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
