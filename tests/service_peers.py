"""Peers of the policy service for the tests: `evalharness serve` in a subprocess, a server on
a thread of this process, and raw websocket clients that speak the protocol frame by frame."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import threading

import msgpack

from evalharness.service import protocol as wire
from evalharness.service.client import Connection
from evalharness.service.server import PolicyServer

TOKEN = "test-token-0123456789"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Serve:
    """`evalharness serve` in a subprocess, on a free port."""

    def __init__(self, *args, token=TOKEN, port=None, env=None, preexec_fn=None):
        self.port = port or free_port()
        env = {**os.environ, **(env or {})}
        if token:
            env["EVALHARNESS_TOKEN"] = token
        if not token:
            env.pop("EVALHARNESS_TOKEN", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "evalharness", "serve", *args, "--port", str(self.port)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            preexec_fn=preexec_fn,
        )
        self.first_lines = [self.proc.stdout.readline(), self.proc.stdout.readline()]
        assert self.first_lines[0].startswith("serving "), self.proc.stderr.read()

    @property
    def spec(self):
        return f"remote:127.0.0.1:{self.port}"

    def kill(self):
        self.proc.kill()
        self.proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=20)


class InProcessServer:
    """A PolicyServer on a background thread's event loop (for frame-level tests)."""

    def __init__(self, policy, max_message=1 << 20, **options):
        self.lines = []
        options.setdefault("log", self.lines.append)
        self.server = PolicyServer(
            policy, {"spec": "test"}, TOKEN, max_message=max_message, **options
        )
        self.loop = asyncio.new_event_loop()
        ready = threading.Event()

        def run():
            asyncio.set_event_loop(self.loop)

            def bound(port):
                self.port = port
                ready.set()

            self.task = self.loop.create_task(self.server.serve_forever("127.0.0.1", 0, bound))
            try:
                self.loop.run_until_complete(self.task)
            except (asyncio.CancelledError, Exception):
                pass

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert ready.wait(10)

    def alive_and_answering(self):
        conn = Connection("127.0.0.1", self.port, TOKEN, retries=0)
        try:
            assert conn.welcome["protocol"] == wire.PROTOCOL_VERSION
            assert conn.request({"type": "validate", "adapter": "metaworld", "tasks": []}, "ok")
        finally:
            conn.close()
        return self.thread.is_alive()

    def stop(self):
        self.loop.call_soon_threadsafe(self.task.cancel)
        self.thread.join(10)


def raw(port, **options):
    """A websocket to the server, nothing sent yet (the server's challenge is waiting)."""
    from websockets.sync.client import connect

    options = {"max_size": None, "compression": None, "open_timeout": 5, **options}
    return connect(f"ws://127.0.0.1:{port}", **options).__enter__()


def hello_frame(ws, token=TOKEN):
    """Read the challenge and return the hello frame that answers it."""
    challenge = msgpack.unpackb(ws.recv(timeout=5))
    assert challenge["type"] == "challenge" and challenge["protocol"] == wire.PROTOCOL_VERSION
    return msgpack.packb(
        {"type": "hello", "protocol": 2, "proof": wire.proof(token.encode(), challenge["nonce"])}
    )


def authenticated(port, token=TOKEN, **options):
    """A raw websocket past the welcome."""
    ws = raw(port, **options)
    ws.send(hello_frame(ws, token))
    reply = msgpack.unpackb(ws.recv(timeout=5))
    assert reply["type"] == "welcome", reply
    return ws


class RawSocket:
    """A websocket client written by hand on a plain socket: it sends exactly the bytes it is
    told to (masked frames of any declared length, pings) and reads only when asked, so it can
    be the client that never reads."""

    def __init__(self, port, headers=""):
        import base64

        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\n{headers}\r\n".encode()
        )
        self.buffer = b""
        while b"\r\n\r\n" not in self.buffer:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("closed during the handshake")
            self.buffer += chunk
        head, _, self.buffer = self.buffer.partition(b"\r\n\r\n")
        self.status = int(head.split()[1])

    @staticmethod
    def header(length, opcode=0x2):
        """A masked client frame header declaring `length` payload bytes (mask key 0)."""
        if length < 126:
            size = bytes([0x80 | length])
        elif length < 1 << 16:
            size = bytes([0x80 | 126]) + length.to_bytes(2, "big")
        else:
            size = bytes([0x80 | 127]) + length.to_bytes(8, "big")
        return bytes([0x80 | opcode]) + size + b"\0\0\0\0"  # a zero mask leaves data as is

    def send(self, payload, opcode=0x2):
        self.sock.sendall(self.header(len(payload), opcode) + payload)

    def recv(self):
        """One unmasked server frame: (opcode, payload)."""

        def take(n):
            while len(self.buffer) < n:
                chunk = self.sock.recv(65536)
                if not chunk:
                    raise ConnectionError("closed")
                self.buffer += chunk
            out, self.buffer = self.buffer[:n], self.buffer[n:]
            return out

        first, second = take(2)
        length = second & 0x7F
        if length == 126:
            length = int.from_bytes(take(2), "big")
        elif length == 127:
            length = int.from_bytes(take(8), "big")
        return first & 0x0F, take(length)

    def authenticate(self, token=TOKEN):
        _, frame = self.recv()
        nonce = msgpack.unpackb(frame)["nonce"]
        proof = wire.proof(token.encode(), nonce)
        self.send(msgpack.packb({"type": "hello", "protocol": 2, "proof": proof}))
        _, frame = self.recv()
        assert msgpack.unpackb(frame)["type"] == "welcome"

    def close(self):
        self.sock.close()
