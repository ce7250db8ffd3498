"""Camera poses from other tools' conventions to the planner's: OpenCV camera-to-world (DESIGN §3).

The planner's camera frame is OpenCV's: +X right, +Y down, +Z forward (the optical axis). Its
poses are camera-to-world 4x4 matrices in a right-handed, Z-up world. Robots and renderers use
other frames. Each ``from_*`` function below gives the planner's pose for a pose in another tool's
convention, and each ``to_*`` function is its inverse.

| convention | camera axes (right, up/down, forward) | what the tool's matrix maps |
|---|---|---|
| ``opengl`` (also NeRF, three.js) | +X right, +Y up, −Z forward | camera → world |
| ``blender`` (``camera.matrix_world``) | +X right, +Y up, −Z forward | camera → world |
| ``ros_optical`` (``*_optical_frame``, REP 103) | +X right, +Y down, +Z forward | camera → world (a TF lookup) |
| ``ros`` (``camera_link``, REP 103 body) | +Y left, +Z up, +X forward | camera → world (a TF lookup) |
| ``open3d`` (``extrinsic``) | +X right, +Y down, +Z forward | world → camera |
| ``pytorch3d`` (``R``, ``T``) | +X left, +Y up, +Z forward | world → camera, row vectors: ``x_cam = x_world @ R + T`` |

The world frame is left as given. A Y-up world (glTF, many NeRF datasets, Unity) needs
:func:`y_up_to_z_up` applied on the left as well.
"""

from __future__ import annotations

import numpy as np

# Camera axes of each convention, written as columns in OpenCV camera coordinates:
# M @ v_tool = v_opencv for a direction v_tool in the tool's camera frame.
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
_ROS_BODY_TO_OPENCV = np.array([[0.0, -1.0, 0.0],   # tool +X (forward) -> OpenCV +Z
                                [0.0, 0.0, -1.0],   # tool +Y (left)    -> OpenCV -X
                                [1.0, 0.0, 0.0]])   # tool +Z (up)      -> OpenCV -Y
_PYTORCH3D_TO_OPENCV = np.diag([-1.0, -1.0, 1.0])


def _matrix(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"a pose is a 4x4 matrix, got shape {list(pose.shape)}")
    return pose


def _with_camera_axes(camera_to_world: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """The same camera-to-world pose, its camera frame re-expressed: ``axes`` maps the new camera
    coordinates to the old ones."""
    out = _matrix(camera_to_world).copy()
    out[:3, :3] = out[:3, :3] @ axes
    return out


def rigid_inverse(pose: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 transform (transpose of the rotation, not a general inverse)."""
    pose = _matrix(pose)
    out = np.eye(4)
    out[:3, :3] = pose[:3, :3].T
    out[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return out


# ---------------------------------------------------------------- camera conventions


def from_opengl(camera_to_world: np.ndarray) -> np.ndarray:
    """OpenGL / NeRF / three.js camera-to-world (camera looks along −Z, +Y up) to the planner's."""
    return _with_camera_axes(camera_to_world, _OPENGL_TO_OPENCV.T)


def to_opengl(pose: np.ndarray) -> np.ndarray:
    return _with_camera_axes(pose, _OPENGL_TO_OPENCV)


def from_blender(matrix_world: np.ndarray) -> np.ndarray:
    """Blender's ``camera.matrix_world`` (camera looks along −Z, +Y up; Z-up world) to the planner's."""
    return from_opengl(matrix_world)


def to_blender(pose: np.ndarray) -> np.ndarray:
    return to_opengl(pose)


def from_ros_optical(camera_to_world: np.ndarray) -> np.ndarray:
    """A ROS ``*_optical_frame`` pose in a Z-up world (``map``, ``odom``): already OpenCV's axes."""
    return _matrix(camera_to_world).copy()


def to_ros_optical(pose: np.ndarray) -> np.ndarray:
    return _matrix(pose).copy()


def from_ros(camera_to_world: np.ndarray) -> np.ndarray:
    """A ROS body-frame camera pose (``camera_link``: +X forward, +Y left, +Z up) to the planner's."""
    return _with_camera_axes(camera_to_world, _ROS_BODY_TO_OPENCV.T)


def to_ros(pose: np.ndarray) -> np.ndarray:
    return _with_camera_axes(pose, _ROS_BODY_TO_OPENCV)


def from_open3d(extrinsic: np.ndarray) -> np.ndarray:
    """Open3D's ``extrinsic`` (world-to-camera, OpenCV axes) to the planner's camera-to-world."""
    return rigid_inverse(extrinsic)


def to_open3d(pose: np.ndarray) -> np.ndarray:
    return rigid_inverse(pose)


def from_pytorch3d(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """PyTorch3D's camera ``R`` [3, 3] and ``T`` [3] (world-to-view in row-vector form,
    ``x_view = x_world @ R + T``; view axes +X left, +Y up, +Z forward) to the planner's pose."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T = np.asarray(T, dtype=np.float64).reshape(3)
    world_to_view = np.eye(4)
    world_to_view[:3, :3] = R.T  # column-vector form: x_view = R^T x_world + T
    world_to_view[:3, 3] = T
    return _with_camera_axes(rigid_inverse(world_to_view), _PYTORCH3D_TO_OPENCV.T)


def to_pytorch3d(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The planner's pose as PyTorch3D's ``(R, T)``."""
    world_to_view = rigid_inverse(_with_camera_axes(pose, _PYTORCH3D_TO_OPENCV))
    return world_to_view[:3, :3].T.copy(), world_to_view[:3, 3].copy()


def y_up_to_z_up() -> np.ndarray:
    """The 4x4 rotation taking a Y-up world (glTF, Unity, most NeRF data) to the planner's Z-up one:
    (x, y, z) -> (x, -z, y). Apply it on the left: ``y_up_to_z_up() @ from_opengl(pose)``."""
    out = np.eye(4)
    out[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    return out


# ---------------------------------------------------------------- quaternions


def quaternion_to_matrix(q: np.ndarray, order: str = "wxyz") -> np.ndarray:
    """The 3x3 rotation of a quaternion given in ``order`` ``wxyz`` (Eigen's constructor, scipy's
    ``scalar_first=True``, Blender) or ``xyzw`` (ROS ``geometry_msgs/Quaternion``, scipy's
    default). It is normalised first; a zero quaternion is an error."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    if order == "xyzw":
        q = q[[3, 0, 1, 2]]
    elif order != "wxyz":
        raise ValueError(f"quaternion order must be 'wxyz' or 'xyzw', got {order!r}")
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has no direction (norm {norm})")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(rotation: np.ndarray, order: str = "wxyz") -> np.ndarray:
    """The unit quaternion of a 3x3 rotation, with w >= 0, in ``order`` (see :func:`quaternion_to_matrix`)."""
    m = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    # Shepperd's method: start from the largest of w, x, y, z, so nothing is divided by ~0.
    trace = np.trace(m)
    candidates = [trace, m[0, 0], m[1, 1], m[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    q = np.array(q)
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    if order == "xyzw":
        return q[[1, 2, 3, 0]]
    if order != "wxyz":
        raise ValueError(f"quaternion order must be 'wxyz' or 'xyzw', got {order!r}")
    return q


def pose_from_position_quaternion(position: np.ndarray, q: np.ndarray, order: str = "xyzw") -> np.ndarray:
    """A 4x4 pose from a position and a quaternion (``xyzw`` by default, as ROS sends them)."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(q, order)
    pose[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return pose
