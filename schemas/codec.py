"""msgpack codec for wire payloads, with numpy arrays as plain maps (never pickle).

An array travels as ``{"dtype": "float32", "shape": [256, 456], "data": <bytes>}``: little-endian,
C order. Only the dtypes in :data:`ALLOWED_DTYPES` are accepted, and the byte count must match the
shape exactly, so a decoder never allocates more than it was sent.

:data:`WIRE_CONFIG` is how every wire model validates what this codec delivers: strictly, in the
types msgpack itself carries.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict

WIRE_CONFIG = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
"""Validation rules shared by every wire model (requests, replies and what they hold):

- No coercion between types: an int field takes an int only (not ``"7"``, ``7.0`` or ``true``), a
  bool field ``true`` or ``false`` only (not ``1`` or ``"yes"``), a str field a str only (not bytes),
  a float field a number only (not ``"0.5"`` or ``true``). Ints ARE floats: msgpack and JSON
  writers send ``1`` for ``1.0``. Python-side, numpy float scalars count as floats; numpy integer
  scalars do not count as ints (``int(n)`` them: msgpack never delivers one).
- NaN and +-inf are refused in every float field ("a finite number"); arrays have their own rules
  (a depth image may hold NaN and +inf for "no return").
- What msgpack has no type for is accepted in the form msgpack gives it: a list for a tuple field
  (``Box`` corners), the value string for an enum field (``PlanStatus``), a map for a nested model,
  a ``{dtype, shape, data}`` map (or nested lists of numbers) for an array field. Those fields say
  so with ``Field(strict=False)`` on the container only: their items stay strict.
- An array keeps the dtype it was sent with; a field that needs one dtype refuses the others
  (a pose is float64: a float32 one is refused, not widened).
- Unknown fields are refused (a misspelt option is an error, not a silent default).
"""

WIRE_TYPE_ERRORS = frozenset({
    "int_type", "float_type", "bool_type", "string_type", "bytes_type", "list_type", "tuple_type", "dict_type",
    "model_type", "model_attributes_type", "is_instance_of", "enum", "literal_error", "finite_number",
    "union_tag_invalid", "none_required",
})
"""Pydantic error types about the kind of value sent (a strict type refused it), not its size: their
messages say what was sent (:func:`describe_wire_value`)."""


def describe_wire_value(value: Any) -> str:
    """A short description of a refused value for an error message: its type and, for a scalar, the
    value ("str '7'", "float nan", "a map")."""
    if value is None:
        return "null"
    if isinstance(value, (bool, int, float)):
        return f"{type(value).__name__} {value!r}"
    if isinstance(value, str):
        return f"str {value[:40]!r}" + ("..." if len(value) > 40 else "")
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"{len(value)} bytes"
    if isinstance(value, dict):
        return "a map"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    return type(value).__name__


ALLOWED_DTYPES = ("bool", "uint8", "uint16", "int32", "int64", "float32", "float64")
MAX_NDIM = 8


class CodecError(ValueError):
    """A payload or an encoded array is not what the protocol allows."""


def encode_array(array: np.ndarray) -> dict[str, Any]:
    """Encode ``array`` as a ``{dtype, shape, data}`` map (little-endian, C order)."""
    array = np.asarray(array)
    name = array.dtype.name
    if name not in ALLOWED_DTYPES:
        raise CodecError(f"dtype {name!r} cannot travel on the wire; allowed: {', '.join(ALLOWED_DTYPES)}")
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return {"dtype": name, "shape": list(array.shape), "data": little.tobytes()}


def is_encoded_array(value: Any) -> bool:
    return isinstance(value, dict) and set(value) == {"dtype", "shape", "data"}


def decode_array(value: Any) -> np.ndarray:
    """Decode a ``{dtype, shape, data}`` map; raise :class:`CodecError` saying what was wrong.

    The result is a read-only view of the received bytes when the host is little-endian.
    """
    if not is_encoded_array(value):
        raise CodecError("an array must be a map with exactly the keys 'dtype', 'shape' and 'data'")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in ALLOWED_DTYPES:
        raise CodecError(f"array dtype {dtype!r} is not allowed; expected one of {', '.join(ALLOWED_DTYPES)}")
    if (
        not isinstance(shape, (list, tuple))
        or len(shape) > MAX_NDIM
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
    ):
        raise CodecError(f"array shape must be a list of at most {MAX_NDIM} non-negative integers, got {shape!r}")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"array data must be bytes, got {type(data).__name__}")
    wire = np.dtype(dtype).newbyteorder("<")
    expected = math.prod(shape) * wire.itemsize
    if len(data) != expected:
        raise CodecError(
            f"array data holds {len(data)} bytes but dtype {dtype} and shape {list(shape)} need {expected}"
        )
    array = np.frombuffer(data, dtype=wire).reshape(shape)
    return array.astype(array.dtype.newbyteorder("="), copy=False)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, BaseModel):
        return obj.model_dump()
    if isinstance(obj, (tuple, set, frozenset)):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} on the wire")


def pack(obj: Any) -> bytes:
    """Serialise a pydantic model or plain structure (numpy arrays inside allowed) to msgpack."""
    if isinstance(obj, BaseModel):
        obj = obj.model_dump()
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(payload: bytes) -> Any:
    """Parse msgpack bytes; arrays stay encoded maps until a model validates them."""
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise CodecError(f"payload is not valid msgpack: {exc}") from None
