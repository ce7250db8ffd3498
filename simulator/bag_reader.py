"""Posed depth frames out of a ROS 1 or ROS 2 bag: depth, intrinsics and the camera's pose, time-synchronised.

The depth image drives: every ``sensor_msgs/Image`` on the depth topic becomes one frame at its header
stamp, with the intrinsics of the nearest ``sensor_msgs/CameraInfo`` and the camera's pose at that
stamp, from either

- a pose topic (``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped`` or ``nav_msgs/Odometry``)
  in the world frame, or
- the TF tree (``/tf`` and ``/tf_static``): the transforms chained from the image's ``frame_id`` (or
  ``camera_frame``) up to the world frame.

A pose at the image stamp is interpolated (linear in translation, slerp in rotation) between the
samples just before and after it when both lie within ``max_dt``, else the nearest sample within
``max_dt`` is taken; a frame with neither is skipped, and a :class:`SkippedFrame` says why. Frames come
in header-stamp order (a small reorder window absorbs a bag's arrival jitter).

The pose read is the optical frame's (``pose_frame="optical"``, the planner's convention unchanged) or
a ROS body frame's (``pose_frame="body"``, ``camera_link`` axes, converted by ``frames.from_ros``).
Conventions: :mod:`.bags`. Two passes over the bag: the small messages (poses, TF, CameraInfo) first,
then the images one at a time, so a long bag never sits in memory.
"""

from __future__ import annotations

import heapq
from bisect import bisect_left
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional, Union

import numpy as np

from magician.client import frames
from magician.schemas import Intrinsics, MoveReport

from . import bags

POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry")
REORDER_WINDOW = 16
"""Images held back to put them in stamp order; a bag's arrival jitter is a few frames at most."""
_FLOAT_ENCODINGS = {"32FC1": "f4", "64FC1": "f8"}
_UINT16_ENCODINGS = ("16UC1", "mono16")


@dataclass
class BagFrame:
    """One posed depth frame, ready for ``session.observe``."""

    index: int  # position among the bag's depth images, in stamp order
    stamp_ns: int
    depth: np.ndarray  # [H, W] float32 metres, or uint16 in units of depth_scale
    depth_scale: Optional[float]  # metres per unit of a uint16 image; None for float depth
    pose: np.ndarray  # [4, 4] camera-to-world, OpenCV (optical) axes
    intrinsics: Intrinsics
    last_move: Optional[MoveReport] = None


@dataclass
class SkippedFrame:
    """A depth image that gave no frame, and why (no pose within ``max_dt``, out of order)."""

    index: int
    stamp_ns: int
    reason: str


class PoseTrack:
    """Stamped samples of one rigid transform; :meth:`at` interpolates or takes the nearest within a tolerance."""

    def __init__(self, name: str):
        self.name = name
        self._samples: list[tuple[int, np.ndarray]] = []
        self._stamps: Optional[list[int]] = []  # None once a sample is added: sorted again when next read

    def add(self, ns: int, T: np.ndarray) -> None:
        self._samples.append((int(ns), T))
        self._stamps = None

    def __len__(self) -> int:
        return len(self._samples)

    def at(self, ns: int, max_dt_ns: int) -> tuple[Optional[np.ndarray], str]:
        """The transform at ``ns``, or ``None`` and the reason (how far the nearest sample is)."""
        if self._stamps is None:
            self._samples.sort(key=lambda s: s[0])
            self._stamps = [s for s, _ in self._samples]
        stamps = self._stamps
        if not stamps:
            return None, f"{self.name} has no sample"
        i = bisect_left(stamps, ns)
        if i < len(stamps) and stamps[i] == ns:
            return self._samples[i][1], ""
        before = self._samples[i - 1] if i > 0 else None
        after = self._samples[i] if i < len(stamps) else None
        near = [s for s in (before, after) if s is not None and abs(s[0] - ns) <= max_dt_ns]
        if len(near) == 2:
            w = (ns - before[0]) / (after[0] - before[0])
            return interpolate(before[1], after[1], w), ""
        if near:
            return near[0][1], ""
        gap = min(abs(s[0] - ns) for s in (before, after) if s is not None)
        return None, f"{self.name}: nearest sample {gap / 1e9:.3f} s away (max-dt {max_dt_ns / 1e9:.3f} s)"


def interpolate(Ta: np.ndarray, Tb: np.ndarray, w: float) -> np.ndarray:
    """The rigid transform ``w`` of the way from ``Ta`` to ``Tb``: lerp of translation, slerp of rotation."""
    qa = frames.matrix_to_quaternion(Ta[:3, :3])
    qb = frames.matrix_to_quaternion(Tb[:3, :3])
    dot = float(np.dot(qa, qb))
    if dot < 0:  # the shorter way round
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + w * (qb - qa)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - w) * theta) * qa + np.sin(w * theta) * qb) / np.sin(theta)
    out = np.eye(4)
    out[:3, :3] = frames.quaternion_to_matrix(q)
    out[:3, 3] = (1 - w) * Ta[:3, 3] + w * Tb[:3, 3]
    return out


