"""An episode as a ROS 2 bag: an :class:`~.episode.EpisodeObserver` that a ROS user opens in their own tools.

Topics (frames and conventions in :mod:`.bags`):

| topic | type | what |
|---|---|---|
| ``/camera/depth/image`` | ``sensor_msgs/Image`` (``32FC1`` metres, or ``16UC1`` mm) | the frame, in ``camera_optical_frame`` |
| ``/camera/depth/camera_info`` | ``sensor_msgs/CameraInfo`` | its pinhole intrinsics |
| ``/camera/pose`` | ``geometry_msgs/PoseStamped`` in ``map`` | the optical frame's pose as sent to the planner |
| ``/tf`` | ``tf2_msgs/TFMessage`` | ``map -> camera_link`` (the same pose, body axes) |
| ``/tf_static`` | ``tf2_msgs/TFMessage`` | ``camera_link -> camera_optical_frame`` (the fixed optical rotation) |
| ``/planner/path`` | ``nav_msgs/Path`` in ``map`` | the poses of each plan (optical frames) |
| ``/magician/plan`` | ``std_msgs/String`` (JSON) | each plan's status, reason, actions and gains |
| ``/magician/last_move`` | ``std_msgs/String`` (JSON) | the frame's move report, when it has one |

Frame ``k`` is stamped ``1 s + k * 0.1 s`` (deterministic: the same episode gives the same bag); the
plan made after it half a period later. The pose recorded is the one the planner was sent (noisy
under ``--pose-noise``): a replay of the bag gives the planner what it had.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from magician.client import frames
from magician.schemas import Intrinsics, MoveReport, PlanResult

from . import bags

DEPTH_ENCODINGS = ("32FC1", "16UC1")
STORAGES = ("mcap", "sqlite3")


def depth_to_16uc1(depth: np.ndarray) -> np.ndarray:
    """Metres to millimetres; what 16UC1 cannot hold (NaN, +-Inf, <= 0, beyond 65.535 m) becomes 0
    ("no measurement"): 16UC1 has no "nothing within range" value."""
    depth = np.asarray(depth, dtype=np.float64)
    mm = np.rint(depth * bags.MM_PER_M)
    valid = np.isfinite(mm) & (mm > 0) & (mm <= np.iinfo(np.uint16).max)
    return np.where(valid, mm, 0).astype(np.uint16)


class BagWriter:
    """Writes a ROS 2 bag at ``path`` (a folder that must not exist yet) as an episode runs.

    Args:
        path: the bag folder to create.
        depth_encoding: ``32FC1`` (float metres, lossless) or ``16UC1`` (millimetres, see :func:`depth_to_16uc1`).
        storage: ``mcap`` (ROS 2 Jazzy's default, Foxglove reads it directly) or ``sqlite3``.
    """

    def __init__(self, path: str | Path, depth_encoding: str = "32FC1", storage: str = "mcap",
                 world_frame: str = bags.WORLD_FRAME, optical_frame: str = bags.OPTICAL_FRAME,
                 body_frame: str = bags.BODY_FRAME):
        if depth_encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"depth_encoding must be one of {DEPTH_ENCODINGS}, got {depth_encoding!r}")
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        self.typestore = bags.require_rosbags()
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already: a bag is written into a new folder")
        self.depth_encoding, self.storage = depth_encoding, storage
        self.world_frame, self.optical_frame, self.body_frame = world_frame, optical_frame, body_frame
        self._writer = None  # opened by the first message: an episode that never starts leaves no folder
        self._closed = False
        self._static_written = False
        self._last_plan_ns = 0
        self._connections: dict = {}

    def _open(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if self._closed:
            raise ValueError(f"the bag {self.path} is closed")
        self._writer = Writer(self.path, version=8, storage_plugin=getattr(StoragePlugin, self.storage.upper()))
        self._writer.open()

    @staticmethod
    def _topics() -> dict[str, str]:
        return {
            bags.DEPTH_TOPIC: "sensor_msgs/msg/Image", bags.CAMERA_INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
            bags.POSE_TOPIC: "geometry_msgs/msg/PoseStamped", bags.TF_TOPIC: "tf2_msgs/msg/TFMessage",
            bags.TF_STATIC_TOPIC: "tf2_msgs/msg/TFMessage", bags.PATH_TOPIC: "nav_msgs/msg/Path",
            bags.PLAN_TOPIC: "std_msgs/msg/String", bags.MOVE_TOPIC: "std_msgs/msg/String",
        }

    def _add(self, topic: str, msgtype: str):
        qos = ()
        if topic == bags.TF_STATIC_TOPIC:
            qos = (_latched_qos(),)  # as tf2's static broadcaster: a late subscriber still gets it
        return self._writer.add_connection(topic, msgtype, typestore=self.typestore, offered_qos_profiles=qos)

    def _write(self, topic: str, ns: int, msg) -> None:
        if self._writer is None:
            self._open()
        if topic not in self._connections:  # on first use: the bag lists only the topics it holds
            self._connections[topic] = self._add(topic, self._topics()[topic])
        connection = self._connections[topic]
        self._writer.write(connection, ns, self.typestore.serialize_cdr(msg, connection.msgtype))

    # ------------------------------------------------------------------ one message each

    def write_depth(self, ns: int, depth: np.ndarray) -> None:
        """``depth`` [H, W] z-depth in metres (float32; +Inf for no return within range)."""
        depth = np.asarray(depth)
        if self.depth_encoding == "16UC1":
            data, bytes_per_pixel = depth_to_16uc1(depth).astype("<u2"), 2
        else:
            data, bytes_per_pixel = np.ascontiguousarray(depth, dtype="<f4"), 4
        height, width = depth.shape
        msg = self.typestore.types["sensor_msgs/msg/Image"](
            header=bags.header(self.typestore, ns, self.optical_frame), height=height, width=width,
            encoding=self.depth_encoding, is_bigendian=0, step=width * bytes_per_pixel,
            data=np.frombuffer(data.tobytes(), dtype=np.uint8))
        self._write(bags.DEPTH_TOPIC, ns, msg)

    def write_camera_info(self, ns: int, intrinsics: Intrinsics) -> None:
        self._write(bags.CAMERA_INFO_TOPIC, ns, bags.camera_info_msg(self.typestore, ns, self.optical_frame, intrinsics))

    def write_pose(self, ns: int, pose: np.ndarray) -> None:
        """``pose``: the optical frame's camera-to-world [4, 4] (the planner's pose, unchanged)."""
        msg = self.typestore.types["geometry_msgs/msg/PoseStamped"](
            header=bags.header(self.typestore, ns, self.world_frame), pose=bags.pose_msg(self.typestore, pose))
        self._write(bags.POSE_TOPIC, ns, msg)

    def write_tf(self, ns: int, pose: np.ndarray) -> None:
        """``world -> body`` at ``ns``; ``body -> optical`` once, on ``/tf_static``."""
        if not self._static_written:
            mount = self._transform(ns, self.body_frame, self.optical_frame, bags.optical_in_body())
            self._write(bags.TF_STATIC_TOPIC, ns, self.typestore.types["tf2_msgs/msg/TFMessage"](transforms=[mount]))
            self._static_written = True
        body = self._transform(ns, self.world_frame, self.body_frame, frames.to_ros(pose))
        self._write(bags.TF_TOPIC, ns, self.typestore.types["tf2_msgs/msg/TFMessage"](transforms=[body]))

    def _transform(self, ns: int, parent: str, child: str, T: np.ndarray):
        return self.typestore.types["geometry_msgs/msg/TransformStamped"](
            header=bags.header(self.typestore, ns, parent), child_frame_id=child,
            transform=bags.transform_msg(self.typestore, T))

    def write_move(self, ns: int, report: MoveReport) -> None:
        self._write(bags.MOVE_TOPIC, ns, bags.string_msg(self.typestore, report.model_dump(mode="json", exclude_none=True)))

    def write_plan(self, ns: int, plan: PlanResult, frame: Optional[int] = None) -> None:
        """The plan's poses as ``nav_msgs/Path`` and the rest of it as JSON on ``/magician/plan``."""
        types = self.typestore.types
        poses = [types["geometry_msgs/msg/PoseStamped"](header=bags.header(self.typestore, ns, self.world_frame),
                                                        pose=bags.pose_msg(self.typestore, T))
                 for T in np.asarray(plan.poses)]
        path = types["nav_msgs/msg/Path"](header=bags.header(self.typestore, ns, self.world_frame), poses=poses)
        self._write(bags.PATH_TOPIC, ns, path)
        self._write(bags.PLAN_TOPIC, ns, bags.string_msg(self.typestore, {
            "frame": frame, "plan_index": plan.plan_index, "status": plan.status.value, "reason": plan.reason,
            "strategy": plan.strategy, "actions": list(plan.actions), "gains": [float(g) for g in plan.gains],
            "execute_steps": plan.execute_steps,
        }))

    # ------------------------------------------------------------------ EpisodeObserver

    def on_frame(self, step: int, depth: np.ndarray, pose: np.ndarray, sent_pose: np.ndarray, intrinsics: Intrinsics,
                 coverage: float, last_move: Optional[MoveReport]) -> None:
        ns = bags.stamp_ns(step)
        self.write_depth(ns, depth)
        self.write_camera_info(ns, intrinsics)
        self.write_pose(ns, sent_pose)
        self.write_tf(ns, sent_pose)
        if last_move is not None:
            self.write_move(ns, last_move)

    def on_plan(self, step: int, plan: PlanResult, session) -> None:
        # Half a period after its frame; a second plan after the same frame (a plan with no move
        # leaves the robot where it is) gets a later stamp still, so stamps never go back.
        ns = max(bags.stamp_ns(step) + bags.FRAME_PERIOD_NS // 2, self._last_plan_ns + 1)
        self._last_plan_ns = ns
        self.write_plan(ns, plan, frame=step)

    def close(self) -> None:
        self._closed = True
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _latched_qos():
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)
