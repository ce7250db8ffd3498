"""Client SDK of the MAGICIAN planner service (no torch needed): :class:`PlannerClient` connects to a
``magician-service`` daemon over Zenoh, :class:`Session` streams posed depth frames and asks for plans,
:class:`PlannerPool` spreads sessions over several daemons.
"""

from .client import PlannerClient, Session, default_zenoh_config
from .errors import (
    Cancelled,
    FailedPrecondition,
    InvalidArgument,
    PermissionDenied,
    PlannerError,
    PlannerTimeout,
    PlannerUnavailable,
    ResourceExhausted,
    SessionNotFound,
    Unimplemented,
    error_from_body,
)
from .pool import PlannerPool

__all__ = [
    "Cancelled",
    "FailedPrecondition",
    "InvalidArgument",
    "PermissionDenied",
    "PlannerClient",
    "PlannerError",
    "PlannerPool",
    "PlannerTimeout",
    "PlannerUnavailable",
    "ResourceExhausted",
    "Session",
    "SessionNotFound",
    "Unimplemented",
    "default_zenoh_config",
    "error_from_body",
]
