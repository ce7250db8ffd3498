"""The base classes of every wire model: strict validation, the protocol version, the session token."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from .codec import WIRE_CONFIG
from .version import PROTOCOL_VERSION


class WireModel(BaseModel):
    """Strict: see :data:`~magician.schemas.codec.WIRE_CONFIG` for what each field type accepts."""

    model_config = ConfigDict(**WIRE_CONFIG, arbitrary_types_allowed=True)


class Request(WireModel):
    protocol_version: int = PROTOCOL_VERSION


class Reply(WireModel):
    protocol_version: int = PROTOCOL_VERSION


MAX_TOKEN_LENGTH = 128


class SessionRequest(Request):
    """A request addressed to one session: it carries the session's token, the secret that
    ``create_session`` returned. Without it the call is ``permission_denied``."""

    token: str = Field(default="", max_length=MAX_TOKEN_LENGTH, description="the session's token (from create_session)")
