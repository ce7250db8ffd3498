"""The closed set of error codes carried by ``reply_err`` and the error body itself."""

from __future__ import annotations

from enum import Enum
from typing import Any

from pydantic import BaseModel, Field


class ErrorCode(str, Enum):
    """Why a request failed. Closed on purpose: clients branch on these values."""

    INVALID_ARGUMENT = "invalid_argument"
    """The request is malformed or a value is out of its domain (shape, dtype, NaN, non-rigid pose)."""
    NOT_FOUND = "not_found"
    """The session named in the key does not exist (never created, or closed)."""
    FAILED_PRECONDITION = "failed_precondition"
    """The request is well formed but the session is not in a state to answer it (plan before any
    observe, protocol version mismatch)."""
    RESOURCE_EXHAUSTED = "resource_exhausted"
    """A limit was exceeded: an image or a payload too large, too many sessions, the memory budget,
    too many requests or bytes queued. Retrying later may succeed for the queue bounds."""
    PERMISSION_DENIED = "permission_denied"
    """The session exists but the request did not carry its token (the secret ``create_session``
    returned), or carried another."""
    UNIMPLEMENTED = "unimplemented"
    """Unknown procedure or unknown strategy."""
    UNAVAILABLE = "unavailable"
    """The planner cannot serve now (shutting down); retrying later may succeed."""
    CANCELLED = "cancelled"
    """A ``cancel`` call on the session dropped the request before it ran (not to be retried)."""
    INTERNAL = "internal"
    """A bug in the planner. The session was left as it was before the request."""


class ErrorBody(BaseModel):
    """Payload of every ``reply_err``: what was wrong and what was expected."""

    code: ErrorCode
    message: str
    details: dict[str, Any] = Field(default_factory=dict)
