"""Geometric conventions shared by every process (DESIGN §3).

World frame: right-handed, Z up. Camera frame: OpenCV (+X right, +Y down, +Z forward). A pose is a
4x4 camera-to-world matrix ``T_wc``. Elevation is the pitch of the optical axis above the horizontal
plane; azimuth is its heading about +Z, from +X towards +Y. Angles are radians unless a name says deg.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, GetCoreSchemaHandler, GetJsonSchemaHandler, model_validator
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import core_schema

from .codec import ALLOWED_DTYPES, MAX_NDIM, WIRE_CONFIG, CodecError, decode_array, is_encoded_array

RIGIDITY_TOLERANCE = 1e-4

MAX_COORDINATE = 1e5
"""Largest |coordinate| of a world point the protocol accepts (box corners, camera heights, pose
translations), metres. The planner keeps its map and proxies in float32, which resolves 8 mm at
100 km; farther out it would quantise the scene, and at 1e38 overflow. Use a local frame."""

Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
"""A world coordinate, metres: finite, within +-:data:`MAX_COORDINATE`."""

Vector3 = Annotated[tuple[Coordinate, Coordinate, Coordinate], Field(strict=False)]
"""Three world coordinates; a list on the wire (msgpack has no tuple), numbers only."""


def _array_from_lists(value: list | tuple) -> np.ndarray:
    """Nested lists of numbers as an array (int64 or float64); refuse ragged lists, strings, bools."""
    try:
        array = np.asarray(value)
    except ValueError:
        raise ValueError("nested lists must be rectangular (every row the same length)") from None
    if array.dtype == object:
        raise ValueError("nested lists must be rectangular and hold numbers only")
    if array.dtype.kind not in "iuf":
        what = {"b": "booleans", "U": "strings", "S": "bytes"}.get(array.dtype.kind, f"{array.dtype} values")
        raise ValueError(f"nested lists must hold numbers only, got {what}")
    if array.ndim > MAX_NDIM:
        raise ValueError(f"nested lists may be at most {MAX_NDIM} deep, got {array.ndim}")
    return array


def _to_array(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    if is_encoded_array(value):
        try:
            return decode_array(value)
        except CodecError as exc:
            raise ValueError(str(exc)) from None
    if isinstance(value, (list, tuple)):
        return _array_from_lists(value)
    raise ValueError(f"expected an array ({{dtype, shape, data}} map or nested lists of numbers), got {type(value).__name__}")


ENCODED_ARRAY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "EncodedArray",
    "description": "a numpy array: little-endian bytes in C order; len(data) = prod(shape) * itemsize(dtype)",
    "properties": {
        "dtype": {"type": "string", "enum": list(ALLOWED_DTYPES)},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}, "maxItems": MAX_NDIM},
        "data": {"type": "string", "format": "binary", "description": "msgpack bin (raw bytes, not base64)"},
    },
    "required": ["dtype", "shape", "data"],
    "additionalProperties": False,
}
"""JSON Schema of an array on the wire (the :mod:`~magician.schemas.codec` map)."""


class _NDArrayAnnotation:
    """Pydantic adapter: accept an ndarray, an encoded ``{dtype, shape, data}`` map or nested lists
    of numbers; the dtype is kept as sent (the field's model checks it)."""

    @classmethod
    def _validate(cls, value: Any) -> np.ndarray:
        return _to_array(value)

    @classmethod
    def __get_pydantic_core_schema__(cls, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            cls._validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                lambda a: a.tolist(), when_used="json"
            ),
        )

    @classmethod
    def __get_pydantic_json_schema__(cls, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        # The map only: nested lists become int64 or float64 arrays, which no dtype-checked field
        # but the pose takes (it says so in its own schema).
        return dict(ENCODED_ARRAY_SCHEMA)


NDArray = Annotated[np.ndarray, _NDArrayAnnotation]
"""A numpy array field; dtype and shape are checked by the model that holds it."""


def check_rigid(matrix: Any, tolerance: float = RIGIDITY_TOLERANCE) -> np.ndarray:
    """Return ``matrix`` as a float64 4x4 rigid transform or raise ``ValueError`` saying why not."""
    T = np.asarray(matrix)
    if T.shape != (4, 4):
        raise ValueError(f"pose must be a 4x4 camera-to-world matrix, got shape {T.shape}")
    if not np.issubdtype(T.dtype, np.floating) and not np.issubdtype(T.dtype, np.integer):
        raise ValueError(f"pose must be numeric (float64 on the wire), got dtype {T.dtype}")
    T = T.astype(np.float64)
    if not np.all(np.isfinite(T)):
        raise ValueError("pose contains NaN or infinite values")
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > tolerance:
        raise ValueError(f"pose last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    orthogonality = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if orthogonality > tolerance:
        raise ValueError(
            f"pose rotation is not orthonormal (max |R^T R - I| = {orthogonality:.2e} > {tolerance:g}); "
            "scale or shear is not allowed"
        )
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tolerance:
        raise ValueError(f"pose rotation must have det +1 (a proper rotation), got {det:.6f}")
    return T


class _PoseAnnotation(_NDArrayAnnotation):
    """A pose on the wire: float64, or nested lists of numbers; rigid, with its camera centre within
    +-:data:`MAX_COORDINATE`. A float32 pose is refused, not widened: widening would hide the
    sender's precision loss (float32 carries ~7 digits, millimetres only within 10 km)."""

    @classmethod
    def _validate(cls, value: Any) -> np.ndarray:
        array = _to_array(value)
        if not isinstance(value, (list, tuple)) and array.dtype != np.float64:
            raise ValueError(f"pose dtype must be float64, got {array.dtype} (convert with np.asarray(pose, dtype=np.float64))")
        T = check_rigid(array)
        far = float(np.max(np.abs(T[:3, 3])))
        if far > MAX_COORDINATE:
            raise ValueError(f"pose translation {T[:3, 3].tolist()} is beyond +-{MAX_COORDINATE:g} m (MAX_COORDINATE); "
                             "use a local world frame")
        return T

    @classmethod
    def __get_pydantic_json_schema__(cls, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        encoded = {**ENCODED_ARRAY_SCHEMA, "title": "EncodedPose", "properties": {
            **ENCODED_ARRAY_SCHEMA["properties"],
            "dtype": {"type": "string", "const": "float64"},
            "shape": {"type": "array", "items": {"type": "integer"}, "const": [4, 4]},
        }}
        rows = {"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
                "minItems": 4, "maxItems": 4}
        return {"anyOf": [encoded, rows], "description": "rigid 4x4 camera-to-world matrix, float64"}


PoseMatrix = Annotated[np.ndarray, _PoseAnnotation]
"""A validated rigid 4x4 camera-to-world matrix (float64)."""

MAX_IMAGE_SIDE = 16384
"""Largest image width or height, pixels."""
MAX_FOCAL_PX = 1e6
"""Largest focal length, pixels (a 0.9 degree field of view across the widest image)."""


class Intrinsics(BaseModel):
    """Pinhole intrinsics in pixels, no distortion."""

    model_config = ConfigDict(**WIRE_CONFIG, frozen=True)

    fx: float = Field(gt=0, le=MAX_FOCAL_PX, description="focal length along x, pixels")
    fy: float = Field(gt=0, le=MAX_FOCAL_PX, description="focal length along y, pixels")
    cx: float = Field(ge=-MAX_IMAGE_SIDE, le=2 * MAX_IMAGE_SIDE, description="principal point x, pixels")
    cy: float = Field(ge=-MAX_IMAGE_SIDE, le=2 * MAX_IMAGE_SIDE, description="principal point y, pixels")
    width: int = Field(ge=1, le=MAX_IMAGE_SIDE)
    height: int = Field(ge=1, le=MAX_IMAGE_SIDE)

    @classmethod
    def from_vertical_fov(cls, width: int, height: int, vfov_deg: float = 60.0) -> "Intrinsics":
        """Square pixels, principal point at the image centre, ``vfov_deg`` across the height."""
        f = (height / 2.0) / math.tan(math.radians(vfov_deg) / 2.0)
        return cls(fx=f, fy=f, cx=width / 2.0, cy=height / 2.0, width=width, height=height)

    def scaled(self, factor: float) -> "Intrinsics":
        """The same camera at ``factor`` times the resolution (e.g. 0.25 for planning renders)."""
        width = max(1, round(self.width * factor))
        height = max(1, round(self.height * factor))
        sx, sy = width / self.width, height / self.height
        return Intrinsics(fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy, width=width, height=height)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def vertical_fov(self) -> float:
        return 2.0 * math.atan(self.height / (2.0 * self.fy))

    @property
    def horizontal_fov(self) -> float:
        return 2.0 * math.atan(self.width / (2.0 * self.fx))


class Box(BaseModel):
    """Axis-aligned box in world metres."""

    model_config = ConfigDict(**WIRE_CONFIG, frozen=True)

    min: Vector3
    max: Vector3

    @model_validator(mode="after")
    def _ordered(self) -> "Box":
        lo, hi = np.asarray(self.min), np.asarray(self.max)
        if not np.all(hi > lo):
            raise ValueError(f"box max {self.max} must exceed min {self.min} on every axis")
        return self

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.max) - np.asarray(self.min)

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.max) + np.asarray(self.min)) / 2.0

    def contains(self, points: np.ndarray, margin: float = 1e-9) -> np.ndarray:
        """Boolean mask of the ``[..., 3]`` points inside the box (borders included)."""
        p = np.asarray(points)
        return np.all((p >= np.asarray(self.min) - margin) & (p <= np.asarray(self.max) + margin), axis=-1)


