"""`evalharness view FILE.mcap`: serve a run or replay file to Foxglove in a browser.

Foxglove's web app opens a file by URL (``?ds=remote-file&ds.url=...``) and reads it in pieces
with HTTP range requests, from another origin: the server must answer ``Range`` (206, with
``Accept-Ranges`` and ``Content-Range``) and CORS (including the preflight a public page needs
to reach a loopback address, ``Access-Control-Allow-Private-Network``). Python's own
``http.server`` does neither. This one serves the one file, read-only, on 127.0.0.1 by default,
under a path with a random token (only whoever has the printed URL can read it)."""

from __future__ import annotations

import os
import re
import secrets
import signal
import threading
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import click

from evalharness.cli import exit_codes

FOXGLOVE = "https://app.foxglove.dev/"
BLOCK = 1 << 16
_RANGE = re.compile(r"bytes=(\d*)-(\d*)$")


@click.command(
    epilog=exit_codes(2, 130, meaning={130: "stopped by Ctrl-C or SIGTERM (the way it stops)"})
)
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path), metavar="FILE.mcap")
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to serve on (loopback by default; another address exposes the file to"
    " whoever can reach it and learns the URL).",
)
@click.option(
    "--port",
    type=click.IntRange(0, 65535),
    default=0,
    show_default=True,
    help="Port to serve on (0: a free one, printed).",
)
def view(file: Path, host: str, port: int) -> None:
    """Serve FILE.mcap (a run or replay file) over HTTP with range requests and CORS, and print
    the Foxglove URL that opens it in a browser (the page reads it from this machine; nothing is
    uploaded). Import the layout `replay` wrote beside it (REPLAY.layout.json) from Foxglove's
    Layouts menu. Runs until Ctrl-C."""
    from evalharness.errors import EvalHarnessError

    if not file.is_file():
        raise EvalHarnessError(f"{file} is not a file")
    from evalharness.record.mcapio import MAGIC

    with open(file, "rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise EvalHarnessError(f"{file} is not an MCAP file")
    token = secrets.token_urlsafe(16)
    name = urllib.parse.quote(file.name)
    route = f"/{token}/{name}"
    try:
        server = ThreadingHTTPServer((host, port), _handler(file.resolve(), route))
    except OSError as exc:
        raise EvalHarnessError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    server.daemon_threads = True
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{server.server_address[1]}{route}"
    query = urllib.parse.urlencode({"ds": "remote-file", "ds.url": url})
    click.echo(f"serving {file} at {url}")
    click.echo(f"open in Foxglove: {FOXGLOVE}?{query}")
    from evalharness.foxglove_layout import layout_path

    layout = layout_path(file)
    if layout.exists():
        click.echo(f"layout: Layouts > Import from file > {layout}")
    click.echo("Ctrl-C stops", err=True)

    stopped: list[int] = []

    def stop(number: int, _frame: object) -> None:
        stopped.append(number)
        threading.Thread(target=server.shutdown, daemon=True).start()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        server.server_close()
    if stopped:
        click.echo(f"stopped by {signal.Signals(stopped[0]).name}", err=True)
        raise SystemExit(130)


def _handler(path: Path, route: str) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "evalharness-view"

        def log_message(self, format: str, *args: object) -> None:  # quiet: no access log
            pass

        def _cors(self) -> None:
            self.send_header("Access-Control-Allow-Origin", "*")
            self.send_header("Access-Control-Allow-Methods", "GET, HEAD, OPTIONS")
            self.send_header("Access-Control-Allow-Headers", "Range")
            self.send_header("Access-Control-Allow-Private-Network", "true")
            self.send_header(
                "Access-Control-Expose-Headers", "Accept-Ranges, Content-Length, Content-Range"
            )

        def do_OPTIONS(self) -> None:  # the CORS preflight
            self.send_response(204)
            self._cors()
            self.send_header("Content-Length", "0")
            self.end_headers()

        def do_HEAD(self) -> None:
            self._serve(body=False)

        def do_GET(self) -> None:
            self._serve(body=True)

        def _serve(self, body: bool) -> None:
            if urllib.parse.urlsplit(self.path).path != route:
                self.send_error(404)
                return
            size = os.path.getsize(path)
            start, end = 0, size - 1
            wanted = self.headers.get("Range")
            status = 200
            if wanted is not None:
                match = _RANGE.match(wanted.strip())
                if match is None or not any(match.groups()):
                    return self._unsatisfiable(size)
                first, last = match.groups()
                if first:
                    start = int(first)
                    end = min(int(last), size - 1) if last else size - 1
                else:  # the last N bytes
                    start = max(size - int(last), 0)
                if start > end or start >= size:
                    return self._unsatisfiable(size)
                status = 206
            self.send_response(status)
            self._cors()
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(end - start + 1))
            if status == 206:
                self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
            self.end_headers()
            if not body:
                return
            with open(path, "rb") as fh:
                fh.seek(start)
                left = end - start + 1
                while left > 0:
                    chunk = fh.read(min(BLOCK, left))
                    if not chunk:
                        break
                    try:
                        self.wfile.write(chunk)
                    except (BrokenPipeError, ConnectionResetError):
                        return  # the viewer cancelled the read
                    left -= len(chunk)

        def _unsatisfiable(self, size: int) -> None:
            self.send_response(416)
            self._cors()
            self.send_header("Content-Range", f"bytes */{size}")
            self.send_header("Content-Length", "0")
            self.end_headers()

    return Handler
