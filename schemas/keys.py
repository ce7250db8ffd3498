"""Zenoh key expressions of the planner protocol (DESIGN §4).

``magician/<planner>/@v1/<procedure>`` for planner-wide procedures and
``magician/<planner>/@v1/sessions/<session_id>/<procedure>`` for per-session ones.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .version import PROTOCOL_VERSION

ROOT = "magician"
VERSION_CHUNK = f"@v{PROTOCOL_VERSION}"

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the daemon listens and the SDK connects unless told otherwise (loopback only)."""
ENCODING = "application/msgpack"
"""Zenoh encoding of every request and reply payload."""

PLANNER_PROCEDURES = ("health", "create_session", "list_sessions")
SESSION_PROCEDURES = ("observe", "plan", "state", "reset", "close")

# Planner names and session ids become key chunks: no '/', no wildcards, no '$' or '#'.
_NAME = re.compile(r"^[A-Za-z0-9_\-.]{1,64}$")


def check_name(name: str, what: str = "planner name") -> str:
    """Return ``name`` if it can be a single key chunk, else raise ``ValueError``."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must match {_NAME.pattern} (letters, digits, '_', '-', '.')")
    return name


def planner_prefix(planner: str) -> str:
    return f"{ROOT}/{check_name(planner)}/{VERSION_CHUNK}"


def procedure_key(planner: str, procedure: str) -> str:
    return f"{planner_prefix(planner)}/{procedure}"


def session_key(planner: str, session_id: str, procedure: str) -> str:
    return f"{planner_prefix(planner)}/sessions/{check_name(session_id, 'session id')}/{procedure}"


def alive_key(planner: str) -> str:
    """Liveliness token, declared only once the planner is ready to answer."""
    return f"{planner_prefix(planner)}/alive"


def queryable_key(planner: str) -> str:
    """The single wildcard key the daemon declares its queryable on."""
    return f"{planner_prefix(planner)}/**"


@dataclass(frozen=True)
class ParsedKey:
    planner: str
    procedure: str
    session_id: str | None = None


def parse_key(key: str) -> ParsedKey:
    """Split a concrete request key into planner, optional session id and procedure.

    Raises ``ValueError`` for keys outside the protocol (wrong root, wrong version, bad shape).
    """
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ValueError(f"key {key!r} is not of the form {ROOT}/<planner>/{VERSION_CHUNK}/...")
    if parts[2] != VERSION_CHUNK:
        raise ValueError(f"key {key!r} speaks protocol {parts[2]!r}; this planner speaks {VERSION_CHUNK}")
    planner = parts[1]
    rest = parts[3:]
    if len(rest) == 1:
        return ParsedKey(planner=planner, procedure=rest[0])
    if len(rest) == 3 and rest[0] == "sessions":
        return ParsedKey(planner=planner, session_id=rest[1], procedure=rest[2])
    raise ValueError(
        f"key {key!r}: expected .../{VERSION_CHUNK}/<procedure> or .../{VERSION_CHUNK}/sessions/<id>/<procedure>"
    )
