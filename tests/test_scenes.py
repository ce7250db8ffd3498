"""Scenes, scene specs, the robot's collision checks and the visible-surface ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from magician.schemas import Box
from magician.simulator import ground_truth
from magician.simulator.ground_truth import default_cache_dir, visible_surface
from magician.simulator.robot import Robot
from magician.simulator.scenes.spec import SceneSpec, auto_spec
from magician.simulator.scenes import BUILTIN_SCENES, Scene, castle_scene, load_mesh, load_scene, mesh_hash
from magician.simulator.sensor import DepthSensor


@pytest.fixture(scope="module")
def castle() -> Scene:
    return load_scene("castle", seed=0)


def box(center, size) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(center))


def quad(z: float = 0.0, half: float = 5.0) -> trimesh.Trimesh:
    """An open square of two triangles facing +Z."""
    vertices = [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]
    return trimesh.Trimesh(vertices=vertices, faces=[[0, 1, 2], [0, 2, 3]], process=False)


# ---------------------------------------------------------------- castle


def test_castle_is_deterministic_in_its_seed():
    assert mesh_hash(castle_scene(0)) == mesh_hash(castle_scene(0))


def test_castle_changes_with_the_seed():
    assert mesh_hash(castle_scene(0)) != mesh_hash(castle_scene(1))


def test_castle_is_tens_of_metres_and_modest_in_triangles():
    mesh = castle_scene(0)
    extent = mesh.extents
    assert 35.0 <= extent[0] <= 70.0 and 35.0 <= extent[1] <= 70.0
    assert 15.0 <= extent[2] <= 30.0
    assert len(mesh.faces) < 50_000


def test_castle_ground_top_is_at_z_zero():
    mesh = castle_scene(0)
    sensor = DepthSensor(mesh)
    # Straight down from 50 m over the ground margin, outside the walls.
    x = mesh.bounds[1][0] - 1.0
    assert sensor.first_hit_distance([[x, 0.0, 50.0]], [[0.0, 0.0, -1.0]])[0] == pytest.approx(50.0, abs=1e-4)


def test_castle_is_a_builtin_scene():
    assert BUILTIN_SCENES["castle"] is castle_scene


# ---------------------------------------------------------------- auto spec


def test_auto_spec_bounds_contain_the_mesh(castle):
    assert np.all(castle.spec.bounds.contains(castle.mesh.vertices))


def test_auto_spec_camera_box_surrounds_the_bounds_horizontally(castle):
    bounds, camera = castle.spec.bounds, castle.spec.camera_box
    assert np.all(np.asarray(camera.min)[:2] < np.asarray(bounds.min)[:2])
    assert np.all(np.asarray(camera.max)[:2] > np.asarray(bounds.max)[:2])
    assert camera.max[2] > bounds.max[2]  # the camera can look down on the top


def test_auto_spec_grid_and_parameters_suit_the_castle(castle):
    spec = castle.spec
    assert 8 <= spec.nx <= 12 and 8 <= spec.ny <= 12 and 3 <= spec.nz <= 5
    assert np.all(spec.action_space().step < 10.0)
    assert 0.2 <= spec.coverage_epsilon <= 0.6
    assert spec.gt_voxel_size == pytest.approx(spec.coverage_epsilon / 2)
    assert 20.0 <= spec.sensor_range <= 120.0


def test_auto_spec_has_five_distinct_collision_free_starts_in_the_camera_box(castle):
    spec = castle.spec
    robot = Robot(castle.mesh, clearance=spec.robot_clearance)
    assert len(spec.start_indices) == 5
    assert len({index[:3] for index in spec.start_indices}) == 5
    for k in range(5):
        position = spec.start_pose(k)[:3, 3]
        assert spec.camera_box.contains(position)
        assert robot.position_is_free(position)


def test_auto_spec_is_reproducible_from_its_seed(castle):
    assert auto_spec(castle.mesh, "castle", seed=0) == castle.spec
    assert auto_spec(castle.mesh, "castle", seed=5).start_indices != castle.spec.start_indices


def test_spec_json_round_trip(castle, tmp_path):
    path = tmp_path / "castle.spec.json"
    castle.spec.save(path)
    assert SceneSpec.load(path) == castle.spec
    assert path.read_text().startswith("{\n  ")  # indented, for humans
    assert json.loads(path.read_text())["name"] == "castle"


def test_spec_rejects_unknown_fields(castle):
    data = castle.spec.model_dump(mode="json") | {"colour": "red"}
    with pytest.raises(ValueError):
        SceneSpec.model_validate(data)


def test_spec_rejects_a_start_outside_the_grid(castle):
    data = castle.spec.model_dump(mode="json") | {"start_indices": [[99, 0, 0, 0, 0]]}
    with pytest.raises(ValueError, match="outside the grid"):
        SceneSpec.model_validate(data)


# ---------------------------------------------------------------- mesh files


def test_load_mesh_converts_a_y_up_obj_to_z_up(tmp_path):
    path = tmp_path / "tall.obj"
    box((1.0, 5.0, -2.0), (1.0, 3.0, 2.0)).export(path)  # 3 m tall along the file's +Y
    mesh = load_mesh(path, up_axis="y")
    np.testing.assert_allclose(mesh.extents, [1.0, 2.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), [1.0, 2.0, 5.0], atol=1e-6)  # +Y -> +Z, +Z -> -Y


def test_load_mesh_keeps_a_z_up_glb_as_is(tmp_path):
    path = tmp_path / "box.glb"
    box((1.0, 5.0, -2.0), (1.0, 3.0, 2.0)).export(path)
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.bounds, [[0.5, 3.5, -3.0], [1.5, 6.5, -1.0]], atol=1e-6)


def test_load_mesh_flattens_a_multi_geometry_glb(tmp_path):
    path = tmp_path / "two.glb"
    trimesh.Scene([box((0, 0, 0), (1, 1, 1)), box((5, 0, 0), (1, 1, 1))]).export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 24
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -0.5, -0.5], [5.5, 0.5, 0.5]], atol=1e-6)


def test_load_mesh_of_an_empty_file_is_a_value_error(tmp_path):
    path = tmp_path / "empty.obj"
    path.write_text("")
    with pytest.raises(ValueError):
        load_mesh(path)


def test_load_mesh_of_an_unsupported_file_is_a_value_error(tmp_path):
    path = tmp_path / "notes.xyz123"
    path.write_text("not a mesh")
    with pytest.raises(ValueError):
        load_mesh(path)


def test_load_mesh_rejects_an_unknown_up_axis(tmp_path):
    path = tmp_path / "box.stl"
    box((0, 0, 0), (1, 1, 1)).export(path)
    with pytest.raises(ValueError, match="up_axis"):
        load_mesh(path, up_axis="x")


def test_an_open_quad_loads_renders_and_gets_a_spec(tmp_path):
    path = tmp_path / "plane.ply"
    quad().export(path)
    scene = load_scene(str(path))
    assert scene.name == "plane" and not scene.mesh.is_watertight
    start = scene.spec.start_pose(0)
    assert DepthSensor(scene.mesh, max_range=scene.spec.sensor_range).render(start).shape == (256, 456)


def test_load_scene_uses_a_spec_beside_the_mesh(tmp_path):
    path = tmp_path / "plane.obj"
    quad().export(path)
    custom = auto_spec(load_mesh(path), "my plane", seed=3)
    custom.save(tmp_path / "plane.spec.json")
    assert load_scene(str(path)).spec == custom


def test_load_scene_of_an_unknown_name_lists_the_builtins():
    with pytest.raises(ValueError, match="castle"):
        load_scene("atlantis")


def test_load_scene_hash_is_the_mesh_hash(castle):
    assert castle.hash == mesh_hash(castle.mesh)


# ---------------------------------------------------------------- robot

WALL = box((0.0, 0.0, 2.5), (0.4, 10.0, 5.0))  # a wall in the x = 0 plane, 0.4 m thick


def test_robot_refuses_a_segment_through_a_wall():
    assert not Robot(WALL).segment_is_free([-2.0, 0.0, 2.0], [2.0, 0.0, 2.0])


def test_robot_accepts_a_free_segment():
    assert Robot(WALL).segment_is_free([-3.0, 0.0, 2.0], [-3.0, 3.0, 4.0])


def test_robot_refuses_to_end_within_clearance_of_the_surface():
    robot = Robot(WALL, clearance=0.5)
    assert not robot.segment_is_free([-3.0, 0.0, 2.0], [-0.5, 0.0, 2.0])  # 0.3 m from the face
    assert robot.segment_is_free([-3.0, 0.0, 2.0], [-0.9, 0.0, 2.0])  # 0.7 m from the face


def test_a_point_inside_a_closed_solid_is_not_free():
    # 1 m from every face of a 2 m box: the clearance rays alone would not notice.
    assert not Robot(box((0, 0, 0), (2.0, 2.0, 2.0)), clearance=0.5).position_is_free([0.0, 0.0, 0.0])


def test_a_point_above_an_open_plane_is_free():
    assert Robot(quad(), clearance=0.5).position_is_free([0.0, 0.0, 2.0])


def test_try_move_counts_refused_moves():
    robot = Robot(WALL)
    here = np.eye(4)
    here[:3, 3] = [-2.0, 0.0, 2.0]
    there = here.copy()
    there[0, 3] = 2.0
    assert robot.try_move(here, there) is False
    assert robot.try_move(here, here) is True  # turning in place
    assert robot.refused_moves == 1 and robot.accepted_moves == 1


# ---------------------------------------------------------------- ground truth

# Two 2 m cubes pressed together along the plane x = 1, and a closed 2 m shell at y = 4 hiding a
# 0.6 m cube inside it: the contact faces and the hidden cube are surface nobody can see.
TINY_BOXES = [  # (centre, size)
    ((0.0, 0.0, 1.0), (2.0, 2.0, 2.0)),
    ((2.0, 0.0, 1.0), (2.0, 2.0, 2.0)),
    ((0.0, 4.0, 1.0), (2.0, 2.0, 2.0)),
    ((0.0, 4.0, 1.0), (0.6, 0.6, 0.6)),
]


@pytest.fixture(scope="module")
def tiny_scene() -> Scene:
    mesh = trimesh.util.concatenate([box(c, s) for c, s in TINY_BOXES])
    spec = SceneSpec(
        name="tiny", bounds=Box(min=(-2.0, -2.0, -0.5), max=(4.0, 6.0, 3.0)),
        camera_box=Box(min=(-5.0, -5.0, -1.0), max=(7.0, 9.0, 5.0)), nx=4, ny=4, nz=2,
        n_elevation=3, n_azimuth=6, start_indices=[(0, 0, 0, 1, 0)],
        coverage_epsilon=0.2, sensor_range=30.0, gt_voxel_size=0.1,
    )
    return Scene(name="tiny", mesh=mesh, spec=spec, hash=mesh_hash(mesh))


@pytest.fixture(scope="module")
def tiny_gt(tiny_scene, tmp_path_factory) -> np.ndarray:
    return visible_surface(tiny_scene, cache_dir=tmp_path_factory.mktemp("gt"), progress=False)


def distance_to_box_surfaces(points: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest face of any of the TINY_BOXES (analytic)."""
    per_box = []
    for center, size in TINY_BOXES:
        q = np.abs(points - np.asarray(center)) - np.asarray(size) / 2
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(np.max(q, axis=1), 0.0)
        per_box.append(np.abs(outside + inside))
    return np.min(per_box, axis=0)


