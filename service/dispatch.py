"""Request handling without Zenoh: key + msgpack payload in, ``(ok, msgpack reply or error)`` out.

Handling has two halves, so that the server can answer cheap requests at once and queue the rest:
:meth:`Dispatcher.admit` runs on the intake thread and does only cheap checks, answering the control
procedures (``health``, ``metrics``, ``schema``, ``list_sessions``, ``cancel``) itself;
:meth:`Dispatcher.execute` runs an admitted compute request on a worker. :meth:`Dispatcher.handle`
does both, for in-process use.

The order of checks is part of the protocol: key (``invalid_argument`` / ``unimplemented``), payload
decoding (``invalid_argument``), ``protocol_version`` before anything else in the body
(``failed_precondition``), the session named in the key (``not_found``), the session's token
(``permission_denied``), validation of the body against the procedure's request model
(``invalid_argument``, or ``resource_exhausted`` for an oversized image), budgets
(``resource_exhausted``), then the procedure itself. An unexpected exception is ``internal`` and
leaves the session as it was: every procedure computes first and commits last.

Creating a session with a ``session_id`` that is already in use is ``failed_precondition`` (the
request is well formed; the planner's state is what conflicts with it).

With a journal (``--state-dir``) every accepted change of a session is appended before the reply,
so a restarted planner restores its sessions exactly (:mod:`magician.service.journal`).
"""

from __future__ import annotations

import hmac
import logging
import secrets
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from pydantic import BaseModel, ValidationError

from magician.schemas import (
    PROCEDURES,
    PROTOCOL_VERSION,
    CancelReply,
    CloseReply,
    CreateSessionReply,
    CreateSessionRequest,
    ErrorBody,
    ErrorCode,
    HealthReply,
    ListSessionsReply,
    MetricsReply,
    ObserveRequest,
    PlanRequest,
    Reply,
    ResetReply,
    SchemaReply,
    SessionInfo,
    SessionSpec,
    StateReply,
    StateRequest,
    validation_error_body,
    pack,
    parse_key,
    unpack,
)
from magician.schemas.codec import CodecError
from magician.schemas.json_schema import procedure_schemas
from magician.schemas.keys import PLANNER_PROCEDURES, SESSION_PROCEDURES, check_name

from . import __version__
from .budget import (
    SessionCost,
    check_limits,
    default_budget_bytes,
    estimate_frame,
    estimate_plan,
    estimate_session,
    plan_breakdown,
    process_rss_bytes,
)
from .errors import ServiceError
from .journal import JournalStore, SessionJournal, restore
from .occupancy import WeightsError, create_occupancy
from .scheduler import PLANNER_LANE
from .session_state import SessionState
from .session_view import StopSignal, Strategy
from .strategies import STRATEGIES

log = logging.getLogger("magician.service")

@dataclass
class Hosted:
    """A session with what the planner keeps beside it."""

    state: SessionState
    token: str
    cost: SessionCost
    """estimated memory (:func:`magician.service.budget.estimate_session`), reserved while it is open"""
    journal: SessionJournal | None = None
    last_plan: tuple[str, bytes] | None = None
    """(request id, packed reply) of the last plan that had an id: a retry with it gets the same reply"""
    running: StopSignal | None = None
    """the stop signal of the plan computing now, for ``cancel``"""


@dataclass(frozen=True)
class Admitted:
    """A compute request that passed the cheap checks, waiting for a worker."""

    procedure: str
    session_id: str | None
    body: dict[str, Any]
    payload: bytes | None

    @property
    def lane(self) -> str:
        return self.session_id if self.session_id is not None else PLANNER_LANE


Answer = tuple[bool, bytes]
"""``(True, packed reply)`` or ``(False, packed ErrorBody)``."""


