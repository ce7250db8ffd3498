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

PLANNER_PROCEDURES = ("health", "metrics", "schema", "create_session", "list_sessions")
SESSION_PROCEDURES = ("observe", "plan", "state", "reset", "close", "cancel")

# Planner names and session ids become key chunks (no '/', no wildcards, no '$' or '#') and folder
# names of the journal (no leading '.': hidden, and the journal's own .broken-/.closed- names).
_NAME = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_\-.]{0,63}$")


def check_name(name: str, what: str = "planner name") -> str:
    """Return ``name`` if it can be a single key chunk, else raise ``ValueError``."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must match {_NAME.pattern} (1-64 letters, digits, '_', '-', '.'; "
                         "not starting with '.')")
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


# str(ZenohId): lowercase hex of up to 16 bytes, leading zeros dropped (so 1 to 32 digits).
ZENOH_ID = re.compile(r"^[0-9a-f]{1,32}$")


def owned_alive_key(planner: str, zid: object) -> str:
    """The second liveliness token by which a daemon names itself, ``magician/<planner>/@v1/alive/<zid>``:
    Zenoh does not tell who declared a token, and the SDK takes only replies from that node.
    ``zid``: the daemon's ``session.info.zid()`` or its string form."""
    zid = str(zid)
    if not ZENOH_ID.match(zid):
        raise ValueError(f"{zid!r} is not a Zenoh id (1 to 32 lowercase hex digits)")
    return f"{alive_key(planner)}/{zid}"


def alive_selector(planner: str) -> str:
    """What a client subscribes to: ``magician/<planner>/@v1/alive/**``, which matches both the plain
    token (``**`` matches zero chunks) and the owned ones."""
    return f"{alive_key(planner)}/**"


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
