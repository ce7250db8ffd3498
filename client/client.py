"""Python SDK of the MAGICIAN planner service: connect, open sessions, send frames, ask for plans.

Needs only numpy, pydantic, msgpack and eclipse-zenoh (no torch). Requests are validated locally with
the same models the planner uses, so a malformed request raises :class:`InvalidArgument` before it is
sent; replies are validated into the reply models.

>>> with PlannerClient("tcp/127.0.0.1:7447") as client:
...     client.wait_until_ready()
...     with client.create_session(spec) as session:
...         session.observe(depth, pose)
...         plan = session.plan(timeout=60.0)

A session is a capability: ``create_session`` returns its secret token (``session.token``), which
every call to it carries; keep it to attach again later (``client.session(id, token)``).

Calls that are safe to repeat are retried while the planner is unavailable (restarting, or its
link lost), for up to ``retry_s`` seconds with backoff: ``observe`` by its ``(session, seq)``, ``plan``
by a request id the SDK generates, the read-only calls, ``reset`` and ``close``. A planner
restarted on the same ``--state-dir`` has the session back, so an episode goes on as if nothing had
happened.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import uuid
from typing import Any, Sequence, TypeVar

import numpy as np
import zenoh
from pydantic import BaseModel, ValidationError

from magician.schemas import (
    DEFAULT_ENDPOINT,
    ENCODING,
    CancelReply,
    CancelRequest,
    CloseReply,
    CloseRequest,
    CreateSessionReply,
    CreateSessionRequest,
    ErrorBody,
    ErrorCode,
    HealthReply,
    HealthRequest,
    Intrinsics,
    ListSessionsReply,
    ListSessionsRequest,
    MetricsReply,
    MetricsRequest,
    MoveReport,
    ObserveReply,
    ObserveRequest,
    PlanRequest,
    PlanResult,
    ResetReply,
    ResetRequest,
    SchemaReply,
    SchemaRequest,
    SessionInfo,
    SessionSpec,
    StateReply,
    StateRequest,
    alive_key,
    check_depth_shape,
    validation_error_body,
    pack,
    procedure_key,
    session_key,
    unpack,
)
from magician.schemas.codec import CodecError
from magician.schemas.keys import check_name

from .trust import PlannerOwners, alive_selector
from .errors import InvalidArgument, PlannerError, PlannerTimeout, PlannerUnavailable, SessionNotFound, error_from_body

R = TypeVar("R", bound=BaseModel)

log = logging.getLogger("magician.client")

RETRY_BACKOFF_S = (0.25, 0.5, 1.0, 2.0)
"""Pauses between retries of a call while the planner is unavailable; the last one repeats."""


def default_zenoh_config(connect: str | Sequence[str], mode: str = "peer") -> zenoh.Config:
    """Client-side Zenoh config: explicit endpoints, no multicast scouting, no shared memory (it can
    silently drop queries, zenoh#2628); in peer mode listen on loopback only, not on every NIC.
    Reconnection is retried every 0.25-1 s (Zenoh's default backs off to 4 s) so that a restarted
    planner is found again quickly."""
    endpoints = [connect] if isinstance(connect, str) else list(connect)
    config: dict[str, Any] = {
        "mode": mode,
        "connect": {"endpoints": endpoints, "retry": {"period_init_ms": 250, "period_max_ms": 1000}},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
    }
    if mode == "peer":
        config["listen"] = {"endpoints": ["tcp/127.0.0.1:0"]}
    return zenoh.Config.from_json5(json.dumps(config))


def _endpoints(config: zenoh.Config) -> str:
    """The connect endpoints a config names (a user's file may name others than ``connect``)."""
    try:
        return ", ".join(json.loads(config.get_json("connect/endpoints"))) or "no endpoint"
    except (zenoh.ZError, ValueError, TypeError):
        return "the config's endpoints"


class PlannerClient:
    """Connection to one planner daemon (by name) over Zenoh.

    Args:
        connect: endpoint(s) of the daemon, e.g. ``tcp/10.0.0.5:7447``.
        planner: the daemon's ``--planner`` name.
        timeout: default timeout of every call, seconds (plans on a CPU can need more: pass ``timeout=``).
        mode: Zenoh mode, ``peer`` (listens on loopback only) or ``client`` (does not listen).
        zenoh_config: a Zenoh JSON5 config file (or a ``zenoh.Config``) that replaces the defaults
            entirely; ``connect`` and ``mode`` are then ignored.
        retry_s: how long a call that is safe to repeat keeps retrying while the planner is
            unavailable (no reply, or ``unavailable``), seconds; 0 turns retries off.
    """

    def __init__(
        self,
        connect: str | Sequence[str] = DEFAULT_ENDPOINT,
        planner: str = "default",
        timeout: float = 10.0,
        mode: str = "peer",
        zenoh_config: str | os.PathLike | zenoh.Config | None = None,
        retry_s: float = 30.0,
    ):
        self.planner = check_name(planner)
        self.timeout = float(timeout)
        self.retry_s = float(retry_s)
        self._tokens: dict[str, str] = {}  # session id -> token, of the sessions this client opened or attached
        self.connect = connect
        if isinstance(zenoh_config, zenoh.Config):
            config = zenoh_config
        elif zenoh_config is not None:
            config = zenoh.Config.from_file(os.fspath(zenoh_config))
        else:
            config = default_zenoh_config(connect, mode)
        try:
            self._zenoh = zenoh.open(config)
        except zenoh.ZError as exc:  # client mode with nobody listening
            raise PlannerUnavailable(f"cannot reach a Zenoh peer at {_endpoints(config)}: {exc}") from exc
        self._closed = False
        self._owners = PlannerOwners(self.planner)  # who may answer: the owners of the planner's tokens
        self._ready = threading.Event()
        try:
            self._liveliness = self._zenoh.liveliness().declare_subscriber(alive_selector(self.planner), history=True)
        except BaseException:
            self._zenoh.close()
            raise
        self._watcher = threading.Thread(target=self._watch_liveliness, name="magician-liveliness", daemon=True)
        self._watcher.start()

    # ------------------------------------------------------------------ connection

    @property
    def zenoh_session(self) -> zenoh.Session:
        """The underlying Zenoh session (e.g. to watch the planner's liveliness token yourself)."""
        return self._zenoh

    @property
    def is_ready(self) -> bool:
        """Whether the planner's liveliness token is currently seen (it is declared once it serves)."""
        return self._ready.is_set()

    def _watch_liveliness(self) -> None:
        for sample in self._liveliness:  # ends when the subscriber or the session goes
            self._owners.update(sample)  # warns when two nodes claim the planner name
            (self._ready.set if self._owners.ready else self._ready.clear)()

    def wait_until_ready(self, timeout: float = 30.0) -> None:
        """Block until the planner announces itself; raise :class:`PlannerUnavailable` after ``timeout`` s."""
        if not self._ready.wait(timeout):
            raise PlannerUnavailable(
                f"planner {self.planner!r} did not announce itself ({alive_key(self.planner)}) within {timeout} s; "
                f"is magician-service --planner {self.planner} running and reachable at {self.connect}?"
            )

    def close(self) -> None:
        """Close the Zenoh session (mandatory: use the client as a context manager). Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._liveliness.undeclare()
        finally:
            self._zenoh.close()
            # A daemon thread still inside Zenoh when the interpreter exits aborts the process
            # ("FATAL: exception not rethrown"): let it leave first.
            self._watcher.join(timeout=2.0)

    def __enter__(self) -> "PlannerClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ planner procedures

    def health(self, timeout: float | None = None) -> HealthReply:
        return self._call("health", HealthRequest(), HealthReply, timeout=timeout)

    def metrics(self, timeout: float | None = None) -> MetricsReply:
        """Load and budgets of the planner (queued requests and bytes, sessions, memory)."""
        return self._call("metrics", MetricsRequest(), MetricsReply, timeout=timeout)

    def schema(self, timeout: float | None = None) -> dict[str, Any]:
        """JSON Schema of every procedure's request and reply, as the planner serves them."""
        return self._call("schema", SchemaRequest(), SchemaReply, timeout=timeout).schemas

    def create_session(self, spec: SessionSpec, session_id: str | None = None, timeout: float | None = None) -> "Session":
        """Open a session; ``session_id`` is generated by the planner unless given. Not retried
        (a lost reply would leave a session nobody holds the token of)."""
        request = _request(CreateSessionRequest, "create_session", spec=spec, session_id=session_id)
        reply = self._call("create_session", request, CreateSessionReply, timeout=timeout)
        self._tokens[reply.session_id] = reply.token
        return Session(self, reply.session_id, reply.spec, reply.token)

    def list_sessions(self, timeout: float | None = None) -> list[SessionInfo]:
        """The open sessions this client holds the token of (the planner shows no others)."""
        request = _request(ListSessionsRequest, "list_sessions", tokens=list(self._tokens.values()))
        return self._call("list_sessions", request, ListSessionsReply, timeout=timeout).sessions

    def session(self, session_id: str, token: str, timeout: float | None = None) -> "Session":
        """Attach to an existing session (e.g. after a client restart) with its token; raises
        :class:`SessionNotFound` or :class:`PermissionDenied`."""
        request = _request(StateRequest, "state", token=token)
        state = self._call("state", request, StateReply, session_id=session_id, timeout=timeout, retry=True)
        self._tokens[session_id] = token
        next_seq = 0 if state.last_seq is None else state.last_seq + 1
        return Session(self, session_id, state.spec, token, next_seq=next_seq)

    # ------------------------------------------------------------------ transport

    def _call(
        self,
        procedure: str,
        request: BaseModel,
        reply_model: type[R],
        session_id: str | None = None,
        timeout: float | None = None,
        retry: bool = False,
    ) -> R:
        """One call; with ``retry`` it is repeated while the planner is unavailable, for up to
        ``retry_s`` seconds (waiting for its liveliness token between tries), then the last
        :class:`PlannerUnavailable` is raised."""
        if not retry or self.retry_s <= 0:
            return self._query(procedure, request, reply_model, session_id, timeout)
        give_up = time.monotonic() + self.retry_s
        for attempt in range(1_000_000):
            try:
                return self._query(procedure, request, reply_model, session_id, timeout)
            except PlannerUnavailable as exc:
                left = give_up - time.monotonic()
                if left <= 0:
                    raise PlannerUnavailable(
                        f"{exc.message} (gave up after {attempt + 1} tries over {self.retry_s:g} s)",
                        code=exc.code, details=exc.details,
                    ) from None
                log.info("%s: planner unavailable (%s); retrying", procedure, exc.message)
                time.sleep(min(RETRY_BACKOFF_S[min(attempt, len(RETRY_BACKOFF_S) - 1)], left))
                self._ready.wait(max(0.0, give_up - time.monotonic()))
        raise AssertionError("unreachable")

    def _query(
        self,
        procedure: str,
        request: BaseModel,
        reply_model: type[R],
        session_id: str | None,
        timeout: float | None,
    ) -> R:
        """One query, with the three failure shapes of Zenoh mapped to exceptions: no reply at all
        (:class:`PlannerUnavailable`), ``b"Timeout"`` (:class:`PlannerTimeout`), an error body."""
        if session_id is None:
            key = procedure_key(self.planner, procedure)
        else:
            key = session_key(self.planner, session_id, procedure)
        timeout = self.timeout if timeout is None else float(timeout)
        # Every queryable is asked and every reply kept (the default consolidation keeps one per key,
        # often a stranger's); then only the planner's are taken.
        for reply in self._zenoh.get(key, payload=pack(request), encoding=ENCODING, timeout=timeout,
                                     target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE):
            if not self._owners.accepts(reply):  # a stranger's reply; logged once per replier id
                continue
            if reply.ok is not None:
                return _reply(reply_model, reply.ok.payload.to_bytes(), procedure)
            raw = reply.err.payload.to_bytes()
            if raw == b"Timeout":
                raise PlannerTimeout(f"{procedure}: planner {self.planner!r} did not answer within {timeout} s")
            raise _error(raw, procedure)
        raise PlannerUnavailable(
            f"{procedure}: no reply on {key}: planner {self.planner!r} is not reachable at {self.connect} "
            "(not started, not connected yet, or it died during the call)"
        )


class Session:
    """One exploration session on the planner. Use it as a context manager to close it on exit."""

    def __init__(self, client: PlannerClient, session_id: str, spec: SessionSpec, token: str, next_seq: int = 0):
        self.client = client
        self.id = session_id
        self.spec = spec
        self.token = token
        """the session's secret; every call carries it, and ``client.session(id, token)`` attaches with it"""
        self.next_seq = next_seq
        """seq given to the next frame sent without one. Every call consumes one, so a frame that
        timed out is never confused with the next; to retry a frame, pass its seq explicitly."""

    def __repr__(self) -> str:
        return f"Session({self.id!r}, strategy={self.spec.strategy!r})"

    def _call(self, procedure: str, request: BaseModel, reply_model: type[R], timeout: float | None, retry: bool = True) -> R:
        return self.client._call(procedure, request, reply_model, session_id=self.id, timeout=timeout, retry=retry)

    def observe(
        self,
        depth: np.ndarray,
        pose: np.ndarray,
        intrinsics: Intrinsics | None = None,
        seq: int | None = None,
        depth_scale: float | None = None,
        timeout: float | None = None,
        timestamp: float | None = None,
        last_move: MoveReport | dict[str, Any] | None = None,
    ) -> ObserveReply:
        """Send one posed depth frame.

        ``depth``: [H, W] z-depth, float metres (other float dtypes are converted to float32) or
        uint16 with ``depth_scale`` metres per unit. ``pose``: [4, 4] camera-to-world (OpenCV axes).
        ``intrinsics``: default the session's ``sensor_intrinsics``. ``last_move``: whether the move
        tried since the previous frame was made or refused (a :class:`MoveReport` or its fields);
        a robot that knows should say so, the planner otherwise guesses from the poses.
        """
        depth = np.asarray(depth)
        if np.issubdtype(depth.dtype, np.floating) and depth.dtype != np.float32:
            depth = depth.astype(np.float32)
        if seq is None:
            seq = self.next_seq
        self.next_seq = max(self.next_seq, seq + 1)
        request = _request(
            ObserveRequest, "observe",
            token=self.token, seq=seq, depth=depth, pose=np.asarray(pose, dtype=np.float64),
            depth_scale=depth_scale, intrinsics=intrinsics, timestamp=timestamp, last_move=last_move,
        )
        try:
            check_depth_shape(request.depth, intrinsics or self.spec.sensor_intrinsics)
        except ValueError as exc:
            raise InvalidArgument(f"invalid observe request (not sent): {exc}", code=ErrorCode.INVALID_ARGUMENT) from None
        return self._call("observe", request, ObserveReply, timeout)

    def observe_points(
        self,
        points: np.ndarray,
        pose: np.ndarray,
        frame: str = "world",
        seq: int | None = None,
        timeout: float | None = None,
        timestamp: float | None = None,
        last_move: MoveReport | dict[str, Any] | None = None,
    ) -> ObserveReply:
        """Send one posed point cloud (a lidar scan, a pre-fused cloud) instead of a depth frame.

        ``points``: [N, 3] metres (other float dtypes are converted to float32), finite (drop NaN
        rows first), in the world frame or, with ``frame="sensor"``, in the pose's OpenCV camera
        frame. ``pose``: [4, 4] camera-to-world of the sensor; its translation is where every ray
        starts. The planner maps the points within the session's sensor range and carves the space
        along each ray up to its point. ``seq``, ``last_move``: as for :meth:`observe`.
        """
        points = np.asarray(points)
        if np.issubdtype(points.dtype, np.floating) and points.dtype != np.float32:
            points = points.astype(np.float32)
        if seq is None:
            seq = self.next_seq
        self.next_seq = max(self.next_seq, seq + 1)
        request = _request(
            ObserveRequest, "observe",
            token=self.token, seq=seq, points=points, points_frame=frame, pose=np.asarray(pose, dtype=np.float64),
            timestamp=timestamp, last_move=last_move,
        )
        return self._call("observe", request, ObserveReply, timeout)

    def plan(self, timeout: float | None = None, **overrides: Any) -> PlanResult:
        """Ask for a trajectory from the current pose; ``overrides``: any :class:`PlanParams` field
        (beam_width, horizon, execute_steps, discount, explored_fraction, deadline_s, trap_steps,
        stall_steps) for
        this call, and return_beams. A ``request_id`` is generated unless given: a retry of this call
        (after a lost reply or a planner restart) gets the same plan, not a second one."""
        overrides.setdefault("request_id", uuid.uuid4().hex)
        request = _request(PlanRequest, "plan", token=self.token, **overrides)
        try:
            self.spec.params.merged(**request.overrides())  # as the planner will
        except ValidationError as exc:
            raise _not_sent(exc, "plan") from None
        return self._call("plan", request, PlanResult, timeout)

    def state(self, include_points: bool = False, timeout: float | None = None, max_points: int | None = None,
              include_gaussians: bool = False, max_gaussians: int | None = None) -> StateReply:
        """The session's counters and current pose; with ``include_points`` (a subsample of) its
        surface map, with ``include_gaussians`` (a subsample of) its Imagined Gaussians."""
        fields: dict[str, Any] = {"include_points": include_points, "token": self.token}
        if max_points is not None:
            fields["max_points"] = max_points
        if include_gaussians:  # sent only when asked for: a planner older than the field still answers the rest
            fields["include_gaussians"] = True
        if max_gaussians is not None:
            fields["max_gaussians"] = max_gaussians
        return self._call("state", _request(StateRequest, "state", **fields), StateReply, timeout)

    def reset(self, timeout: float | None = None) -> ResetReply:
        """Forget every frame and plan of the session (the spec stays)."""
        return self._call("reset", ResetRequest(token=self.token), ResetReply, timeout)

    def close(self, timeout: float | None = None) -> CloseReply:
        reply = self._call("close", CloseRequest(token=self.token), CloseReply, timeout)
        self.client._tokens.pop(self.id, None)
        return reply

    def cancel(self, timeout: float | None = None) -> int:
        """Stop the session's plan in flight (it replies with status ``cancelled`` and its best
        trajectory so far) and drop its queued requests (they raise :class:`Cancelled`); returns
        how many were stopped. Safe from another thread while ``plan`` waits."""
        return self._call("cancel", CancelRequest(token=self.token), CancelReply, timeout, retry=False).cancelled

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self.close()
        except SessionNotFound:
            pass


def _request(model: type[R], procedure: str, **fields: Any) -> R:
    """Build a request, raising the planner's error for it locally if it is invalid."""
    try:
        return model(**fields)
    except ValidationError as exc:
        raise _not_sent(exc, procedure) from None


def _not_sent(exc: ValidationError, procedure: str) -> PlannerError:
    return error_from_body(validation_error_body(exc, f"{procedure} request (not sent)"))


def _reply(model: type[R], raw: bytes, procedure: str) -> R:
    try:
        return model.model_validate(unpack(raw))
    except (CodecError, ValidationError) as exc:
        raise PlannerError(
            f"{procedure}: the planner's reply is not a valid {model.__name__}: {exc}", code=ErrorCode.INTERNAL
        ) from None


def _error(raw: bytes, procedure: str) -> PlannerError:
    try:
        body = ErrorBody.model_validate(unpack(raw))
    except (CodecError, ValidationError):
        return PlannerError(f"{procedure}: the planner replied with an unreadable error: {raw[:200]!r}")
    return error_from_body(body)
