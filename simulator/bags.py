"""ROS bags without a ROS install: what the bag writer and reader share (conventions, topics, messages).

``rosbags`` (the pure-Python reader and writer of ROS 1 and ROS 2 bags) is optional: install it with
``pip install 'magician[ros]'``. Nothing here imports it at module level, so ``magician-sim`` runs
without it; only writing or reading a bag needs it, and says so with :class:`RosbagsMissing`.

Conventions (REP 103, REP 105, REP 118):

- The planner's camera frame is OpenCV's (+X right, +Y down, +Z forward): exactly ROS's
  ``*_optical_frame``. A ``geometry_msgs/PoseStamped`` of an optical frame in ``map`` (or a TF
  lookup ``map -> camera_optical_frame``) *is* the planner's camera-to-world matrix, unchanged.
- A ROS body frame (``camera_link``: +X forward, +Y left, +Z up) differs from the optical frame by a
  fixed rotation: :func:`magician.client.frames.from_ros` turns its pose into the planner's.
- Depth is ``sensor_msgs/Image``: ``32FC1`` in metres (NaN: no measurement, +Inf: nothing within
  range, -Inf: too close), or ``16UC1`` in millimetres (0: no measurement).
- Intrinsics are the ``K`` matrix of ``sensor_msgs/CameraInfo`` (row-major ``[fx 0 cx; 0 fy cy; 0 0 1]``),
  the pixel convention of OpenCV and of the planner.
- Stamps are integer nanoseconds; a header stamp is ``builtin_interfaces/Time`` (sec, nanosec).

The simulator's bags (:class:`~.bag_writer.BagWriter`) use the topics and frames below; the reader
takes any names.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from magician.client import frames
from magician.schemas import Intrinsics

DEPTH_TOPIC = "/camera/depth/image"
CAMERA_INFO_TOPIC = "/camera/depth/camera_info"
POSE_TOPIC = "/camera/pose"
PATH_TOPIC = "/planner/path"
PLAN_TOPIC = "/magician/plan"
"""``std_msgs/String``: the plan as JSON (status, reason, actions, gains): what nav_msgs/Path cannot hold."""
MOVE_TOPIC = "/magician/last_move"
"""``std_msgs/String``: the frame's :class:`~magician.schemas.MoveReport` as JSON, stamped as the frame."""
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"

WORLD_FRAME = "map"
OPTICAL_FRAME = "camera_optical_frame"
BODY_FRAME = "camera_link"

FRAME_PERIOD_NS = 100_000_000
"""The simulator's bags stamp frame ``k`` at ``START_NS + k * FRAME_PERIOD_NS`` (10 Hz)."""
START_NS = 1_000_000_000
"""Not 0: tf2 reads a zero stamp as "the latest", so a bag's first frame starts at 1 s."""

TYPESTORE = "ROS2_JAZZY"
"""The message definitions the writer embeds (Jazzy; the same for every type used here since Humble)."""

MM_PER_M = 1000.0
DEPTH_SCALE_16UC1 = 0.001
"""Metres per unit of a ``16UC1`` depth image (millimetres, the ROS depth-camera convention)."""


class RosbagsMissing(ImportError):
    """``rosbags`` is not installed."""


class BagError(ValueError):
    """A bag that cannot be read as asked: a topic is missing, a message is malformed, no frame has a pose."""


def require_rosbags():
    """The ``rosbags`` package, or :class:`RosbagsMissing` saying how to install it."""
    try:
        import rosbags  # noqa: F401
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise RosbagsMissing("ROS bag support needs the optional package rosbags: pip install 'magician[ros]' "
                             f"(or pip install rosbags) ({exc})") from None
    return get_typestore(getattr(Stores, TYPESTORE))


# ---------------------------------------------------------------- stamps


def stamp_ns(step: int) -> int:
    """The stamp of the simulator's frame ``step`` in its bags, nanoseconds."""
    return START_NS + int(step) * FRAME_PERIOD_NS


def to_time(typestore, ns: int):
    """``builtin_interfaces/msg/Time`` of ``ns`` nanoseconds."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return typestore.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def from_time(stamp) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (or ROS 1 ``time``: ``sec``/``nanosec``)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(typestore, ns: int, frame_id: str):
    return typestore.types["std_msgs/msg/Header"](stamp=to_time(typestore, ns), frame_id=frame_id)


# ---------------------------------------------------------------- poses


def pose_msg(typestore, T: np.ndarray):
    """``geometry_msgs/Pose`` of a 4x4 rigid transform (quaternion in ROS's ``xyzw`` order)."""
    T = np.asarray(T, dtype=np.float64)
    types = typestore.types
    x, y, z = (float(v) for v in T[:3, 3])
    qx, qy, qz, qw = (float(v) for v in frames.matrix_to_quaternion(T[:3, :3], order="xyzw"))
    return types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                                           orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))


