"""The one exception the planner core raises on purpose: it carries a wire error code.

Anything else escaping the core is a bug and is reported as ``internal``.
"""

from __future__ import annotations

from typing import Any

from magician.schemas import ErrorBody, ErrorCode


class ServiceError(Exception):
    """A request that cannot be served, with the code and message the client will see."""

    def __init__(self, code: ErrorCode, message: str, details: dict[str, Any] | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.details = details or {}

    def body(self) -> ErrorBody:
        return ErrorBody(code=self.code, message=self.message, details=self.details)
