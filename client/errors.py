"""Exceptions of the client SDK, one per way a call can fail.

Every error the planner sends (``reply_err``) becomes a :class:`PlannerError` whose ``code`` is the
wire :class:`~magician.schemas.ErrorCode`; the common codes have their own subclass. The two failures
that produce no error body, "nobody answered" and "the answer did not come in time", are
:class:`PlannerUnavailable` and :class:`PlannerTimeout`.
"""

from __future__ import annotations

from typing import Any

from magician.schemas import ErrorBody, ErrorCode


class PlannerError(Exception):
    """A call failed. ``code`` is the planner's error code (``None`` when there was no reply body)."""

    def __init__(self, message: str, code: ErrorCode | None = None, details: dict[str, Any] | None = None):
        super().__init__(message)
        self.message = message
        self.code = code
        self.details = details or {}

    def __str__(self) -> str:
        return f"[{self.code.value}] {self.message}" if self.code else self.message


class PlannerUnavailable(PlannerError):
    """No reply at all: no planner of that name is reachable, or it died during the call."""


class PlannerTimeout(PlannerError, TimeoutError):
    """The planner did not answer within the call's timeout (it may still be working on it)."""


class InvalidArgument(PlannerError, ValueError):
    """The request was malformed or a value out of its domain (raised locally or by the planner)."""


class SessionNotFound(PlannerError):
    """The session does not exist on the planner (never created, or closed)."""


class FailedPrecondition(PlannerError):
    """The session is not in a state to answer (plan before any observe, protocol mismatch, id in use)."""


class ResourceExhausted(PlannerError):
    """A size limit was exceeded (image too large, too many sessions)."""


class PermissionDenied(PlannerError):
    """The call did not carry the session's token (the secret ``create_session`` returned)."""


class Cancelled(PlannerError):
    """A ``cancel`` call on the session dropped the request before it ran."""


class Unimplemented(PlannerError):
    """Unknown procedure or strategy."""


_BY_CODE: dict[ErrorCode, type[PlannerError]] = {
    ErrorCode.INVALID_ARGUMENT: InvalidArgument,
    ErrorCode.NOT_FOUND: SessionNotFound,
    ErrorCode.FAILED_PRECONDITION: FailedPrecondition,
    ErrorCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    ErrorCode.PERMISSION_DENIED: PermissionDenied,
    ErrorCode.UNIMPLEMENTED: Unimplemented,
    ErrorCode.UNAVAILABLE: PlannerUnavailable,
    ErrorCode.CANCELLED: Cancelled,
}


def error_from_body(body: ErrorBody) -> PlannerError:
    """The exception for an error body sent by the planner (``internal`` stays a plain PlannerError)."""
    return _BY_CODE.get(body.code, PlannerError)(body.message, code=body.code, details=body.details)
