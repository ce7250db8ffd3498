"""Request handling without Zenoh: key + msgpack payload in, ``(ok, msgpack reply or error)`` out.

The order of checks is part of the protocol: key (``invalid_argument`` / ``unimplemented``), payload
decoding (``invalid_argument``), ``protocol_version`` before anything else in the body
(``failed_precondition``), the session named in the key (``not_found``), validation of the body
against the procedure's request model (``invalid_argument``, or ``resource_exhausted`` for an
oversized image), then the procedure itself. An unexpected exception is ``internal`` and leaves the
session as it was: every procedure computes first and commits last.

Creating a session with a ``session_id`` that is already in use is ``failed_precondition`` (the
request is well formed; the planner's state is what conflicts with it).
"""

from __future__ import annotations

import logging
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from pydantic import BaseModel, ValidationError

from magician.schemas import (
    PROCEDURES,
    PROTOCOL_VERSION,
    CloseReply,
    CreateSessionReply,
    CreateSessionRequest,
    ErrorBody,
    ErrorCode,
    HealthReply,
    ListSessionsReply,
    ObserveRequest,
    PlanRequest,
    Reply,
    ResetReply,
    SessionInfo,
    StateReply,
    StateRequest,
    validation_error_body,
    pack,
    parse_key,
    unpack,
)
from magician.schemas.codec import CodecError
from magician.schemas.keys import PLANNER_PROCEDURES, SESSION_PROCEDURES, check_name

from . import __version__
from .errors import ServiceError
from .occupancy import WeightsError, create_occupancy
from .session_state import SessionState
from .session_view import Strategy
from .strategies import STRATEGIES

log = logging.getLogger("magician.service")

class Dispatcher:
    """All sessions of one planner and the procedures that act on them. Not thread-safe: one
    worker thread owns it."""

    def __init__(self, planner_name: str, device: torch.device | str, max_sessions: int = 64,
                 strategies: Mapping[str, Strategy] = STRATEGIES, weights_dirs: Sequence[str | Path] = ()):
        self.planner = check_name(planner_name)
        self.strategies = dict(strategies)
        self.weights_dirs = [Path(d) for d in weights_dirs]  # searched before the shipped occupancy weights
        self.device = torch.device(device)
        self.max_sessions = max_sessions
        self.sessions: dict[str, SessionState] = {}
        self._started = time.monotonic()
        self._planner_procedures: dict[str, Callable[[Any], Reply]] = {
            "health": self.health,
            "create_session": self.create_session,
            "list_sessions": self.list_sessions,
        }
        self._session_procedures: dict[str, Callable[[SessionState, Any], Reply]] = {
            "observe": self.observe,
            "plan": self.plan,
            "state": self.state,
            "reset": self.reset,
            "close": self.close,
        }

    # ------------------------------------------------------------------ entry point

    def handle(self, key: str, payload: bytes | None) -> tuple[bool, bytes]:
        """Serve one request. ``(True, packed reply model)`` or ``(False, packed ErrorBody)``; never raises."""
        try:
            return True, pack(self._serve(str(key), payload))
        except ServiceError as exc:
            log.debug("%s -> %s: %s", key, exc.code.value, exc.message)
            return False, pack(exc.body())
        except Exception as exc:  # a bug: report it, keep serving
            log.exception("internal error while serving %s", key)
            body = ErrorBody(
                code=ErrorCode.INTERNAL,
                message=f"internal error: {type(exc).__name__}: {exc}; the session was left as it was",
                details={"exception": type(exc).__name__},
            )
            return False, pack(body)

    def _serve(self, key: str, payload: bytes | None) -> Reply:
        procedure, session_id = self._route(key)
        body = _decode(payload)
        _check_protocol_version(body)
        request_model = PROCEDURES[procedure][0]
        if session_id is None:
            return self._planner_procedures[procedure](_validate(request_model, body, procedure))
        session = self.sessions.get(session_id)
        if session is None:
            raise ServiceError(
                ErrorCode.NOT_FOUND,
                f"no session {session_id!r} on planner {self.planner!r} (never created, or closed); "
                "list_sessions shows the open ones",
                {"session_id": session_id},
            )
        return self._session_procedures[procedure](session, _validate(request_model, body, procedure))

    def _route(self, key: str) -> tuple[str, str | None]:
        try:
            parsed = parse_key(key)
        except ValueError as exc:
            raise ServiceError(ErrorCode.INVALID_ARGUMENT, str(exc)) from None
        if parsed.planner != self.planner:
            raise ServiceError(
                ErrorCode.INVALID_ARGUMENT, f"key {key!r} addresses planner {parsed.planner!r}; this is {self.planner!r}"
            )
        procedure, scope = parsed.procedure, ("session" if parsed.session_id is not None else "planner")
        known = PLANNER_PROCEDURES if scope == "planner" else SESSION_PROCEDURES
        if procedure not in known:
            if procedure in PLANNER_PROCEDURES + SESSION_PROCEDURES:
                where = ".../@v1/<procedure>" if procedure in PLANNER_PROCEDURES else ".../@v1/sessions/<id>/<procedure>"
                message = f"{procedure!r} is not a {scope} procedure; send it to {where}"
            else:
                message = f"unknown {scope} procedure {procedure!r}; expected one of {', '.join(known)}"
            raise ServiceError(ErrorCode.UNIMPLEMENTED, message, {"procedure": procedure, "expected": list(known)})
        return procedure, parsed.session_id

    # ------------------------------------------------------------------ planner procedures

    def health(self, request: Any) -> HealthReply:
        return HealthReply(
            planner=self.planner,
            version=__version__,
            device=str(self.device),
            n_sessions=len(self.sessions),
            uptime_s=time.monotonic() - self._started,
            strategies=sorted(self.strategies),
        )

    def create_session(self, request: CreateSessionRequest) -> CreateSessionReply:
        spec = request.spec
        if spec.strategy not in self.strategies:
            raise ServiceError(
                ErrorCode.UNIMPLEMENTED,
                f"unknown strategy {spec.strategy!r}; this planner offers: {', '.join(sorted(self.strategies))}",
                {"strategy": spec.strategy, "known": sorted(self.strategies)},
            )
        if len(self.sessions) >= self.max_sessions:
            raise ServiceError(
                ErrorCode.RESOURCE_EXHAUSTED,
                f"planner {self.planner!r} already holds {len(self.sessions)} sessions (the maximum); close one first",
                {"max_sessions": self.max_sessions},
            )
        session_id = request.session_id
        if session_id is None:
            session_id = uuid.uuid4().hex[:16]
        else:
            try:
                check_name(session_id, "session id")
            except ValueError as exc:
                raise ServiceError(ErrorCode.INVALID_ARGUMENT, str(exc), {"session_id": session_id}) from None
            if session_id in self.sessions:
                raise ServiceError(
                    ErrorCode.FAILED_PRECONDITION,
                    f"session id {session_id!r} is already in use; choose another id or attach to the session",
                    {"session_id": session_id},
                )
        try:
            occupancy = create_occupancy(spec.planner, self.weights_dirs)
        except WeightsError as exc:
            raise ServiceError(ErrorCode.INVALID_ARGUMENT, f"planner.occupancy_weights: {exc}",
                               {"occupancy": spec.planner.occupancy, "weights": spec.planner.occupancy_weights}) from None
        self.sessions[session_id] = SessionState(session_id, spec, self.device, self.strategies[spec.strategy], occupancy)
        log.info("session %s created (strategy %s, %s)", session_id, spec.strategy, spec.action_space.kind)
        return CreateSessionReply(session_id=session_id, spec=spec)

    def list_sessions(self, request: Any) -> ListSessionsReply:
        return ListSessionsReply(sessions=[_info(s) for s in self.sessions.values()])

    # ------------------------------------------------------------------ session procedures

    def observe(self, session: SessionState, request: ObserveRequest):
        return session.integrate(request)

    def plan(self, session: SessionState, request: PlanRequest):
        try:
            params = session.spec.params.merged(**request.overrides())
        except ValidationError as exc:
            raise _invalid(exc, "plan") from None
        return session.plan(params, request.return_beams)

    def state(self, session: SessionState, request: StateRequest) -> StateReply:
        return StateReply(
            session_id=session.session_id,
            spec=session.spec,
            n_frames=session.n_frames,
            n_plans=session.n_plans,
            last_seq=session.last_seq,
            n_map_points=len(session.map),
            current_pose=session.current_pose,
            map_points=session.map_points(request.max_points) if request.include_points else None,
        )

    def reset(self, session: SessionState, request: Any) -> ResetReply:
        session.reset()
        return ResetReply(session_id=session.session_id)

    def close(self, session: SessionState, request: Any) -> CloseReply:
        del self.sessions[session.session_id]
        log.info("session %s closed after %d frames", session.session_id, session.n_frames)
        return CloseReply(session_id=session.session_id, n_frames=session.n_frames)