class TfTree:
    """``/tf`` and ``/tf_static`` as parent links, each a :class:`PoseTrack` or a static transform."""

    def __init__(self):
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}  # child -> its pose in its parent
        self.dynamic: dict[str, PoseTrack] = {}

    def add(self, msg, static: bool) -> None:
        for t in msg.transforms:
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            self.parent[child] = parent
            T = bags.matrix_of_transform(t.transform)
            if static:
                self.static[child] = T
            else:
                self.dynamic.setdefault(child, PoseTrack(f"tf {parent} -> {child}")).add(bags.from_time(t.header.stamp), T)

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.parent and len(chain) <= len(self.parent):
            chain.append(self.parent[chain[-1]])
        return chain

    def _to_ancestor(self, chain: list[str], ns: int, max_dt_ns: int) -> tuple[Optional[np.ndarray], str]:
        """Pose of ``chain[0]`` in ``chain[-1]``: the product of the links' transforms at ``ns``."""
        T = np.eye(4)
        for child in reversed(chain[:-1]):
            link = self.static.get(child)
            if link is None:
                link, why = self.dynamic[child].at(ns, max_dt_ns)
                if link is None:
                    return None, why
            T = T @ link
        return T, ""

    def lookup(self, world: str, frame: str, ns: int, max_dt_ns: int) -> tuple[Optional[np.ndarray], str]:
        """Pose of ``frame`` in ``world`` at ``ns`` (through their nearest common ancestor)."""
        up, down = self._chain(frame), self._chain(world)
        common = next((f for f in up if f in down), None)
        if common is None:
            return None, f"no TF chain from {frame!r} to {world!r} (TF frames: {', '.join(sorted(set(self.parent) | set(self.parent.values())))})"
        T_common_frame, why = self._to_ancestor(up[: up.index(common) + 1], ns, max_dt_ns)
        if T_common_frame is None:
            return None, why
        T_common_world, why = self._to_ancestor(down[: down.index(common) + 1], ns, max_dt_ns)
        if T_common_world is None:
            return None, why
        return frames.rigid_inverse(T_common_world) @ T_common_frame, ""


def decode_depth(msg) -> tuple[np.ndarray, Optional[float]]:
    """A ``sensor_msgs/Image`` as the planner's depth: (float32 metres, None) or (uint16 mm, 0.001).

    Negative float depth (REP 118's -Inf "too close") becomes 0, "no measurement": the planner
    rejects negatives."""
    encoding = msg.encoding
    if encoding in _FLOAT_ENCODINGS:
        code = _FLOAT_ENCODINGS[encoding]
    elif encoding in _UINT16_ENCODINGS:
        code = "u2"
    else:
        raise bags.BagError(f"depth encoding {encoding!r} is not supported: use 32FC1 (metres) or 16UC1 (millimetres)")
    dtype = np.dtype((">" if msg.is_bigendian else "<") + code)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if step < width * dtype.itemsize or data.size < height * step:
        raise bags.BagError(f"depth image {width}x{height} {encoding} with step {step} holds only {data.size} bytes")
    rows = data[: height * step].reshape(height, step)[:, : width * dtype.itemsize]
    depth = np.ascontiguousarray(rows).view(dtype).reshape(height, width)
    if code == "u2":
        return depth.astype(np.uint16), bags.DEPTH_SCALE_16UC1
    depth = depth.astype(np.float32)
    depth[depth < 0] = 0.0
    return depth, None