def pose_from_angles(position: Any, elevation: float, azimuth: float) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking along (elevation, azimuth), no roll.

    The camera +X axis stays horizontal (right of the view direction) and +Y points downwards, as
    for a level OpenCV camera; |elevation| must stay below 90 degrees.
    """
    # Closed form of x = normalise(z x up), y = z x x: the planner builds thousands of poses a plan.
    ce, se = math.cos(elevation), math.sin(elevation)
    ca, sa = math.cos(azimuth), math.sin(azimuth)
    if abs(ce) < 1e-9:
        raise ValueError("elevation of +-90 degrees has no defined heading")
    sign = 1.0 if ce > 0 else -1.0
    T = np.eye(4)
    T[:3, 0] = (sign * sa, -sign * ca, 0.0)
    T[:3, 1] = (sign * se * ca, sign * se * sa, -sign * ce)
    T[:3, 2] = (ce * ca, ce * sa, se)
    T[:3, 3] = np.asarray(position, dtype=np.float64)
    return T


def angles_from_pose(T_wc: np.ndarray) -> tuple[float, float]:
    """(elevation, azimuth) of the optical axis of ``T_wc``, radians; azimuth in [0, 2*pi)."""
    z = np.asarray(T_wc, dtype=np.float64)[:3, 2]
    elevation = math.asin(max(-1.0, min(1.0, z[2] / np.linalg.norm(z))))
    azimuth = math.atan2(z[1], z[0]) % (2.0 * math.pi)
    return elevation, azimuth


def depth_to_points(
    depth: np.ndarray, intrinsics: "Intrinsics", T_wc: np.ndarray, max_range: float = math.inf, stride: int = 1
) -> np.ndarray:
    """Back-project a z-depth image to world points, shape [M, 3] float32.

    Pixels with depth 0, NaN, +inf or beyond ``max_range`` (z-depth, metres) give no point.
    ``stride`` keeps every n-th pixel along both axes (a cheap, deterministic subsample).
    """
    d = np.asarray(depth, dtype=np.float32)[::stride, ::stride]
    v, u = np.nonzero(np.isfinite(d) & (d > 0) & (d <= max_range))
    z = d[v, u].astype(np.float64)
    u = u * stride + 0.5  # pixel centres: pixel (0, 0) spans [0, 1) x [0, 1)
    v = v * stride + 0.5
    cam = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=-1)
    T = np.asarray(T_wc, dtype=np.float64)
    return (cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def pixel_rays(intrinsics: "Intrinsics") -> np.ndarray:
    """Camera-frame ray directions through every pixel centre, shape [H, W, 3], scaled so z = 1.

    Multiplying by a z-depth gives the camera-frame point; this is the convention shared by the
    simulator's sensor and the planner's back-projection.
    """
    u = np.arange(intrinsics.width) + 0.5
    v = np.arange(intrinsics.height) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy, np.ones_like(uu)], -1)
