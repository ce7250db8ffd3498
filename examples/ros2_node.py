"""A ROS 2 node that asks the MAGICIAN planner where the camera should look next (docs/ros2.md).

It subscribes to a depth image, its CameraInfo and the camera's pose, pairs them by stamp
(``message_filters.ApproximateTimeSynchronizer``), sends each posed frame to a planner session with
the SDK (``session.observe``), asks for a plan after every ``plan_every`` frames (``session.plan``)
and publishes the planned camera poses as ``nav_msgs/Path`` on ``/planner/path``.

The planner daemon is reached over Zenoh by the SDK itself (``connect``: its endpoint), so this node
needs no Zenoh bridge; only ``pip install magician`` (numpy, pydantic, msgpack, eclipse-zenoh) next
to a ROS 2 install. The session's bounds and action space come from a SessionSpec JSON file
(``session_spec``); its sensor intrinsics are replaced by the first CameraInfo.

Run (a ROS 2 shell, the daemon running on the robot or reachable from it)::

    python examples/ros2_node.py --ros-args -p connect:=tcp/127.0.0.1:7447 -p session_spec:=spec.json \\
        -r depth:=/camera/depth/image_rect_raw -r camera_info:=/camera/depth/camera_info -r pose:=/camera/pose

The pose topic is a ``geometry_msgs/PoseStamped`` of the camera's optical frame in the world frame
(the planner's convention as it is); ``-p pose_frame:=body`` takes a ``camera_link`` pose instead.
Everything ROS is imported inside :func:`main`, so this file also imports without ROS: the
:class:`PlannerBridge` works on any objects with the fields of the ROS messages (rosbags' too).
"""

from __future__ import annotations

import json
from typing import Optional

import numpy as np

from magician.client import PlannerClient, frames
from magician.schemas import Intrinsics, PlanResult, SessionSpec

_DEPTH_DTYPES = {"32FC1": "f4", "64FC1": "f8", "16UC1": "u2", "mono16": "u2"}


def depth_from_image(msg) -> tuple[np.ndarray, Optional[float]]:
    """``sensor_msgs/Image`` -> (float32 metres, None) or (uint16 millimetres, 0.001), as ``observe`` takes them."""
    if msg.encoding not in _DEPTH_DTYPES:
        raise ValueError(f"depth encoding {msg.encoding!r} is not supported: use 32FC1 or 16UC1")
    dtype = np.dtype((">" if msg.is_bigendian else "<") + _DEPTH_DTYPES[msg.encoding])
    rows = np.frombuffer(bytes(msg.data), np.uint8)[: msg.height * msg.step].reshape(msg.height, msg.step)
    depth = np.ascontiguousarray(rows[:, : msg.width * dtype.itemsize]).view(dtype).reshape(msg.height, msg.width)
    if dtype.kind == "u":
        return depth.astype(np.uint16), 0.001
    depth = depth.astype(np.float32)
    depth[depth < 0] = 0.0  # REP 118's -Inf ("too close") is "no measurement" to the planner
    return depth, None


def intrinsics_from_camera_info(msg) -> Intrinsics:
    """The pinhole part of ``sensor_msgs/CameraInfo`` (use a rectified depth image: distortion is ignored)."""
    k = np.asarray(msg.k, dtype=np.float64).reshape(9)
    return Intrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=int(msg.width), height=int(msg.height))


def pose_from_msg(pose, pose_frame: str = "optical") -> np.ndarray:
    """``geometry_msgs/Pose`` of the camera in the world -> the planner's camera-to-world (OpenCV axes)."""
    p, q = pose.position, pose.orientation
    T = frames.pose_from_position_quaternion([p.x, p.y, p.z], [q.x, q.y, q.z, q.w], order="xyzw")
    return frames.from_ros(T) if pose_frame == "body" else frames.from_ros_optical(T)


class PlannerBridge:
    """The node's logic without ROS: messages in, SDK calls, plans out."""

    def __init__(self, client: PlannerClient, spec: SessionSpec, plan_every: int = 1, pose_frame: str = "optical"):
        self.client, self.spec, self.plan_every, self.pose_frame = client, spec, plan_every, pose_frame
        self.session = None
        self.n_frames = 0

    def on_frame(self, depth_msg, info_msg, pose_msg) -> Optional[PlanResult]:
        """One synchronised (Image, CameraInfo, PoseStamped); the plan when one is due."""
        intrinsics = intrinsics_from_camera_info(info_msg)
        if self.session is None:  # the camera is known only from its first CameraInfo
            self.session = self.client.create_session(self.spec.model_copy(update={"sensor_intrinsics": intrinsics}))
        depth, scale = depth_from_image(depth_msg)
        stamp = depth_msg.header.stamp
        self.session.observe(depth, pose_from_msg(pose_msg.pose, self.pose_frame), intrinsics=intrinsics,
                             depth_scale=scale, timestamp=stamp.sec + stamp.nanosec * 1e-9)
        self.n_frames += 1
        return self.session.plan() if self.n_frames % self.plan_every == 0 else None

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


def main(argv=None) -> None:
    import message_filters
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path
    from rclpy.node import Node
    from sensor_msgs.msg import CameraInfo, Image

    rclpy.init(args=argv)
    node = Node("magician_planner")
    connect = node.declare_parameter("connect", "tcp/127.0.0.1:7447").value
    planner = node.declare_parameter("planner", "default").value
    spec_path = node.declare_parameter("session_spec", "session_spec.json").value
    plan_every = node.declare_parameter("plan_every", 1).value
    pose_frame = node.declare_parameter("pose_frame", "optical").value
    world_frame = node.declare_parameter("world_frame", "map").value
    slop = node.declare_parameter("slop", 0.05).value  # seconds between an image and its pose

    with open(spec_path) as f:
        spec = SessionSpec.model_validate(json.load(f))
    client = PlannerClient(connect=connect, planner=planner)
    client.wait_until_ready(timeout=30)
    bridge = PlannerBridge(client, spec, plan_every=plan_every, pose_frame=pose_frame)
    path_pub = node.create_publisher(Path, "/planner/path", 1)

    def on_frame(depth_msg, info_msg, pose_msg):
        plan = bridge.on_frame(depth_msg, info_msg, pose_msg)
        if plan is None:
            return
        path = Path()
        path.header.stamp, path.header.frame_id = depth_msg.header.stamp, world_frame
        for T in np.asarray(plan.poses):
            stamped = PoseStamped()
            stamped.header = path.header
            x, y, z, w = frames.matrix_to_quaternion(T[:3, :3], order="xyzw")
            stamped.pose.position.x, stamped.pose.position.y, stamped.pose.position.z = (float(v) for v in T[:3, 3])
            stamped.pose.orientation.x, stamped.pose.orientation.y = float(x), float(y)
            stamped.pose.orientation.z, stamped.pose.orientation.w = float(z), float(w)
            path.poses.append(stamped)
        path_pub.publish(path)
        node.get_logger().info(f"plan {plan.plan_index}: {plan.status.value}, next {plan.actions[:1]}, "
                               f"gain {plan.total_gain:.1f}")

    subscribers = [message_filters.Subscriber(node, Image, "depth"),
                   message_filters.Subscriber(node, CameraInfo, "camera_info"),
                   message_filters.Subscriber(node, PoseStamped, "pose")]
    sync = message_filters.ApproximateTimeSynchronizer(subscribers, queue_size=10, slop=slop)
    sync.registerCallback(on_frame)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        bridge.close()
        client.close()
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