def transform_msg(typestore, T: np.ndarray):
    """``geometry_msgs/Transform`` of a 4x4 rigid transform."""
    pose = pose_msg(typestore, T)
    p = pose.position
    return typestore.types["geometry_msgs/msg/Transform"](
        translation=typestore.types["geometry_msgs/msg/Vector3"](x=p.x, y=p.y, z=p.z), rotation=pose.orientation)


def matrix_of_pose(pose) -> np.ndarray:
    """4x4 of a ``geometry_msgs/Pose``."""
    p, q = pose.position, pose.orientation
    return _matrix([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])


def matrix_of_transform(transform) -> np.ndarray:
    """4x4 of a ``geometry_msgs/Transform`` (the child frame's pose in the parent frame)."""
    t, q = transform.translation, transform.rotation
    return _matrix([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])


def _matrix(position, quaternion_xyzw) -> np.ndarray:
    try:
        return frames.pose_from_position_quaternion(position, quaternion_xyzw, order="xyzw")
    except ValueError as exc:
        raise BagError(f"a pose in the bag is not a rigid transform: {exc}") from None


def optical_in_body() -> np.ndarray:
    """``camera_link -> camera_optical_frame``: the fixed rotation a ROS camera driver publishes on
    ``/tf_static`` (the optical frame's pose in the body frame)."""
    return frames.from_ros(np.eye(4))


# ---------------------------------------------------------------- intrinsics and JSON payloads


def camera_info_msg(typestore, ns: int, frame_id: str, intrinsics: Intrinsics):
    """``sensor_msgs/CameraInfo`` of pinhole ``intrinsics``: no distortion, P = [K | 0]."""
    k = intrinsics
    types = typestore.types
    return types["sensor_msgs/msg/CameraInfo"](
        header=header(typestore, ns, frame_id), height=k.height, width=k.width, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.array([k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]),
        r=np.eye(3).reshape(9), p=np.array([k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
        binning_x=0, binning_y=0,
        roi=types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def intrinsics_of(info) -> Intrinsics:
    """The planner's intrinsics from a ``sensor_msgs/CameraInfo`` (ROS 2 ``k`` or ROS 1 ``K``).

    Binning and a region of interest would change the pixel grid; they are refused, not guessed."""
    K = np.asarray(info.k if hasattr(info, "k") else info.K, dtype=np.float64).reshape(-1)
    if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
        raise BagError(f"CameraInfo K {K.tolist()} is not a pinhole camera matrix")
    binning = (int(getattr(info, "binning_x", 0)), int(getattr(info, "binning_y", 0)))
    roi = getattr(info, "roi", None)
    if max(binning) > 1 or (roi is not None and (roi.width or roi.height)):
        raise BagError(f"CameraInfo with binning {binning} or a region of interest is not supported")
    try:
        return Intrinsics(fx=K[0], fy=K[4], cx=K[2], cy=K[5], width=int(info.width), height=int(info.height))
    except ValueError as exc:
        raise BagError(f"CameraInfo does not give valid intrinsics: {exc}") from None


def string_msg(typestore, payload: dict[str, Any]):
    return typestore.types["std_msgs/msg/String"](data=json.dumps(payload, separators=(",", ":")))


def parse_json(msg, topic: str) -> dict[str, Any]:
    try:
        value = json.loads(msg.data)
    except (AttributeError, ValueError) as exc:
        raise BagError(f"{topic}: expected std_msgs/String holding JSON ({exc})") from None
    if not isinstance(value, dict):
        raise BagError(f"{topic}: expected a JSON object, got {type(value).__name__}")
    return value


def describe_topics(topics: dict[str, str]) -> str:
    """``topic (type)`` lines of a bag, for error messages."""
    return "\n".join(f"  {name} ({msgtype})" for name, msgtype in sorted(topics.items())) or "  (none)"


def sibling_topic(topic: str, name: str) -> str:
    """``/camera/depth/image`` -> ``/camera/depth/camera_info``: image_transport's convention."""
    head, _, _ = topic.rstrip("/").rpartition("/")
    return f"{head}/{name}"
