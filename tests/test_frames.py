"""Frame adapters of the SDK (magician.client.frames): each convention against a case worked out by
hand, and every pair of functions round-trips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from magician.client import frames
from magician.schemas import check_rigid, pose_from_angles

S = math.sqrt(0.5)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    pose = np.eye(4)
    pose[:3, :3] = frames.quaternion_to_matrix(q)
    pose[:3, 3] = rng.uniform(-20, 20, size=3)
    return pose


def forward(pose: np.ndarray) -> np.ndarray:
    """World direction of the planner's optical axis (OpenCV +Z)."""
    return pose[:3, 2]


def down(pose: np.ndarray) -> np.ndarray:
    """World direction of the image's +Y (down the image)."""
    return pose[:3, 1]


# ---------------------------------------------------------------- hand-computed cases


def test_an_opengl_camera_at_identity_looks_down_world_minus_z():
    pose = frames.from_opengl(np.eye(4))
    assert np.allclose(forward(pose), [0, 0, -1]) and np.allclose(down(pose), [0, -1, 0])
    assert np.allclose(pose[:3, 0], [1, 0, 0])  # image right stays +X


def test_a_blender_camera_rotated_90_about_x_looks_along_world_plus_y():
    """Blender's default camera pointing at the horizon: rotation X = 90 degrees, so -Z (its view)
    becomes +Y and its +Y (up) becomes +Z."""
    matrix_world = np.eye(4)
    matrix_world[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    matrix_world[:3, 3] = [1.0, 2.0, 3.0]
    pose = frames.from_blender(matrix_world)
    assert np.allclose(forward(pose), [0, 1, 0]) and np.allclose(down(pose), [0, 0, -1])
    assert np.allclose(pose[:3, 3], [1, 2, 3])
    # the planner's own level camera looking along +Y is the same pose
    assert np.allclose(pose, pose_from_angles([1.0, 2.0, 3.0], 0.0, math.pi / 2))


def test_a_ros_camera_link_at_identity_looks_along_world_plus_x():
    pose = frames.from_ros(np.eye(4))  # REP 103: x forward, y left, z up
    assert np.allclose(forward(pose), [1, 0, 0])
    assert np.allclose(down(pose), [0, 0, -1])
    assert np.allclose(pose[:3, 0], [0, -1, 0])  # image right = the robot's right = -Y
    assert np.allclose(pose, pose_from_angles([0.0, 0.0, 0.0], 0.0, 0.0))


def test_a_ros_optical_frame_is_already_the_planners():
    pose = random_pose(np.random.default_rng(1))
    assert np.array_equal(frames.from_ros_optical(pose), pose)


def test_open3d_extrinsic_is_world_to_camera():
    camera_to_world = pose_from_angles([4.0, -2.0, 1.5], math.radians(-20), math.radians(30))
    extrinsic = np.linalg.inv(camera_to_world)
    assert np.allclose(frames.from_open3d(extrinsic), camera_to_world)
    centre = frames.from_open3d(extrinsic)[:3, 3]
    assert np.allclose(extrinsic[:3, :3] @ centre + extrinsic[:3, 3], 0)  # the centre maps to the origin


def test_pytorch3d_row_vector_camera_at_identity_looks_along_world_plus_z():
    """R = I, T = 0: the view frame is the world frame, +X left and +Y up, so image right is world -X
    and image down is world -Y; the camera sits at the origin."""
    pose = frames.from_pytorch3d(np.eye(3), np.zeros(3))
    assert np.allclose(forward(pose), [0, 0, 1]) and np.allclose(pose[:3, 0], [-1, 0, 0])
    assert np.allclose(down(pose), [0, -1, 0]) and np.allclose(pose[:3, 3], 0)


def test_pytorch3d_translation_is_in_view_coordinates():
    """x_view = x_world @ R + T with R = I: a camera whose T is (0, 0, 5) sees the world origin 5 m
    ahead, so its centre is at world (0, 0, -5)."""
    pose = frames.from_pytorch3d(np.eye(3), [0.0, 0.0, 5.0])
    assert np.allclose(pose[:3, 3], [0, 0, -5])


def test_quaternions_of_90_degrees_about_z_in_both_orders():
    expected = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    assert np.allclose(frames.quaternion_to_matrix([S, 0, 0, S], "wxyz"), expected)
    assert np.allclose(frames.quaternion_to_matrix([0, 0, S, S], "xyzw"), expected)
    assert np.allclose(frames.quaternion_to_matrix([2 * S, 0, 0, 2 * S]), expected)  # normalised first


def test_a_ros_pose_message_becomes_a_matrix():
    pose = frames.pose_from_position_quaternion([1, 2, 3], [0, 0, S, S])  # xyzw, as geometry_msgs sends it
    assert np.allclose(pose[:3, 3], [1, 2, 3]) and np.allclose(pose[:3, 0], [0, 1, 0])


def test_y_up_worlds_turn_z_up():
    up = frames.y_up_to_z_up() @ np.array([0.0, 1.0, 0.0, 0.0])
    assert np.allclose(up[:3], [0, 0, 1])
    assert np.isclose(np.linalg.det(frames.y_up_to_z_up()[:3, :3]), 1.0)


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [np.nan, 0, 0, 1]])
def test_a_quaternion_without_direction_is_refused(bad):
    with pytest.raises(ValueError, match="no direction"):
        frames.quaternion_to_matrix(bad)


def test_an_unknown_quaternion_order_is_refused():
    with pytest.raises(ValueError, match="'wxyz' or 'xyzw'"):
        frames.quaternion_to_matrix([1, 0, 0, 0], "zyxw")


# ---------------------------------------------------------------- round trips


PAIRS = [
    (frames.from_opengl, frames.to_opengl),
    (frames.from_blender, frames.to_blender),
    (frames.from_ros, frames.to_ros),
    (frames.from_ros_optical, frames.to_ros_optical),
    (frames.from_open3d, frames.to_open3d),
]


@pytest.mark.parametrize("convert, back", PAIRS, ids=[p[0].__name__.removeprefix("from_") for p in PAIRS])
def test_every_convention_round_trips_and_gives_a_rigid_pose(convert, back):
    rng = np.random.default_rng(7)
    for _ in range(20):
        theirs = random_pose(rng)
        ours = convert(theirs)
        check_rigid(ours)
        assert np.allclose(back(ours), theirs, atol=1e-12)
        assert np.allclose(convert(back(ours)), ours, atol=1e-12)


def test_pytorch3d_round_trips():
    rng = np.random.default_rng(8)
    for _ in range(20):
        ours = random_pose(rng)
        R, T = frames.to_pytorch3d(ours)
        assert np.allclose(frames.from_pytorch3d(R, T), ours, atol=1e-12)
        point = rng.normal(size=3) * 10
        view = point @ R + T  # PyTorch3D's own formula
        camera = np.linalg.inv(ours) @ np.append(point, 1.0)  # the planner's camera coordinates
        assert np.allclose(view, [-camera[0], -camera[1], camera[2]])


def test_quaternions_round_trip_in_both_orders():
    rng = np.random.default_rng(9)
    for _ in range(50):
        rotation = frames.quaternion_to_matrix(rng.normal(size=4))
        for order in ("wxyz", "xyzw"):
            q = frames.matrix_to_quaternion(rotation, order)
            assert np.isclose(np.linalg.norm(q), 1.0)
            assert np.allclose(frames.quaternion_to_matrix(q, order), rotation, atol=1e-12)