class BagReader:
    """A bag opened for its frames. Use as a context manager; :meth:`frames` streams them.

    Args:
        path: a ROS 2 bag folder (sqlite3 or mcap) or a ROS 1 ``.bag`` file.
        depth_topic: ``sensor_msgs/Image`` topic of the depth frames.
        pose_topic: the camera pose topic; ``None`` with ``tf=True`` to chain TF instead.
        tf: read the pose from ``/tf`` and ``/tf_static``.
        camera_info_topic: default: ``camera_info`` beside the depth topic.
        world_frame: the frame the poses are expressed in (``map``).
        camera_frame: the TF frame of the camera (default: each image's ``frame_id``).
        pose_frame: ``optical`` (``*_optical_frame`` axes) or ``body`` (``camera_link`` axes).
        max_dt: seconds a pose may be from the image stamp.
        move_topic: the move reports (JSON strings); default: the simulator's, if the bag has it.
    """

    def __init__(self, path: str | Path, depth_topic: str = bags.DEPTH_TOPIC, pose_topic: Optional[str] = None,
                 tf: bool = False, camera_info_topic: Optional[str] = None, world_frame: str = bags.WORLD_FRAME,
                 camera_frame: Optional[str] = None, pose_frame: str = "optical", max_dt: float = 0.05,
                 move_topic: Optional[str] = None):
        if (pose_topic is None) == (not tf):
            raise ValueError("give the camera pose either as a pose topic or with tf=True (not both, not neither)")
        if pose_frame not in ("optical", "body"):
            raise ValueError(f"pose_frame must be 'optical' or 'body', got {pose_frame!r}")
        if not max_dt >= 0:
            raise ValueError(f"max_dt must be >= 0 seconds, got {max_dt}")
        typestore = bags.require_rosbags()
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"no bag at {self.path}")
        self._reader = AnyReader([self.path], default_typestore=typestore)
        self.depth_topic, self.pose_topic, self.tf = depth_topic, pose_topic, tf
        self.camera_info_topic = camera_info_topic or bags.sibling_topic(depth_topic, "camera_info")
        self.world_frame, self.camera_frame, self.pose_frame = world_frame.lstrip("/"), camera_frame, pose_frame
        self.max_dt_ns = int(round(max_dt * 1e9))
        self._move_topic_given = move_topic is not None
        self.move_topic = move_topic or bags.MOVE_TOPIC

    def __enter__(self) -> "BagReader":
        self._reader.open()
        try:
            self.topics = {c.topic: c.msgtype for c in self._reader.connections}
            self._check_topics()
            self._read_small_messages()
        except BaseException:
            self._reader.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._reader.close()

    def _check_topics(self) -> None:
        wanted = {self.depth_topic: ("sensor_msgs/msg/Image",), self.camera_info_topic: ("sensor_msgs/msg/CameraInfo",)}
        if self.pose_topic is not None:
            wanted[self.pose_topic] = POSE_TYPES
        if self.tf:
            wanted[bags.TF_TOPIC] = ("tf2_msgs/msg/TFMessage",)
        if self._move_topic_given:
            wanted[self.move_topic] = ("std_msgs/msg/String",)
        for topic, types in wanted.items():
            if topic not in self.topics:
                raise bags.BagError(f"{self.path}: no topic {topic!r}; the bag has:\n{bags.describe_topics(self.topics)}")
            if self.topics[topic] not in types:
                raise bags.BagError(f"{self.path}: topic {topic!r} is {self.topics[topic]}, expected {' or '.join(types)}")

    def _messages(self, topics: list[str]):
        """(topic, bag timestamp in ns, message) in bag order."""
        connections = [c for c in self._reader.connections if c.topic in topics]
        for connection, ns, raw in self._reader.messages(connections=connections):
            yield connection.topic, ns, self._reader.deserialize(raw, connection.msgtype)

    def _read_small_messages(self) -> None:
        self.poses = PoseTrack(self.pose_topic or "tf")
        self.tf_tree = TfTree()
        self.infos: list[tuple[int, Intrinsics]] = []
        self.moves: list[tuple[int, MoveReport]] = []
        topics = [self.camera_info_topic, self.pose_topic] if self.pose_topic else [self.camera_info_topic]
        if self.tf:
            topics += [bags.TF_TOPIC] + ([bags.TF_STATIC_TOPIC] if bags.TF_STATIC_TOPIC in self.topics else [])
        if self.move_topic in self.topics:
            topics.append(self.move_topic)
        for topic, ns, msg in self._messages(topics):
            if topic == self.camera_info_topic:
                self.infos.append((bags.from_time(msg.header.stamp), bags.intrinsics_of(msg)))
            elif topic == self.pose_topic:
                self._add_pose(msg)
            elif topic == self.move_topic:
                # std_msgs/String has no header: the bag's timestamp is the report's (the writer stamps it as its frame)
                self.moves.append((ns, MoveReport.model_validate(bags.parse_json(msg, topic))))
            else:
                self.tf_tree.add(msg, static=topic == bags.TF_STATIC_TOPIC)
        if not self.infos:
            raise bags.BagError(f"{self.path}: {self.camera_info_topic!r} has no message: the intrinsics are unknown")
        self.first_intrinsics = self.infos[0][1]
        self.infos.sort(key=lambda info: info[0])
        self.moves.sort(key=lambda m: m[0])
        self._info_stamps = [t for t, _ in self.infos]
        self._move_stamps = [t for t, _ in self.moves]

    def _add_pose(self, msg) -> None:
        frame_id = msg.header.frame_id.lstrip("/")
        if frame_id and frame_id != self.world_frame:
            raise bags.BagError(f"{self.pose_topic}: poses are in frame {frame_id!r}, not the world frame "
                                f"{self.world_frame!r}: pass --world-frame {frame_id} (or use --tf)")
        pose = msg.pose if msg.__msgtype__ == "geometry_msgs/msg/PoseStamped" else msg.pose.pose
        self.poses.add(bags.from_time(msg.header.stamp), bags.matrix_of_pose(pose))

    # ------------------------------------------------------------------ frames

    def frames(self) -> Iterator[Union[BagFrame, SkippedFrame]]:
        """Every depth image of the bag in stamp order, as a :class:`BagFrame` or a :class:`SkippedFrame`."""
        window: list[tuple[int, int, object]] = []
        last_ns = None
        for index, (ns, msg) in enumerate(self._images()):
            heapq.heappush(window, (ns, index, msg))
            if len(window) > REORDER_WINDOW:
                item, last_ns = self._frame(*heapq.heappop(window), last_ns)
                yield item
        while window:
            item, last_ns = self._frame(*heapq.heappop(window), last_ns)
            yield item

    def _images(self) -> Iterator[tuple[int, object]]:
        for _, _, msg in self._messages([self.depth_topic]):
            yield bags.from_time(msg.header.stamp), msg

    def _frame(self, ns: int, index: int, msg, last_ns: Optional[int]):
        if last_ns is not None and ns <= last_ns:
            return SkippedFrame(index, ns, f"stamp {ns / 1e9:.3f} s is not after the previous frame's "
                                f"({last_ns / 1e9:.3f} s): out of order beyond the reorder window, or a duplicate"), last_ns
        pose, why = self.pose_at(ns, msg.header.frame_id.lstrip("/"))
        if pose is None:
            return SkippedFrame(index, ns, f"no camera pose at {ns / 1e9:.3f} s: {why}"), last_ns
        depth, scale = decode_depth(msg)
        intrinsics = self.intrinsics_at(ns)
        if (intrinsics.height, intrinsics.width) != depth.shape:
            raise bags.BagError(f"{self.depth_topic}: image {depth.shape[1]}x{depth.shape[0]} at {ns / 1e9:.3f} s but "
                                f"{self.camera_info_topic} says {intrinsics.width}x{intrinsics.height}")
        return BagFrame(index, ns, depth, scale, pose, intrinsics, self.move_at(ns)), ns

    def pose_at(self, ns: int, image_frame: str) -> tuple[Optional[np.ndarray], str]:
        """The planner's camera-to-world at ``ns`` (``None`` and why, when there is none within max-dt)."""
        if self.tf:
            frame = self.camera_frame or image_frame
            if not frame:
                return None, "the image has no frame_id: pass --camera-frame"
            T, why = self.tf_tree.lookup(self.world_frame, frame, ns, self.max_dt_ns)
        else:
            T, why = self.poses.at(ns, self.max_dt_ns)
        if T is None:
            return None, why
        return (frames.from_ros(T) if self.pose_frame == "body" else frames.from_ros_optical(T)), ""

    def intrinsics_at(self, ns: int) -> Intrinsics:
        """The CameraInfo nearest in time (intrinsics rarely change, so no tolerance)."""
        return self.infos[_nearest(self._info_stamps, ns)][1]

    def move_at(self, ns: int) -> Optional[MoveReport]:
        """The move report nearest ``ns`` within max-dt (the simulator stamps it as its frame)."""
        if not self.moves:
            return None
        k = _nearest(self._move_stamps, ns)
        return self.moves[k][1] if abs(self._move_stamps[k] - ns) <= self.max_dt_ns else None


