"""Client SDK of the MAGICIAN planner service (no torch needed): :class:`PlannerClient` connects to a
``magician-service`` daemon over Zenoh, :class:`Session` streams posed depth frames and asks for plans.
"""

from .client import PlannerClient, Session, default_zenoh_config
from .errors import (
    FailedPrecondition,
    InvalidArgument,
    PlannerError,
    PlannerTimeout,
    PlannerUnavailable,
    ResourceExhausted,
    SessionNotFound,
    Unimplemented,
    error_from_body,
)

__all__ = [
    "FailedPrecondition",
    "InvalidArgument",
    "PlannerClient",
    "PlannerError",
    "PlannerTimeout",
    "PlannerUnavailable",
    "ResourceExhausted",
    "Session",
    "SessionNotFound",
    "Unimplemented",
    "default_zenoh_config",
    "error_from_body",
]
