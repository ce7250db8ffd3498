"""The records of the session journal (:mod:`magician.service.journal`): how a record is framed on
disk, so that a torn or corrupt one is detected, and how its values become msgpack (numpy arrays as
the wire's maps, 128-bit ints tagged).

A record is framed as ``[length u32 LE][crc32 u32 LE][msgpack body]``; the crc covers the length
too, so a corrupt length is caught like a corrupt body.
"""

from __future__ import annotations

import logging
import struct
import zlib
from dataclasses import fields
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from magician.schemas.codec import decode_array, encode_array, is_encoded_array

from .session_view import PlanUpdate

log = logging.getLogger("magician.service.journal")

_FRAME = struct.Struct("<II")  # length, crc32 of (length bytes + body)
MAX_RECORD_BYTES = 1 << 30
"""A length field above this is corruption, not a record (a depth frame is at most 32 MiB)."""
_BIG_INT_TAG = "$int"  # msgpack ints stop at 64 bits; PCG64's state and increment are 128-bit
_RECORD_FIELDS = {"observe": ("payload",), "plan": ("update", "request_id", "reply"), "reset": (), "close": ()}
"""Record kind -> the fields it must have (besides ``kind`` and ``t``, its UNIX time)."""


# ---------------------------------------------------------------------------------- framing


def frame(body: bytes) -> tuple[bytes, bytes]:
    """(frame header, body) of one record; written together with one ``writev``."""
    length = struct.pack("<I", len(body))
    return _FRAME.pack(len(body), zlib.crc32(body, zlib.crc32(length))), body


def read_frames(path: Path) -> tuple[list[bytes], int | None]:
    """The bodies of the good records of ``path``, in order, and the byte offset of the first bad
    one (``None``: the file ends cleanly). A bad record is logged, never raised."""
    data = path.read_bytes()
    bodies: list[bytes] = []
    offset = 0
    while offset < len(data):
        body, problem = _frame_at(data, offset)
        if problem is not None:
            log.warning("journal %s: %s at byte %d; dropping it and the %d bytes after it (the records before "
                        "it are kept)", path, problem, offset, len(data) - offset)
            return bodies, offset
        bodies.append(body)
        offset += _FRAME.size + len(body)
    return bodies, None


def _frame_at(data: bytes, offset: int) -> tuple[bytes, str | None]:
    if len(data) - offset < _FRAME.size:
        return b"", f"torn record header ({len(data) - offset} of {_FRAME.size} bytes)"
    length, crc = _FRAME.unpack_from(data, offset)
    start = offset + _FRAME.size
    if length > MAX_RECORD_BYTES:
        return b"", f"record length {length} exceeds {MAX_RECORD_BYTES} (corrupt length)"
    if start + length > len(data):
        return b"", f"torn record ({len(data) - start} of {length} bytes)"
    body = data[start:start + length]
    if zlib.crc32(body, zlib.crc32(data[offset:offset + 4])) != crc:
        return b"", "corrupt record (crc32 mismatch)"
    return body, None


# ---------------------------------------------------------------------------------- records


def encode_value(value: Any) -> Any:
    """A msgpack-ready copy of ``value``: ints beyond 64 bits as ``{"$int": "<decimal>"}``, numpy
    arrays as the wire's ``{dtype, shape, data}`` maps, tuples as lists."""
    if isinstance(value, bool) or value is None or isinstance(value, (float, str, bytes)):
        return value
    if isinstance(value, int):
        return value if -(2**63) <= value < 2**64 else {_BIG_INT_TAG: str(value)}
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, np.generic):
        return encode_value(value.item())
    if isinstance(value, dict):
        return {k: encode_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [encode_value(v) for v in value]
    raise TypeError(f"cannot journal a {type(value).__name__}")


def decode_value(value: Any) -> Any:
    """Inverse of :func:`encode_value` (tuples come back as lists, arrays as writable copies)."""
    if isinstance(value, dict):
        if set(value) == {_BIG_INT_TAG}:
            return int(value[_BIG_INT_TAG])
        if is_encoded_array(value):
            return decode_array(value).copy()
        return {k: decode_value(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode_value(v) for v in value]
    return value


_UPDATE_FIELDS = ("rng_state", "first_plan_gain", "sent", "plans_without_gain")
assert tuple(f.name for f in fields(PlanUpdate)) == _UPDATE_FIELDS, "journal every PlanUpdate field"


def encode_update(update: PlanUpdate) -> dict:
    return {name: encode_value(getattr(update, name)) for name in _UPDATE_FIELDS}


def decode_update(record: dict) -> PlanUpdate:
    sent = record["sent"]
    return PlanUpdate(rng_state=record["rng_state"], first_plan_gain=record["first_plan_gain"],
                      sent=None if sent is None else (np.asarray(sent[0]), np.asarray(sent[1])),
                      plans_without_gain=record.get("plans_without_gain"))  # absent from older journals


def pack_record(record: dict) -> bytes:
    return msgpack.packb(encode_value(record), use_bin_type=True)


def unpack_record(body: bytes) -> dict:
    record = decode_value(msgpack.unpackb(body, raw=False, strict_map_key=True))
    kind = record.get("kind") if isinstance(record, dict) else None
    if kind not in _RECORD_FIELDS:
        raise ValueError(f"not a journal record (kind {kind!r})")
    missing = [name for name in _RECORD_FIELDS[kind] if name not in record]
    if missing:
        raise ValueError(f"{kind} record without {', '.join(missing)}")
    return record