def _info(session: SessionState) -> SessionInfo:
    return SessionInfo(
        session_id=session.session_id,
        strategy=session.spec.strategy,
        label=session.spec.label,
        n_frames=session.n_frames,
        n_plans=session.n_plans,
        created_at=session.created_at,
    )


def _decode(payload: bytes | None) -> dict[str, Any]:
    """The request body as a map; an absent or empty payload is an empty map (all defaults)."""
    if not payload:
        return {}
    try:
        body = unpack(payload)
    except CodecError as exc:
        raise ServiceError(ErrorCode.INVALID_ARGUMENT, f"{str(exc).rstrip(': ')}; expected a msgpack map of request fields") from None
    if not isinstance(body, dict):
        raise ServiceError(
            ErrorCode.INVALID_ARGUMENT, f"payload must be a msgpack map of request fields, got a {type(body).__name__}"
        )
    return body


def _check_protocol_version(body: dict[str, Any]) -> None:
    got = body.get("protocol_version", PROTOCOL_VERSION)
    if got != PROTOCOL_VERSION:
        raise ServiceError(
            ErrorCode.FAILED_PRECONDITION,
            f"request speaks protocol_version {got!r}; this planner speaks {PROTOCOL_VERSION}: "
            "use a client of the same protocol version",
            {"expected": PROTOCOL_VERSION, "got": got},
        )


def _validate(model: type[BaseModel], body: dict[str, Any], procedure: str) -> Any:
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        raise _invalid(exc, procedure) from None


def _invalid(exc: ValidationError, procedure: str) -> ServiceError:
    error = validation_error_body(exc, f"{procedure} request")
    return ServiceError(error.code, error.message, error.details)