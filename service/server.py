"""The Zenoh daemon: one queryable, an intake thread, compute workers, one liveliness token.
Protocol logic lives in :mod:`magician.service.dispatch`; this module adapts Zenoh queries to it.

Threading model (docs/architecture.md):

* **intake** (one thread) takes every query off the queryable as it arrives. It refuses an
  oversized payload at once, runs the dispatcher's cheap checks (key, protocol, session, token) and
  answers the control procedures (``health``, ``metrics``, ``schema``, ``list_sessions``,
  ``cancel``) itself, so they never wait behind compute. Other requests go to the fair queue,
  bounded in requests and bytes (past a bound: ``resource_exhausted`` at once).
* **workers** (``--workers``, default 1) take requests from the queue, one session lane after the
  other (round robin), one request per session at a time, and reply.
* **shutdown** (SIGTERM/SIGINT): the liveliness token goes first, new requests get ``unavailable``,
  queued ones too, and a plan in flight is cancelled: it replies with its best trajectory so far
  before the process exits.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Optional

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from magician.schemas import DEFAULT_ENDPOINT, ENCODING, ErrorBody, ErrorCode, alive_key, pack, queryable_key
from magician.schemas.keys import check_name, owned_alive_key

from .budget import default_budget_bytes
from .device import resolve_device
from .dispatch import Admitted, Dispatcher
from .journal import JournalStore
from .render import warm_up_renderer
from .scheduler import FairQueue, Job, QueueFull

log = logging.getLogger("magician.service")

ZENOH_MESSAGE_SLACK = 4
"""Zenoh's own receive limit is this many times --max-request-bytes (at least 256 MiB): a bigger
message is dropped by the transport before it is assembled; up to it, the intake refuses it with
resource_exhausted, which a client can act on."""

INTAKE_CHANNEL = 16
"""Queries Zenoh may hold for the intake thread: small, so a flood pushes back on the links instead
of piling up payloads in memory (the intake drains it in microseconds per query)."""

class ServiceConfig(BaseModel):
    """Settings of one daemon; ``magician-service --help`` shows the same descriptions."""

    model_config = ConfigDict(extra="forbid")

    listen: Optional[list[str]] = Field(
        default=None,
        description=f"Zenoh endpoint to listen on (repeatable); default {DEFAULT_ENDPOINT}, "
        "or the --zenoh-config file's own when one is given",
    )
    connect: list[str] = Field(default_factory=list, description="Zenoh endpoint to connect to (repeatable)")
    planner: str = Field(default="default", description="planner name: the <planner> chunk of every key")
    device: str = Field(default="auto", description="torch device of the planner core")
    zenoh_config: Optional[str] = Field(
        default=None,
        description="Zenoh JSON5 config file that REPLACES the defaults (peer mode, loopback listen, "
        "no multicast, no shared memory), e.g. for TLS or access control; --listen/--connect still apply on top",
    )
    max_sessions: int = Field(default=64, ge=1, description="most sessions held at once")
    max_memory: Optional[int] = Field(
        default=None, gt=0,
        description="memory budget of the daemon, bytes (the CLI takes 512M, 3G, ...): a session whose estimated cost "
        "would not fit is refused with resource_exhausted; default: 75%% of the machine's RAM (or 90%% of a lower "
        "cgroup limit)",
    )
    max_request_bytes: int = Field(
        default=64 * 2**20, ge=2**20,
        description="largest request payload, bytes; a bigger one is refused with resource_exhausted as it arrives",
    )
    max_queued_requests: int = Field(default=256, ge=1, description="requests waiting for a worker, at most")
    max_queued_bytes: Optional[int] = Field(
        default=None, ge=2**20,
        description="payload bytes waiting for a worker, at most; default: a quarter of the memory budget, at most 1 GiB",
    )
    workers: int = Field(
        default=1, ge=1, le=64,
        description="compute threads; sessions are served round robin, one request per session at a time. More than "
        "one helps on a GPU or with many cores (the CPU renderer already uses every core)",
    )
    state_dir: Optional[str] = Field(
        default=None,
        description="folder of the crash-safe journal: every accepted change of a session is appended there before "
        "the reply, and a restarted planner restores its open sessions from it",
    )
    fsync: str = Field(default="always", pattern="^(always|interval|never)$",
                       description="when the journal reaches the disk: always (before each reply), interval (every "
                       "second at most), never (left to the OS)")
    occupancy_weights: list[str] = Field(
        default_factory=list,
        description="folder of extra learned-occupancy weights (*.pt, repeatable), searched before the shipped ones; "
        "sessions name them with planner.occupancy_weights",
    )
    log_level: str = Field(default="info", description="Python logging level (zenoh's own logs follow RUST_LOG)")

    @field_validator("planner")
    @classmethod
    def _key_chunk(cls, planner: str) -> str:
        return check_name(planner)


def zenoh_config(config: ServiceConfig) -> zenoh.Config:
    """The Zenoh config of the daemon: the user's file, or peer mode on loopback without multicast
    scouting or shared memory (SHM can silently drop queries, zenoh#2628); the receive limit
    follows --max-request-bytes unless the file sets it."""
    if config.zenoh_config:
        conf = zenoh.Config.from_file(config.zenoh_config)
    else:
        conf = zenoh.Config.from_json5(json.dumps({
            "mode": "peer",
            "listen": {"endpoints": [DEFAULT_ENDPOINT]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"shared_memory": {"enabled": False}},
        }))
        limit = max(ZENOH_MESSAGE_SLACK * config.max_request_bytes, 256 * 2**20)
        conf.insert_json5("transport/link/rx/max_message_size", str(limit))
    if config.listen:
        conf.insert_json5("listen/endpoints", json.dumps(config.listen))
    if config.connect:
        conf.insert_json5("connect/endpoints", json.dumps(config.connect))
    return conf


@dataclass
class _Pending:
    query: zenoh.Query
    admitted: Admitted


class Server:
    """The daemon's moving parts once Zenoh is open: the intake loop, the workers, shutdown."""

    def __init__(self, config: ServiceConfig, dispatcher: Dispatcher):
        self.config = config
        self.dispatcher = dispatcher
        budget = dispatcher.memory_budget
        max_bytes = config.max_queued_bytes or min(2**30, budget // 4)
        self.queue = FairQueue(config.max_queued_requests, max_bytes)
        self.stopping = threading.Event()
        dispatcher.load = self.queue.stats
        dispatcher.cancel_queued = self._cancel_queued

    # ------------------------------------------------------------------ intake

    def intake(self, queryable: zenoh.Queryable) -> None:
        for query in queryable:  # ends when the queryable is undeclared
            try:
                self._take(query)
            except Exception:  # a failed reply (link gone) must not stop the intake
                log.exception("could not take %s", query.key_expr)
                query.drop()

    def _take(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        size = len(query.payload) if query.payload is not None else 0
        if size > self.config.max_request_bytes:
            self._refuse(query, ErrorCode.RESOURCE_EXHAUSTED,
                         f"request payload of {size} bytes exceeds the limit of {self.config.max_request_bytes}",
                         {"size": size, "max_request_bytes": self.config.max_request_bytes})
            return
        if self.stopping.is_set():
            self._refuse(query, ErrorCode.UNAVAILABLE, "the planner is shutting down; retry on its successor")
            return
        admitted = self.dispatcher.admit(key, query.payload.to_bytes() if query.payload is not None else None)
        if not isinstance(admitted, Admitted):
            _reply(query, *admitted)
            return
        try:
            self.queue.put(Job(admitted.lane, size, _Pending(query, admitted), time.monotonic()))
        except QueueFull as exc:
            code = ErrorCode.UNAVAILABLE if self.stopping.is_set() else ErrorCode.RESOURCE_EXHAUSTED
            self._refuse(query, code, str(exc), exc.details)

    def _refuse(self, query: zenoh.Query, code: ErrorCode, message: str, details: dict | None = None) -> None:
        self.dispatcher.count_refusal(code)
        _reply(query, False, pack(ErrorBody(code=code, message=message, details=details or {})))

    def _cancel_queued(self, session_id: str) -> int:
        jobs = self.queue.drain(session_id)
        for job in jobs:
            _reply(job.item.query, False, pack(ErrorBody(
                code=ErrorCode.CANCELLED, message=f"cancelled before it ran (cancel on session {session_id!r})",
                details={"session_id": session_id})))
        return len(jobs)

    # ------------------------------------------------------------------ workers

    def work(self) -> None:
        while True:
            job = self.queue.get(timeout=0.5)
            if job is None:
                if self.stopping.is_set():
                    return
                continue
            pending: _Pending = job.item
            try:
                answer = self.dispatcher.execute(pending.admitted)
            finally:
                self.queue.done(job)  # before the reply: a client that has its answer sees the work done
            _reply(pending.query, *answer)

    # ------------------------------------------------------------------ shutdown

    def shut_down(self) -> None:
        """New and queued requests get ``unavailable``; the plans in flight are cancelled and reply."""
        self.stopping.set()
        self.queue.close()
        for job in self.queue.drain():
            _reply(job.item.query, False, pack(ErrorBody(
                code=ErrorCode.UNAVAILABLE, message="the planner is shutting down; retry on its successor")))
        for hosted in list(self.dispatcher.hosted.values()):
            if hosted.running is not None:
                hosted.running.cancel()


def _reply(query: zenoh.Query, ok: bool, payload: bytes) -> None:
    with query:  # finalise the query even on error, or the reply waits for the client's timeout
        try:
            if ok:
                query.reply(query.key_expr, payload, encoding=ENCODING)
            else:
                query.reply_err(payload, encoding=ENCODING)
        except Exception:  # the link is gone, the session closing: nothing to answer to
            log.warning("could not answer %s", query.key_expr, exc_info=True)


def run_server(
    config: ServiceConfig, ready: threading.Event | None = None, stop: threading.Event | None = None
) -> int:
    """Serve until ``stop`` is set; set ``ready`` once the liveliness token is declared. Returns 0."""
    stop = stop or threading.Event()
    journal = JournalStore(config.state_dir, fsync=config.fsync) if config.state_dir else None
    device = resolve_device(config.device)
    dispatcher = Dispatcher(config.planner, device, config.max_sessions, weights_dirs=config.occupancy_weights,
                            memory_budget=config.max_memory or default_budget_bytes(device), journal=journal,
                            workers=config.workers)
    restored = dispatcher.restore_sessions()
    if journal is not None:
        log.info("journal in %s (fsync %s): %d sessions restored", config.state_dir, config.fsync, restored)
    # Before the queryable exists: the first plan must not pay for compiling the renderer (about 15 s
    # on a fresh install, longer than a client's default timeout; cached on disk afterwards).
    t0 = time.perf_counter()
    method = warm_up_renderer(dispatcher.device)
    log.info("renderer %r ready in %.1f s", method, time.perf_counter() - t0)
    conf = zenoh_config(config)
    server = Server(config, dispatcher)
    with zenoh.open(conf) as session:
        dispatcher.zenoh_id = str(session.info.zid())
        queryable = session.declare_queryable(queryable_key(config.planner), zenoh.handlers.FifoChannel(INTAKE_CHANNEL))
        intake = threading.Thread(target=server.intake, args=(queryable,), name="planner-intake", daemon=True)
        workers = [threading.Thread(target=server.work, name=f"planner-worker-{i}", daemon=True)
                   for i in range(config.workers)]
        intake.start()
        for worker in workers:
            worker.start()
        token = session.liveliness().declare_token(alive_key(config.planner))  # after the queryable: alive == ready
        # and one that names this node: Zenoh does not say who declared a token, the SDK needs it to
        # take only this daemon's replies (client/trust.py)
        owned = session.liveliness().declare_token(owned_alive_key(config.planner, session.info.zid()))
        log.info("ready: planner %r on %s (device %s, boot %s, budget %.1f GiB, %d worker(s))", config.planner,
                 conf.get_json("listen/endpoints"), dispatcher.device, dispatcher.boot_id,
                 dispatcher.memory_budget / 2**30, config.workers)
        if ready is not None:
            ready.set()
        while not stop.wait(0.2):
            pass
        log.info("shutting down")
        token.undeclare()  # clients stop sending here first
        owned.undeclare()
        server.shut_down()
        for worker in workers:
            worker.join(timeout=5.0)  # a cancelled plan stops at its next depth and replies
        queryable.undeclare()
        intake.join(timeout=2.0)
    dispatcher.detach_journals()
    log.info("closed")
    return 0