def test_ground_truth_is_float32_points_inside_the_bounds(tiny_scene, tiny_gt):
    assert tiny_gt.dtype == np.float32 and tiny_gt.ndim == 2 and tiny_gt.shape[1] == 3
    assert len(tiny_gt) > 500
    assert np.all(tiny_scene.spec.bounds.contains(tiny_gt))


def test_ground_truth_points_lie_on_the_surface(tiny_scene, tiny_gt):
    assert np.max(distance_to_box_surfaces(tiny_gt.astype(np.float64))) < tiny_scene.spec.gt_voxel_size


def test_ground_truth_keeps_one_point_per_voxel(tiny_scene, tiny_gt):
    cells = np.floor((tiny_gt - np.asarray(tiny_scene.spec.bounds.min)) / tiny_scene.spec.gt_voxel_size)
    assert len(np.unique(cells, axis=0)) == len(tiny_gt)


def test_ground_truth_omits_faces_pressed_together(tiny_gt):
    # Interior of the contact square x = 1, |y| < 1, 0 < z < 2 (its rim borders visible faces).
    on_contact = (np.abs(tiny_gt[:, 0] - 1.0) < 0.05) & (np.abs(tiny_gt[:, 1]) < 0.8) & (np.abs(tiny_gt[:, 2] - 1.0) < 0.8)
    assert not on_contact.any()


