"""The planner daemon ``magician-bench`` talks to: one given by ``--connect``, or one it starts on a
free loopback port, restarts if it dies, and stops at the end."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Optional, Sequence

from ..daemon import loopback_endpoint, start_daemon, stop_daemon, wait_until_ready
from .config import BenchError


class PlannerConnection:
    """The daemon the runs talk to: ``connect`` (an endpoint someone else runs), or, without it, a
    ``magician-service`` child on a free loopback port, started on first use and restarted if it
    died during a run (that run is recorded as failed; the next one gets a fresh daemon)."""

    def __init__(self, connect: Optional[str], planner: Optional[str], device: str, log_dir: Path,
                 threads: Optional[int] = None, ready_timeout: float = 60.0, daemon_args: Sequence[str] = ()):
        self.connect, self.device, self.log_dir, self.ready_timeout = connect, device, log_dir, ready_timeout
        self.daemon_args = tuple(daemon_args)  # more magician-service flags for a daemon of ours
        self.threads = threads
        self.planner = planner or ("default" if connect else f"bench-{os.getpid()}")
        self.process: Optional[subprocess.Popen] = None
        self._client = None
        self.starts = 0
        self.health = None

    @property
    def owns_daemon(self) -> bool:
        return self.connect is None

    def client(self):
        """A ready client; starts (or restarts) our own daemon first when needed."""
        from magician.client import PlannerClient, PlannerUnavailable

        if self.owns_daemon and self.process is not None and self.process.poll() is not None:
            self._drop_client()  # the daemon died: its endpoint is gone
        if self._client is not None:
            return self._client
        endpoint, log = self.connect, None
        if self.owns_daemon:
            endpoint = loopback_endpoint()
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = self.log_dir / ("service.log" if self.starts == 0 else f"service.{self.starts}.log")
            env = None
            if self.threads is not None:
                # torch's intra-op threads meet at a barrier after every parallel region: on cores
                # shared with other work a descheduled thread stalls them all (plans 30x slower
                # measured on a busy 2-core machine with 2 threads against 1).
                env = {**os.environ, "OMP_NUM_THREADS": str(self.threads), "MKL_NUM_THREADS": str(self.threads)}
            self.process = start_daemon(endpoint, self.planner, self.device, log, env=env, extra_args=self.daemon_args)
            self.starts += 1
        # A daemon of ours that dies comes back empty (no --state-dir): retrying would only wait.
        client = PlannerClient(connect=endpoint, planner=self.planner, retry_s=0.0 if self.owns_daemon else 30.0)
        try:
            # in steps, so that a daemon of ours that exits at once is reported at once
            wait_until_ready(client, self.ready_timeout, self.process if self.owns_daemon else None)
            self.health = client.health(timeout=10.0)
        except PlannerUnavailable:
            client.close()
            if not self.owns_daemon:
                raise BenchError(f"no planner {self.planner!r} at {endpoint} within {self.ready_timeout:g} s: "
                                 f"is magician-service --planner {self.planner} running there?") from None
            died = self.process.poll() is not None
            code = stop_daemon(self.process)
            self.process = None
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-15:]) if log.exists() else ""
            what = f"exited with code {code}" if died else f"was not ready within {self.ready_timeout:g} s (stopped)"
            raise BenchError(f"no planner daemon: the magician-service that magician-bench started {what}; "
                             f"the end of its log {log}:\n{tail}") from None
        self._client = client
        return client

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def close(self) -> None:
        self._drop_client()
        if self.process is not None:
            stop_daemon(self.process)
            self.process = None

    def __enter__(self) -> "PlannerConnection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PoolConnection:
    """``--pool``: every planner alive at the ``--connect`` endpoints, through one
    :class:`~magician.client.PlannerPool`; each episode's session goes to the least-loaded planner."""

    owns_daemon = False
    threads = None

    def __init__(self, connect: list[str], planners: Optional[list[str]], ready_timeout: float = 60.0):
        self.connect, self.planners, self.ready_timeout = connect, planners, ready_timeout
        self._pool = None
        self.health = None

    def client(self):
        from magician.client import PlannerPool, PlannerUnavailable

        if self._pool is None:
            pool = PlannerPool(self.connect, planners=self.planners)
            try:
                alive = pool.wait_for(len(self.planners) if self.planners else 1, timeout=self.ready_timeout)
                self.health = pool.client(alive[0]).health(timeout=10.0)
            except PlannerUnavailable as exc:
                pool.close()
                raise BenchError(f"--pool: {exc}") from None
            self._pool = pool
        return self._pool

    def alive(self) -> list[str]:
        return self.client().alive()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> "PoolConnection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