def _nearest(stamps: list[int], ns: int) -> int:
    """Index of the stamp nearest ``ns`` in a sorted, non-empty list."""
    i = bisect_left(stamps, ns)
    return min((k for k in (i - 1, i) if 0 <= k < len(stamps)), key=lambda k: abs(stamps[k] - ns))


def read_plans(path: str | Path, path_topic: str = bags.PATH_TOPIC, plan_topic: str = bags.PLAN_TOPIC) -> list[dict]:
    """The plans a simulator bag recorded: each ``nav_msgs/Path`` (``poses`` [N, 4, 4]) with the JSON
    of the same stamp on ``plan_topic`` when the bag has it (status, reason, actions, gains, frame)."""
    typestore = bags.require_rosbags()
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)], default_typestore=typestore) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        if path_topic not in topics:
            raise bags.BagError(f"{path}: no topic {path_topic!r}; the bag has:\n{bags.describe_topics(topics)}")
        plans: dict[int, dict] = {}
        connections = [c for c in reader.connections if c.topic in (path_topic, plan_topic)]
        for connection, ns, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, connection.msgtype)
            entry = plans.setdefault(ns, {"stamp_ns": ns})
            if connection.topic == path_topic:
                entry["poses"] = np.array([bags.matrix_of_pose(p.pose) for p in msg.poses]).reshape(-1, 4, 4)
            else:
                entry.update(bags.parse_json(msg, plan_topic))
    return [plans[ns] for ns in sorted(plans)]