def test_ground_truth_omits_a_surface_enclosed_by_another(tiny_gt):
    hidden = Box(min=(-0.5, 3.5, 0.5), max=(0.5, 4.5, 1.5))  # the inner cube plus a margin, inside the shell
    assert not hidden.contains(tiny_gt).any()


def test_ground_truth_sees_every_outer_face_of_the_shell(tiny_gt):
    shell_top = (np.abs(tiny_gt[:, 2] - 2.0) < 0.05) & (np.abs(tiny_gt[:, 1] - 4.0) < 1.0)
    shell_side = (np.abs(tiny_gt[:, 0] + 1.0) < 0.05) & (np.abs(tiny_gt[:, 1] - 4.0) < 1.0)
    assert shell_top.sum() > 10 and shell_side.sum() > 10


def test_ground_truth_second_call_reads_the_cache(tiny_scene, tmp_path, monkeypatch):
    first = visible_surface(tiny_scene, cache_dir=tmp_path, progress=False)
    assert len(list(tmp_path.glob("tiny-*.npy"))) == 1

    def must_not_run(*args, **kwargs):
        raise AssertionError("ground truth was recomputed instead of read from the cache")

    monkeypatch.setattr(ground_truth, "compute_visible_surface", must_not_run)
    np.testing.assert_array_equal(visible_surface(tiny_scene, cache_dir=tmp_path, progress=False), first)


def test_ground_truth_cache_key_depends_on_the_resolution(tiny_scene, tmp_path):
    visible_surface(tiny_scene, cache_dir=tmp_path, resolution_scale=0.125, progress=False)
    visible_surface(tiny_scene, cache_dir=tmp_path, resolution_scale=0.1, progress=False)
    assert len(list(tmp_path.glob("tiny-*.npy"))) == 2


def test_ground_truth_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("MAGICIAN_CACHE_DIR", str(tmp_path))
    assert default_cache_dir() == tmp_path / "ground_truth"
