"""The Zenoh daemon: one queryable, one worker thread, one liveliness token. Protocol logic lives in
:mod:`magician.service.dispatch`; this module only adapts Zenoh queries to it."""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Optional

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from magician.schemas import DEFAULT_ENDPOINT, ENCODING, alive_key, queryable_key
from magician.schemas.keys import check_name

from .device import resolve_device
from .dispatch import Dispatcher
from .render import warm_up_renderer

log = logging.getLogger("magician.service")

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
    scouting or shared memory (SHM can silently drop queries, zenoh#2628)."""
    if config.zenoh_config:
        conf = zenoh.Config.from_file(config.zenoh_config)
    else:
        conf = zenoh.Config.from_json5(json.dumps({
            "mode": "peer",
            "listen": {"endpoints": [DEFAULT_ENDPOINT]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"shared_memory": {"enabled": False}},
        }))
    if config.listen:
        conf.insert_json5("listen/endpoints", json.dumps(config.listen))
    if config.connect:
        conf.insert_json5("connect/endpoints", json.dumps(config.connect))
    return conf


def run_server(
    config: ServiceConfig, ready: threading.Event | None = None, stop: threading.Event | None = None
) -> int:
    """Serve until ``stop`` is set; set ``ready`` once the liveliness token is declared. Returns 0."""
    stop = stop or threading.Event()
    dispatcher = Dispatcher(config.planner, resolve_device(config.device), config.max_sessions,
                            weights_dirs=config.occupancy_weights)
    # Before the queryable exists: the first plan must not pay for compiling the renderer (about 15 s
    # on a fresh install, longer than a client's default timeout; cached on disk afterwards).
    t0 = time.perf_counter()
    method = warm_up_renderer(dispatcher.device)
    log.info("renderer %r ready in %.1f s", method, time.perf_counter() - t0)
    conf = zenoh_config(config)
    with zenoh.open(conf) as session:
        queryable = session.declare_queryable(queryable_key(config.planner), zenoh.handlers.FifoChannel(64))
        worker = threading.Thread(target=_serve, args=(queryable, dispatcher), name="planner-worker", daemon=True)
        worker.start()
        token = session.liveliness().declare_token(alive_key(config.planner))  # after the queryable: alive == ready
        log.info("ready: planner %r on %s (device %s)", config.planner, conf.get_json("listen/endpoints"), dispatcher.device)
        if ready is not None:
            ready.set()
        while not stop.wait(0.2):
            pass
        log.info("shutting down")
        token.undeclare()
        queryable.undeclare()
    worker.join(timeout=5.0)  # the channel closed with the queryable; a plan in flight may still finish
    log.info("closed")
    return 0


def _serve(queryable: zenoh.Queryable, dispatcher: Dispatcher) -> None:
    """Worker loop: the only thread that touches the dispatcher (and so every session's state)."""
    for query in queryable:
        with query:  # finalise the query even on error, or the reply waits for the client's timeout
            try:
                ok, payload = dispatcher.handle(str(query.key_expr), query.payload.to_bytes() if query.payload else None)
                if ok:
                    query.reply(query.key_expr, payload, encoding=ENCODING)
                else:
                    query.reply_err(payload, encoding=ENCODING)
            except Exception:  # a failed reply (link gone, session closing) must not stop the worker
                log.exception("could not answer %s", query.key_expr)