@dataclass
class _Counters:
    served: dict[str, int] = field(default_factory=dict)
    refused: dict[str, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def count(self, procedure: str, ok: bool, code: str = "") -> None:
        with self.lock:
            table, key = (self.served, procedure) if ok else (self.refused, code)
            table[key] = table.get(key, 0) + 1


class Dispatcher:
    """All sessions of one planner and the procedures that act on them.

    Thread model: :meth:`admit` on the server's intake thread; :meth:`execute` on workers, one
    request per session at a time (the server's :class:`~magician.service.scheduler.FairQueue`
    guarantees it). The session table is guarded by a lock; a session's state is touched only by
    the worker running its request.
    """

    def __init__(self, planner_name: str, device: torch.device | str, max_sessions: int = 64,
                 strategies: Mapping[str, Strategy] = STRATEGIES, weights_dirs: Sequence[str | Path] = (),
                 memory_budget: int | None = None, journal: JournalStore | None = None, workers: int = 1):
        self.planner = check_name(planner_name)
        self.strategies = dict(strategies)
        self.weights_dirs = [Path(d) for d in weights_dirs]  # searched before the shipped occupancy weights
        self.device = torch.device(device)
        self.max_sessions = max_sessions
        self.memory_budget = memory_budget or default_budget_bytes(self.device)
        self.workers = workers  # calls that run at once: the working sets the budget must hold together
        self.journal = journal
        self.boot_id = secrets.token_hex(8)
        self.zenoh_id = ""  # set by the server once its Zenoh session is open
        self.hosted: dict[str, Hosted] = {}
        self._lock = threading.Lock()
        self._baseline_rss = process_rss_bytes()  # torch, the renderer: what no session accounts for
        self._started = time.monotonic()
        self._counters = _Counters()
        self._schema: bytes | None = None
        self.load: Callable[[], dict[str, int]] = lambda: {"queued_requests": 0, "queued_bytes": 0, "running": 0}
        """queue figures for ``metrics``; the server replaces it"""
        self.cancel_queued: Callable[[str], int] = lambda session_id: 0
        """drops a session's queued requests (the server replies to them); returns how many"""
        # Answered on the intake thread (with cancel), never queued behind compute: no session state.
        self._control: dict[str, Callable[[Any], Reply | bytes]] = {
            "health": self.health,
            "metrics": self.metrics,
            "schema": self.schema,
            "list_sessions": self.list_sessions,
        }
        self._planner_procedures: dict[str, Callable[[Any, Admitted], Reply | bytes]] = {
            "create_session": self.create_session,
        }
        self._session_procedures: dict[str, Callable[[Hosted, Any, Admitted], Reply | bytes]] = {
            "observe": self.observe,
            "plan": self.plan,
            "state": self.state,
            "reset": self.reset,
            "close": self.close,
        }

    @property
    def sessions(self) -> dict[str, SessionState]:
        """Open sessions by id (a snapshot of the table)."""
        with self._lock:
            return {sid: h.state for sid, h in self.hosted.items()}

    # ------------------------------------------------------------------ entry points

    def handle(self, key: str, payload: bytes | None) -> Answer:
        """Serve one request in the calling thread: :meth:`admit`, then :meth:`execute`."""
        admitted = self.admit(key, payload)
        return self.execute(admitted) if isinstance(admitted, Admitted) else admitted

    def admit(self, key: str, payload: bytes | None) -> Admitted | Answer:
        """The cheap checks (key, decoding, protocol version, session, token); control procedures
        are answered here. Never raises."""
        procedure = "?"
        try:
            procedure, session_id = self._route(str(key))
            body = _decode(payload)
            _check_protocol_version(body)
            if session_id is not None:
                hosted = self._authorised(session_id, body)
                if procedure == "cancel":
                    return self._answer(procedure, self._cancel(hosted))
            elif procedure in self._control:
                request = _validate(PROCEDURES[procedure][0], body, procedure)
                return self._answer(procedure, self._control[procedure](request))
            return Admitted(procedure, session_id, body, payload)
        except Exception as exc:
            return self._failure(procedure, str(key), exc)

    def execute(self, admitted: Admitted) -> Answer:
        """Run an admitted compute request. Never raises."""
        try:
            request = _validate(PROCEDURES[admitted.procedure][0], admitted.body, admitted.procedure)
            if admitted.session_id is None:
                return self._answer(admitted.procedure, self._planner_procedures[admitted.procedure](request, admitted))
            with self._lock:
                hosted = self.hosted.get(admitted.session_id)
            if hosted is None:  # closed while this request waited
                raise self._not_found(admitted.session_id)
            return self._answer(admitted.procedure, self._session_procedures[admitted.procedure](hosted, request, admitted))
        except Exception as exc:
            return self._failure(admitted.procedure, admitted.procedure, exc)

    def count_refusal(self, code: ErrorCode) -> None:
        """Count a request the server refused before the dispatcher saw it (for ``metrics``)."""
        self._counters.count("", False, code.value)

    def _answer(self, procedure: str, reply: Reply | bytes) -> Answer:
        self._counters.count(procedure, True)
        return True, reply if isinstance(reply, bytes) else pack(reply)

    def _failure(self, procedure: str, what: str, exc: Exception) -> Answer:
        if isinstance(exc, ServiceError):
            log.debug("%s -> %s: %s", what, exc.code.value, exc.message)
            body = exc.body()
        else:  # a bug: report it, keep serving
            log.error("internal error while serving %s", what, exc_info=exc)
            body = ErrorBody(
                code=ErrorCode.INTERNAL,
                message=f"internal error: {type(exc).__name__}: {exc}; the session was left as it was",
                details={"exception": type(exc).__name__},
            )
        self._counters.count(procedure, False, body.code.value)
        return False, pack(body)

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

    def _authorised(self, session_id: str, body: dict[str, Any]) -> Hosted:
        with self._lock:
            hosted = self.hosted.get(session_id)
        if hosted is None:
            raise self._not_found(session_id)
        token = body.get("token", "")
        if not isinstance(token, str) or not hmac.compare_digest(token.encode(), hosted.token.encode()):
            raise ServiceError(
                ErrorCode.PERMISSION_DENIED,
                f"session {session_id!r} needs its token: the 'token' field must be the secret create_session "
                f"returned ({'none was given' if not token else 'the one given is not it'})",
                {"session_id": session_id},
            )
        return hosted

    def _not_found(self, session_id: str) -> ServiceError:
        uptime = time.monotonic() - self._started
        kept = "" if self.journal is not None else (
            "; sessions do not survive a restart unless the planner runs with --state-dir")
        return ServiceError(
            ErrorCode.NOT_FOUND,
            f"no session {session_id!r} on planner {self.planner!r}: never created, closed, or lost when the planner "
            f"restarted (this run: boot_id {self.boot_id}, up {uptime:.0f} s){kept}",
            {"session_id": session_id, "boot_id": self.boot_id, "uptime_s": uptime},
        )

    # ------------------------------------------------------------------ control procedures (intake thread)

    def health(self, request: Any) -> HealthReply:
        return HealthReply(
            planner=self.planner,
            version=__version__,
            device=str(self.device),
            n_sessions=len(self.hosted),
            uptime_s=time.monotonic() - self._started,
            strategies=sorted(self.strategies),
            boot_id=self.boot_id,
            zenoh_id=self.zenoh_id,
        )

    def metrics(self, request: Any) -> MetricsReply:
        load = self.load()
        with self._counters.lock:
            served, refused = dict(self._counters.served), dict(self._counters.refused)
        return MetricsReply(
            planner=self.planner,
            boot_id=self.boot_id,
            uptime_s=time.monotonic() - self._started,
            n_sessions=len(self.hosted),
            max_sessions=self.max_sessions,
            queued_requests=load["queued_requests"],
            queued_bytes=load["queued_bytes"],
            running=load["running"],
            memory_budget_bytes=self.memory_budget,
            memory_reserved_bytes=self._reserved(),
            rss_bytes=process_rss_bytes(),
            served=served,
            refused=refused,
            state_dir=None if self.journal is None else str(self.journal.state_dir),
        )

    def schema(self, request: Any) -> bytes:
        if self._schema is None:  # built once, on first demand: ~20 ms and 48 kB, rarely asked
            self._schema = pack(SchemaReply(schemas=procedure_schemas()))
        return self._schema

    def list_sessions(self, request: Any) -> ListSessionsReply:
        held = set(request.tokens)
        with self._lock:
            visible = [h for h in self.hosted.values() if h.token in held]
            n_hidden = len(self.hosted) - len(visible)
        return ListSessionsReply(sessions=[_info(h.state) for h in visible], n_hidden=n_hidden)

    def _cancel(self, hosted: Hosted) -> CancelReply:
        n = self.cancel_queued(hosted.state.session_id)
        running = hosted.running
        if running is not None and not running.cancelled:
            running.cancel()
            n += 1
        return CancelReply(session_id=hosted.state.session_id, cancelled=n)

    # ------------------------------------------------------------------ compute procedures (workers)

    def create_session(self, request: CreateSessionRequest, admitted: Admitted) -> CreateSessionReply:
        spec = request.spec
        if spec.strategy not in self.strategies:
            raise ServiceError(
                ErrorCode.UNIMPLEMENTED,
                f"unknown strategy {spec.strategy!r}; this planner offers: {', '.join(sorted(self.strategies))}",
                {"strategy": spec.strategy, "known": sorted(self.strategies)},
            )
        if len(self.hosted) >= self.max_sessions:
            raise ServiceError(
                ErrorCode.RESOURCE_EXHAUSTED,
                f"planner {self.planner!r} already holds {len(self.hosted)} sessions (the maximum); close one first",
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
            if session_id in self.hosted or session_id == PLANNER_LANE:
                raise ServiceError(
                    ErrorCode.FAILED_PRECONDITION,
                    f"session id {session_id!r} is already in use; choose another id or attach to the session",
                    {"session_id": session_id},
                )
        cost = self._check_fits(spec)
        token = secrets.token_hex(24)  # 192 bits; hex, as "--token -x..." (base64, 1 in 64) reads as two options
        state = self._build(session_id, spec)
        journal = None
        if self.journal is not None:
            header = {"session_id": session_id, "token": token, "spec": spec.model_dump(mode="json"),
                      "created_at": state.created_at}
            try:
                journal = self.journal.create(session_id, header)
            except (OSError, ValueError) as exc:
                raise ServiceError(ErrorCode.UNAVAILABLE, f"cannot journal the session in {self.journal.state_dir}: {exc}") from None
        with self._lock:
            self.hosted[session_id] = Hosted(state, token, cost, journal)
        log.info("session %s created (strategy %s, %s, %s)", session_id, spec.strategy, spec.action_space.kind,
                 cost.describe())
        return CreateSessionReply(session_id=session_id, spec=spec, token=token)

    def _build(self, session_id: str, spec: SessionSpec) -> SessionState:
        try:
            occupancy = create_occupancy(spec.planner, self.weights_dirs)
        except WeightsError as exc:
            raise ServiceError(ErrorCode.INVALID_ARGUMENT, f"planner.occupancy_weights: {exc}",
                               {"occupancy": spec.planner.occupancy, "weights": spec.planner.occupancy_weights}) from None
        return SessionState(session_id, spec, self.device, self.strategies[spec.strategy], occupancy)

    def _reserved(self, extra: SessionCost | None = None) -> int:
        """What the open sessions (and ``extra``) reserve: every one's resident memory, and the
        working sets of as many calls as can run at once (the largest ones)."""
        with self._lock:
            costs = [h.cost for h in self.hosted.values()] + ([extra] if extra is not None else [])
        working = sorted((c.working for c in costs), reverse=True)[: self.workers]
        return sum(c.resident for c in costs) + sum(working)

    def _in_use(self, extra: SessionCost | None = None) -> int:
        """Bytes the budget counts as taken: the sessions' reservations over what the process held
        before any, or the resident size if that is more (queued payloads, fragmentation)."""
        return max(self._baseline_rss + self._reserved(extra), process_rss_bytes())

    def _check_fits(self, spec: SessionSpec):
        check_limits(spec)
        cost = estimate_session(spec, self.device)
        used, with_it = self._in_use(), self._in_use(cost)
        if with_it > self.memory_budget:
            raise ServiceError(
                ErrorCode.RESOURCE_EXHAUSTED,
                f"the session would need about {_mb(cost.total)} ({cost.describe()}) but only "
                f"{_mb(max(0, self.memory_budget - used))} of the planner's {_mb(self.memory_budget)} memory budget "
                "is free; close a session, lower proxy_density or planning resolution, or raise --max-memory",
                {"estimate_bytes": cost.total, "used_bytes": used, "budget_bytes": self.memory_budget,
                 "estimate": cost.as_dict()},
            )
        return cost

    def observe(self, hosted: Hosted, request: ObserveRequest, admitted: Admitted):
        # A frame may bring its own intrinsics (up to 8.4 MP) or be a cloud: more than the session reserved.
        self._check_call(hosted, estimate_frame(hosted.state.spec, request), "this frame",
                         "send smaller frames")
        reply = hosted.state.integrate(request)
        if reply.integrated:
            self._journal(hosted, lambda j: j.observe(admitted.payload or b""))
        return reply

    def plan(self, hosted: Hosted, request: PlanRequest, admitted: Admitted) -> bytes:
        if request.request_id is not None and hosted.last_plan is not None and hosted.last_plan[0] == request.request_id:
            return hosted.last_plan[1]  # a retry of the last plan: its reply again, not a new plan
        try:
            params = hosted.state.spec.params.merged(**request.overrides())
        except ValidationError as exc:
            raise _invalid(exc, "plan") from None
        self._check_call(hosted, estimate_plan(hosted.state.spec, params, self.device), "this plan",
                         "lower beam_width or horizon")
        stop = StopSignal(params.deadline_s).start()
        hosted.running = stop
        try:
            outcome = hosted.state.plan_outcome(params, request.return_beams, stop)
        finally:
            hosted.running = None
        packed = pack(outcome.result)
        hosted.last_plan = (request.request_id, packed) if request.request_id is not None else None
        self._journal(hosted, lambda j: j.plan(outcome.update, request.request_id, packed))
        return packed

    def _check_call(self, hosted: Hosted, need: int, what: str, advice: str) -> None:
        """Refuse a call whose working memory exceeds what the session reserved by more than the
        budget has free."""
        beyond = need - hosted.cost.working
        free = self.memory_budget - self._in_use()
        if beyond > free:
            raise ServiceError(
                ErrorCode.RESOURCE_EXHAUSTED,
                f"{what} would need about {_mb(need)} of working memory, {_mb(beyond)} more than the session "
                f"reserved, but {_mb(max(0, free))} of the budget is free; {advice}",
                {"estimate_bytes": need, "reserved_bytes": hosted.cost.working, "free_bytes": free},
            )

    def state(self, hosted: Hosted, request: StateRequest, admitted: Admitted) -> StateReply:
        session = hosted.state
        if request.include_gaussians:  # what a plan's first stages need: the occupancy prediction, the masks
            parts = plan_breakdown(session.spec, session.spec.params, self.device)
            self._check_call(hosted, max(parts["predict"], parts["gaussians"]), "the Imagined Gaussians", "ask without them")
        return StateReply(
            session_id=session.session_id, spec=session.spec, n_frames=session.n_frames, n_plans=session.n_plans,
            last_seq=session.last_seq, n_map_points=len(session.map), current_pose=session.current_pose,
            map_points=session.map_points(request.max_points) if request.include_points else None,
            **(session.imagined_gaussians(request.max_gaussians) if request.include_gaussians else {}),
        )

    def reset(self, hosted: Hosted, request: Any, admitted: Admitted) -> ResetReply:
        hosted.state.reset()
        hosted.last_plan = None
        self._journal(hosted, lambda j: j.reset(), snapshot=False)
        return ResetReply(session_id=hosted.state.session_id)

    def close(self, hosted: Hosted, request: Any, admitted: Admitted) -> CloseReply:
        session = hosted.state
        with self._lock:
            del self.hosted[session.session_id]
        self._journal(hosted, lambda j: j.close(), snapshot=False)
        log.info("session %s closed after %d frames", session.session_id, session.n_frames)
        return CloseReply(session_id=session.session_id, n_frames=session.n_frames)

    # ------------------------------------------------------------------ journal

    def _journal(self, hosted: Hosted, write: Callable[[SessionJournal], None], snapshot: bool = True) -> None:
        """Append to the session's journal before the reply. A write that fails (disk full) stops
        journaling that session, loudly: its state in memory is right, but no longer crash-safe."""
        if hosted.journal is None:
            return
        try:
            write(hosted.journal)
            if snapshot:
                hosted.journal.maybe_snapshot(hosted.state)
        except OSError:
            log.exception("journal of session %s failed; it is no longer crash-safe", hosted.state.session_id)
            hosted.journal.detach()
            hosted.journal = None

    def restore_sessions(self) -> int:
        """Rebuild every session the journal holds (at startup, before serving); returns how many."""
        if self.journal is None:
            return 0
        n = 0
        for recovered in self.journal.recover():
            try:
                spec = SessionSpec.model_validate(recovered.header["spec"])
                state, last_plan = restore(recovered, lambda header: self._build(recovered.session_id, spec))
                journal = self.journal.reopen(recovered, state)
            except Exception as exc:  # kept for a person to look at; the id is free again
                where = self.journal.set_aside(recovered.session_id, f"restore failed: {exc}")
                log.exception("could not restore session %s; its journal was moved to %s", recovered.session_id, where)
                continue
            with self._lock:
                self.hosted[recovered.session_id] = Hosted(state, recovered.header["token"],
                                                           estimate_session(spec, self.device), journal, last_plan)
            n += 1
            log.info("session %s restored: %d frames, %d plans", recovered.session_id, state.n_frames, state.n_plans)
        return n

    def detach_journals(self) -> None:
        """Close the journals' files without deleting anything (shutdown)."""
        with self._lock:
            for hosted in self.hosted.values():
                if hosted.journal is not None:
                    hosted.journal.detach()


def _mb(n: int) -> str:
    return f"{n / 2**20:.0f} MiB"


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