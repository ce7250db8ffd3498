"""The ray-cast depth sensor: z-depth against analytic scenes, misses, range, batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from magician.schemas import Intrinsics, pixel_rays, pose_from_angles
from magician.simulator import sensor as sensor_module
from magician.simulator.sensor import DepthSensor, RayCaster, require_embree

SMALL = Intrinsics.from_vertical_fov(96, 64, 60.0)

# An inward-facing room 20 x 16 x 10 m, off the origin so that no symmetry lines up with pixel rays.
ROOM_CENTER = np.array([1.3, -0.7, 5.2])
ROOM_EXTENT = np.array([20.0, 16.0, 10.0])


@pytest.fixture(scope="module")
def room() -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=ROOM_EXTENT, transform=trimesh.transformations.translation_matrix(ROOM_CENTER))
    mesh.invert()  # faces look inwards, as a room's walls do
    return mesh


@pytest.fixture(scope="module")
def ground() -> trimesh.Trimesh:
    """A 2 km square ground plane at z = 0.3: two triangles, open (not watertight)."""
    s = 1000.0
    vertices = [[-s, -s, 0.3], [s, -s, 0.3], [s, s, 0.3], [-s, s, 0.3]]
    return trimesh.Trimesh(vertices=vertices, faces=[[0, 1, 2], [0, 2, 3]], process=False)


def expected_plane_depth(T_wc: np.ndarray, intrinsics: Intrinsics, plane_z: float) -> np.ndarray:
    """Analytic z-depth of the horizontal plane z = plane_z per pixel; +inf where the ray never reaches it."""
    rays = pixel_rays(intrinsics) @ T_wc[:3, :3].T  # world directions of z = 1 camera rays
    t = (plane_z - T_wc[2, 3]) / rays[..., 2]
    return np.where(t > 0, t, np.inf)


def test_embree_is_available():
    require_embree()
    assert trimesh.ray.has_embree


def test_missing_embree_is_a_clear_error(monkeypatch, room):
    monkeypatch.setattr(sensor_module.trimesh.ray, "has_embree", False)
    with pytest.raises(RuntimeError, match="pip install embreex"):
        DepthSensor(room)


def test_depth_image_is_float32_height_by_width(room):
    depth = DepthSensor(room, SMALL).render(pose_from_angles(ROOM_CENTER, 0.0, 0.0))
    assert depth.dtype == np.float32
    assert depth.shape == (SMALL.height, SMALL.width)


def test_facing_a_wall_every_pixel_reads_the_wall_distance(room):
    # Looking along +X from 3.7 m in front of the x = max wall, the wall fills the whole view
    # (its half-size 8 x 5 m exceeds 3.7 m times the 0.87 x 0.58 half-field-of-view tangents).
    wall_x = ROOM_CENTER[0] + ROOM_EXTENT[0] / 2
    position = np.array([wall_x - 3.7, ROOM_CENTER[1] + 0.21, ROOM_CENTER[2] - 0.13])
    depth = DepthSensor(room, SMALL, max_range=100.0).render(pose_from_angles(position, 0.0, 0.0))
    assert np.max(np.abs(depth - 3.7)) < 1e-4


def test_tilted_camera_matches_analytic_ray_plane_depth(ground):
    T = pose_from_angles([2.5, -1.5, 7.0], math.radians(-50.0), math.radians(33.0))
    depth = DepthSensor(ground, SMALL, max_range=1e4).render(T)
    expected = expected_plane_depth(T, SMALL, 0.3)
    assert np.all(np.isfinite(expected))  # the whole view looks down at the plane
    assert np.max(np.abs(depth - expected)) < 1e-4


def test_rays_that_miss_read_inf(ground):
    # Level camera: the upper half of the image looks at the sky.
    T = pose_from_angles([0.0, 0.0, 2.0], 0.0, 0.0)
    depth = DepthSensor(ground, SMALL, max_range=1e4).render(T)
    expected = expected_plane_depth(T, SMALL, 0.3)
    sky = ~np.isfinite(expected)
    assert sky.any() and (~sky).any()
    assert np.all(np.isposinf(depth[sky]))
    assert np.max(np.abs(depth[~sky] - expected[~sky]) / expected[~sky]) < 1e-5


def test_hits_beyond_max_range_read_inf(ground):
    T = pose_from_angles([0.0, 0.0, 2.0], math.radians(-20.0), 0.0)
    max_range = 8.0
    depth = DepthSensor(ground, SMALL, max_range=max_range).render(T)
    expected = expected_plane_depth(T, SMALL, 0.3)
    far = expected > max_range
    assert far.any() and (~far).any()
    assert np.all(np.isposinf(depth[far]))
    assert np.max(np.abs(depth[~far] - expected[~far])) < 1e-4


def test_render_many_equals_render_per_pose(room):
    sensor = DepthSensor(room, SMALL, max_range=12.0)
    poses = np.stack([
        pose_from_angles(ROOM_CENTER + [1.0, 2.0, -1.0], math.radians(e), math.radians(a))
        for e, a in ((0, 0), (30, 100), (-45, 250))
    ])
    batch = sensor.render_many(poses)
    assert batch.shape == (3, SMALL.height, SMALL.width)
    for pose, depth in zip(poses, batch):
        np.testing.assert_array_equal(depth, sensor.render(pose))


def test_render_many_accepts_other_intrinsics(room):
    sensor = DepthSensor(room, SMALL)
    other = SMALL.scaled(0.5)
    assert sensor.render_many(pose_from_angles(ROOM_CENTER, 0.0, 0.0)[None], other).shape == (1, other.height, other.width)


def test_first_hit_distance_is_euclidean_along_unnormalised_directions(room):
    sensor = DepthSensor(room)
    origin = ROOM_CENTER
    directions = np.array([[5.0, 0.0, 0.0], [0.0, 0.0, -0.1], [3.0, 4.0, 0.0]])
    distances = sensor.first_hit_distance(np.tile(origin, (3, 1)), directions)
    # +X wall 10 m away, floor 5 m below, and the (3, 4, 0) diagonal meets the +Y wall (8 m) at 10 m.
    np.testing.assert_allclose(distances, [10.0, 5.0, 10.0], atol=1e-4)


def test_first_hit_distance_is_inf_on_a_miss(ground):
    distances = DepthSensor(ground).first_hit_distance([[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]])
    assert np.isposinf(distances[0])


def test_raycaster_respects_max_t(room):
    caster = RayCaster(room)
    t, prim = caster.cast([ROOM_CENTER, ROOM_CENTER], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], max_t=[9.0, 11.0])
    assert np.isposinf(t[0]) and prim[0] == -1
    assert abs(t[1] - 10.0) < 1e-4 and prim[1] >= 0
