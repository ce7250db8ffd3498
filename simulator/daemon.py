"""A ``magician-service`` child process: a free loopback port, starting it, waiting until it is
ready, stopping it. Used by ``magician demo``, ``magician-bench`` and the test fixtures."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Optional, Sequence

STOP_TIMEOUT_S = 10.0
"""Seconds a daemon gets to exit after SIGTERM before it is killed."""


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint() -> str:
    """A Zenoh endpoint on a free loopback port."""
    return f"tcp/127.0.0.1:{free_loopback_port()}"


def start_daemon(
    endpoint: str,
    planner: str,
    device: str,
    log_path: Path,
    env: Optional[dict] = None,
    stderr_path: Optional[Path] = None,
    extra_args: Sequence[str] = (),
) -> subprocess.Popen:
    """``magician-service`` listening on ``endpoint`` as a child process.

    Its stdout and stderr go to ``log_path``, or its stderr to ``stderr_path`` when given;
    ``env`` replaces the inherited environment (e.g. to pin the daemon's torch threads);
    ``extra_args`` are more ``magician-service`` flags.
    """
    cmd = [sys.executable, "-m", "magician.service", "--listen", endpoint, "--planner", planner, "--device", device,
           *extra_args]
    # The child keeps its own copies of the descriptors.
    with open(log_path, "wb") as out, (open(stderr_path, "wb") if stderr_path is not None else nullcontext()) as err:
        return subprocess.Popen(cmd, stdout=out, stderr=err if err is not None else subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env)


def wait_until_ready(client, timeout: float, process: Optional[subprocess.Popen] = None) -> None:
    """Wait until ``client`` (a :class:`~magician.client.PlannerClient`) sees its planner's
    liveliness token, in steps of a second so that a ``process`` of ours that exits is reported at
    once. Raises :class:`~magician.client.PlannerUnavailable` after ``timeout`` seconds or then."""
    from magician.client import PlannerUnavailable

    deadline = time.monotonic() + timeout
    while True:
        try:
            client.wait_until_ready(timeout=1.0)
            return
        except PlannerUnavailable:
            if time.monotonic() > deadline or (process is not None and process.poll() is not None):
                raise


def stop_daemon(process: subprocess.Popen, timeout: float = STOP_TIMEOUT_S, killed_code: Optional[int] = None) -> int:
    """SIGTERM, up to ``timeout`` seconds to exit, then SIGKILL. Returns the exit code, or
    ``killed_code`` when given and the daemon had to be killed."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            if killed_code is not None:
                return killed_code
    return process.returncode
