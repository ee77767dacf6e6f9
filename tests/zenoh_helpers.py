"""Helpers for tests with real Zenoh sessions on loopback: free ports, a daemon in its own
process, a client connected to it."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from contextlib import contextmanager

from cep_supervisor.service.client import SupervisorClient


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_command(*args) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cep_supervisor.cli",
        "serve",
        "--model",
        "hri_disassembly",
        *args,
    ]


@contextmanager
def daemon(*args, port=None, record=None, sid="test"):
    port = port or free_port()
    cmd = serve_command("--id", sid, "--log-level", "warning", *args)
    if not any(a in ("--connect", "--listen", "--zenoh-config") for a in args):
        cmd += ["--listen", f"tcp/127.0.0.1:{port}"]
    if record:
        cmd += ["--record", str(record)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def client(port) -> SupervisorClient:
    c = SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"])
    c.wait_for_supervisor(timeout=20)
    return c
