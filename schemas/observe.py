"""The ``observe`` procedure's bodies: a posed depth frame or point cloud, and what became of the last
move (DESIGN §4-5)."""

from __future__ import annotations

from typing import Annotated, Any, Literal, Optional

import numpy as np
from pydantic import Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from .geometry import Coordinate, Intrinsics, NDArray, PoseMatrix
from .point_cloud import MAX_CLOUD_POINTS, check_points
from .wire import Reply, SessionRequest, WireModel

MAX_DEPTH_PIXELS = 4096 * 2048
"""Largest depth frame accepted (8.4 MP); a bigger one is ``resource_exhausted``."""



Point3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
"""A point in world metres: three finite numbers within +-MAX_COORDINATE."""


class MoveReport(WireModel):
    """What became of the last move the robot tried, between its previous frame and this one.

    The robot knows whether its safety layer let it move; the planner can only guess from the
    poses, and pose noise makes that guess unreliable. A refusal tells the planner where an obstacle
    it has not mapped stands, so it neither plans the move again nor boxes the robot in.
    """

    outcome: Literal["made", "refused"]
    target: Optional[Point3] = Field(
        default=None, description="camera centre the robot was sent to (a planned pose's translation), world metres; "
        "default: the first move of the last plan",
    )
    travelled: Optional[float] = Field(
        default=None, ge=0.0, le=1.0, allow_inf_nan=False,
        description="refused only: fraction of the move that was clear, i.e. how far the robot went (or could have "
        "gone) before the obstacle stopped it",
    )
    contact: Optional[Point3] = Field(
        default=None, description="refused only: where the robot touched or sensed the obstacle, world metres",
    )

    @field_validator("target", "contact", mode="before")
    @classmethod
    def _array_to_list(cls, value: Any) -> Any:
        return value.tolist() if isinstance(value, np.ndarray) else value

    @model_validator(mode="after")
    def _refusal_details(self) -> "MoveReport":
        if self.outcome == "made" and (self.travelled is not None or self.contact is not None):
            raise ValueError("travelled and contact describe a refused move; a move that was made has neither")
        return self


class ObserveRequest(SessionRequest):
    """One posed frame: a depth image or a point cloud, exactly one of the two. ``depth`` is float32
    metres of z-depth, or uint16 with ``depth_scale`` metres per unit (0.001 for millimetres); 0, NaN
    and +inf mean no return, negative is invalid. ``points`` (:mod:`.point_cloud`): the planner maps
    the points within ``sensor_range`` of the pose's translation and carves along every ray up to its
    point or the range; the reply's ``n_valid_pixels`` counts the points within range."""

    seq: int = Field(ge=0, lt=2**63, description="client sequence number; a repeated seq is acknowledged, not integrated twice")
    depth: Optional[NDArray] = Field(
        default=None, description="[H, W] z-depth image: float32 metres, or uint16 with depth_scale; or send points")
    points: Optional[NDArray] = Field(
        default=None, description=f"[N, 3] float32 metres, a posed point cloud (N <= {MAX_CLOUD_POINTS}), every "
        "point the end of a ray from the pose's translation; or send depth")
    points_frame: Optional[Literal["world", "sensor"]] = Field(
        default=None, description="frame of points: world (the default) or sensor (the pose's OpenCV camera frame)")
    pose: PoseMatrix = Field(description="camera-to-world 4x4 (OpenCV camera axes), float64; for points the sensor's "
                             "pose, whose translation is the origin of every ray")
    depth_scale: Optional[float] = Field(default=None, gt=0.0, allow_inf_nan=False)
    intrinsics: Optional[Intrinsics] = Field(default=None, description="default: the session's sensor_intrinsics")
    timestamp: Optional[float] = Field(default=None, allow_inf_nan=False)
    last_move: Optional[MoveReport] = Field(
        default=None, description="what became of the move tried since the previous frame; without it the planner "
        "guesses (a frame where the last plan started means refused), until a client has sent one report",
    )

    @field_validator("depth")
    @classmethod
    def _check_depth(cls, depth: np.ndarray | None) -> np.ndarray | None:
        if depth is None:
            return None
        if depth.ndim != 2:
            raise ValueError(f"depth must be a 2-D (height, width) image, got shape {list(depth.shape)}")
        if depth.size > MAX_DEPTH_PIXELS:
            raise PydanticCustomError(
                "resource_exhausted",
                "depth image of {pixels} pixels exceeds the limit of {limit}",
                {"pixels": int(depth.size), "limit": MAX_DEPTH_PIXELS},
            )
        if depth.dtype == np.float32:
            if np.any(depth < 0) or np.any(np.isneginf(depth)):
                raise ValueError("depth holds negative values; use 0, NaN or +inf for no return")
        elif depth.dtype != np.uint16:
            raise ValueError(f"depth dtype must be float32 (metres) or uint16 (with depth_scale), got {depth.dtype}")
        return depth

    @field_validator("points")
    @classmethod
    def _check_points(cls, points: np.ndarray | None) -> np.ndarray | None:
        return None if points is None else check_points(points)

    @model_validator(mode="after")
    def _check_frame(self) -> "ObserveRequest":
        if (self.depth is None) == (self.points is None):
            given = "both" if self.depth is not None else "neither"
            raise ValueError(f"observe takes exactly one of depth (an image) and points (a point cloud), got {given}")
        if self.points is not None:
            depth_only = [name for name in ("depth_scale", "intrinsics") if getattr(self, name) is not None]
            if depth_only:
                verb = "apply" if len(depth_only) > 1 else "applies"
                raise ValueError(f"{' and '.join(depth_only)} {verb} to a depth image only, not to points")
            return self
        if self.points_frame is not None:
            raise ValueError("points_frame applies to points only, not to a depth image")
        if self.depth.dtype == np.uint16 and self.depth_scale is None:
            raise ValueError("uint16 depth needs depth_scale (metres per unit, e.g. 0.001 for millimetres)")
        if self.depth.dtype == np.float32 and self.depth_scale is not None:
            raise ValueError("depth_scale applies to uint16 depth only; float32 depth is already in metres")
        if self.intrinsics is not None:
            check_depth_shape(self.depth, self.intrinsics)
        return self

    def depth_metres(self) -> np.ndarray:
        """Depth as float32 metres; invalid pixels (0 or NaN) are 0, no-return within range is +inf."""
        if self.depth is None:
            raise ValueError("this frame is a point cloud: it has no depth image")
        if self.depth.dtype == np.uint16:
            return self.depth.astype(np.float32) * np.float32(self.depth_scale)
        return np.nan_to_num(self.depth, nan=0.0, posinf=np.inf)


def check_depth_shape(depth: np.ndarray, intrinsics: Intrinsics) -> None:
    expected = (intrinsics.height, intrinsics.width)
    if tuple(depth.shape) != expected:
        raise ValueError(
            f"depth shape {list(depth.shape)} does not match intrinsics (height, width) = {list(expected)}"
        )


class ObserveReply(Reply):
    seq: int
    integrated: bool = Field(description="false when this seq had been integrated before")
    n_valid_pixels: int
    n_points_added: int
    n_map_points: int
    n_frames: int
