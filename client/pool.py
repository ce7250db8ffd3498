"""Several planner daemons behind one object, without a broker: :class:`PlannerPool` finds the alive
planners through their liveliness tokens, places each new session on the least-loaded one (from
its ``metrics``) and keeps the session with that planner for its whole life.

>>> with PlannerPool(["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]) as pool:
...     pool.wait_for(2)
...     session = pool.create_session(spec)      # on whichever planner is least loaded
...     session.observe(depth, pose)

A planner that dies takes its sessions with it unless it runs with ``--state-dir`` and is restarted
(under the same ``--planner`` name, on a shared state dir): the sessions' calls then resume through
the SDK's retries; otherwise they fail with :class:`PlannerUnavailable` once ``retry_s`` is spent.
"""

from __future__ import annotations

import os
import threading
from typing import Any, Sequence

import zenoh

from magician.schemas import DEFAULT_ENDPOINT, MetricsReply, SessionSpec
from magician.schemas.keys import ROOT, VERSION_CHUNK

from .client import PlannerClient, Session, _endpoints, default_zenoh_config
from .errors import PlannerError, PlannerUnavailable

ALIVE_ANY = f"{ROOT}/*/{VERSION_CHUNK}/alive"
"""Every planner's liveliness token."""


def planner_of(alive_key: str) -> str:
    """The planner name in ``magician/<planner>/@v1/alive``."""
    return alive_key.split("/")[1]


def load_of(metrics: MetricsReply) -> tuple[float, ...]:
    """Sort key of a planner's load, lightest first: the work waiting or running, then the share of
    its memory budget and of its session slots already taken."""
    return (
        metrics.running + metrics.queued_requests,
        metrics.memory_reserved_bytes / max(1, metrics.memory_budget_bytes),
        metrics.n_sessions / max(1, metrics.max_sessions),
    )


class PlannerPool:
    """Clients of every alive planner reachable through ``connect``.

    Args:
        connect: endpoint(s) of the planners (or of a Zenoh router in front of them).
        planners: names to use; default every planner that announces itself.
        timeout, retry_s, mode, zenoh_config: as for :class:`PlannerClient` (each planner gets one).
    """

    def __init__(
        self,
        connect: str | Sequence[str] = DEFAULT_ENDPOINT,
        planners: Sequence[str] | None = None,
        timeout: float = 10.0,
        retry_s: float = 30.0,
        mode: str = "peer",
        zenoh_config: str | os.PathLike | zenoh.Config | None = None,
    ):
        self.connect = connect
        self._wanted = None if planners is None else set(planners)
        self._client_args: dict[str, Any] = dict(connect=connect, timeout=timeout, retry_s=retry_s, mode=mode,
                                                 zenoh_config=zenoh_config)
        self._clients: dict[str, PlannerClient] = {}
        self._clients_lock = threading.Lock()  # sessions are opened from several threads (magician-bench --pool)
        self._placing = threading.Lock()  # one placement at a time: each sees the sessions placed before it
        self._alive: set[str] = set()
        self._changed = threading.Condition()
        config = zenoh_config if isinstance(zenoh_config, zenoh.Config) else (
            zenoh.Config.from_file(os.fspath(zenoh_config)) if zenoh_config is not None else default_zenoh_config(connect, mode))
        try:
            self._zenoh = zenoh.open(config)
        except zenoh.ZError as exc:
            raise PlannerUnavailable(f"cannot reach a Zenoh peer at {_endpoints(config)}: {exc}") from exc
        self._closed = False
        self._liveliness = self._zenoh.liveliness().declare_subscriber(ALIVE_ANY, history=True)
        self._watcher = threading.Thread(target=self._watch, name="magician-pool-liveliness", daemon=True)
        self._watcher.start()

    def _watch(self) -> None:
        for sample in self._liveliness:
            name = planner_of(str(sample.key_expr))
            if self._wanted is not None and name not in self._wanted:
                continue
            with self._changed:
                (self._alive.add if sample.kind == zenoh.SampleKind.PUT else self._alive.discard)(name)
                self._changed.notify_all()

    # ------------------------------------------------------------------ planners

    def alive(self) -> list[str]:
        """Names of the planners whose liveliness token is seen now, sorted."""
        with self._changed:
            return sorted(self._alive)

    def wait_for(self, n: int = 1, timeout: float = 30.0) -> list[str]:
        """Block until ``n`` planners are alive; raise :class:`PlannerUnavailable` after ``timeout``."""
        with self._changed:
            if not self._changed.wait_for(lambda: len(self._alive) >= n, timeout):
                raise PlannerUnavailable(
                    f"{len(self._alive)} planner(s) alive at {self.connect} after {timeout:g} s, {n} wanted "
                    f"({', '.join(sorted(self._alive)) or 'none'})"
                )
            return sorted(self._alive)

    def client(self, planner: str) -> PlannerClient:
        """The client of one planner (made on first use and kept)."""
        with self._clients_lock:
            if planner not in self._clients:
                self._clients[planner] = PlannerClient(planner=planner, **self._client_args)
            return self._clients[planner]

    def loads(self) -> dict[str, MetricsReply]:
        """``metrics`` of every alive planner that answers (one that does not is left out)."""
        out = {}
        for name in self.alive():
            client = self.client(name)
            try:
                client.wait_until_ready(timeout=5.0)
                out[name] = client.metrics(timeout=5.0)
            except PlannerError:
                continue
        return out

    def least_loaded(self) -> str:
        loads = self.loads()
        if not loads:
            raise PlannerUnavailable(f"no planner alive and answering at {self.connect}")
        return min(loads, key=lambda name: (load_of(loads[name]), name))

    # ------------------------------------------------------------------ sessions

    def create_session(self, spec: SessionSpec, session_id: str | None = None, timeout: float | None = None) -> Session:
        """Open a session on the least-loaded planner; it stays there (``session.client.planner``)."""
        with self._placing:
            return self.client(self.least_loaded()).create_session(spec, session_id=session_id, timeout=timeout)

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._clients_lock:
            clients = list(self._clients.values())
        for client in clients:
            client.close()
        try:
            self._liveliness.undeclare()
        finally:
            self._zenoh.close()
            self._watcher.join(timeout=2.0)  # see PlannerClient.close

    def __enter__(self) -> "PlannerPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
