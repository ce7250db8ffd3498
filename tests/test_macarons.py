"""MACARONS / Macarons++ scene folders: settings.json and a Y-up mesh, converted to a Z-up metric scene.

The expected values are computed by hand from the official rules (settings units x 10 = metres;
positions at cell centres x_min + (i + 1/2)(x_max - x_min)/pose_*; elevations -90 + 180(k + 1)/(n + 1);
azimuths 360 j / n; optical axis (cos e sin a, sin e, cos e cos a) in the Y-up world), and the
documented axis map (X, Y, Z) = (z, x, y).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from magician.simulator.scenes.macarons import MACARONS_TO_Z_UP, load_macarons_scene
from magician.simulator.scenes import load_scene

# A Y-up box, x -1..3, y 0..2 (up), z -3..3 settings units, on the ground y = 0.
BOX_CENTER_YUP, BOX_SIZE_YUP = (1.0, 1.0, 0.0), (4.0, 2.0, 6.0)

SETTINGS = {
    "scene": {"grid_l": 2, "grid_w": 1, "grid_h": 3, "cell_capacity": 1000, "cell_resolution": 0.05,
              "x_min": [-1.0, 0.0, -3.0], "x_max": [3.0, 2.0, 3.0]},
    "camera": {"pose_l": 4, "pose_w": 2, "pose_h": 5, "pose_n_theta": 3, "pose_n_azim": 8,
               "x_min": [-3.0, 0.5, -5.0], "x_max": [5.0, 4.5, 5.0],
               "start_positions": [[0, 1, 4, 1, 2], [3, 0, 0, 0, 7]], "contrast_factor": 1.2},
}


def write_folder(folder, settings=SETTINGS, meshes=("box.obj",)):
    folder.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box(extents=BOX_SIZE_YUP, transform=trimesh.transformations.translation_matrix(BOX_CENTER_YUP))
    for name in meshes:
        box.export(folder / name)
    (folder / "settings.json").write_text(json.dumps(settings, indent=2))
    return folder


@pytest.fixture
def folder(tmp_path):
    return write_folder(tmp_path / "tiny_castle")


def official_position(il: int, iw: int, ih: int, camera=SETTINGS["camera"]) -> np.ndarray:
    """Official Y-up camera position of a grid index, settings units."""
    lo, hi = np.array(camera["x_min"]), np.array(camera["x_max"])
    counts = np.array([camera["pose_l"], camera["pose_w"], camera["pose_h"]])
    return lo + (np.array([il, iw, ih]) + 0.5) * (hi - lo) / counts


def official_axis(ie: int, ia: int, n_theta: int = 3, n_azim: int = 8) -> np.ndarray:
    """Official Y-up optical axis of an orientation index."""
    e = math.radians(-90.0 + 180.0 * (ie + 1) / (n_theta + 1))
    a = math.radians(360.0 * ia / n_azim)
    return np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])


def test_bounds_and_camera_box_are_the_settings_boxes_in_z_up_metres(folder):
    spec = load_macarons_scene(folder).spec
    # (X, Y, Z) = (z, x, y) x 10
    assert spec.bounds.min == pytest.approx((-30.0, -10.0, 0.0)) and spec.bounds.max == pytest.approx((30.0, 30.0, 20.0))
    assert spec.camera_box.min == pytest.approx((-50.0, -30.0, 5.0))
    assert spec.camera_box.max == pytest.approx((50.0, 50.0, 45.0))


def test_grid_sizes_follow_the_axes(folder):
    spec = load_macarons_scene(folder).spec
    assert (spec.nx, spec.ny, spec.nz, spec.n_elevation, spec.n_azimuth) == (5, 4, 2, 3, 8)
    assert np.degrees(spec.action_space().elevations()) == pytest.approx([-45.0, 0.0, 45.0])
    assert np.degrees(spec.action_space().azimuths()) == pytest.approx(np.arange(8) * 45.0)


def test_starts_are_the_settings_starts_reindexed(folder):
    spec = load_macarons_scene(folder).spec
    assert spec.start_indices == [(4, 0, 1, 1, 2), (0, 3, 0, 0, 7)]


def test_first_start_pose_by_hand(folder):
    pose = load_macarons_scene(folder).spec.start_pose(0)
    # official index [0, 1, 4, 1, 2]: x = -3 + 0.5 * 2 = -2, y = 0.5 + 1.5 * 2 = 3.5, z = -5 + 4.5 * 2 = 4
    assert pose[:3, 3] == pytest.approx((40.0, -20.0, 35.0))
    # elevation 0, azimuth 90: official axis +x, which is our +Y
    assert pose[:3, 2] == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)


def test_every_grid_position_lands_on_the_official_one(folder):
    spec = load_macarons_scene(folder).spec
    space = spec.action_space()
    for il in range(4):
        for iw in range(2):
            for ih in range(5):
                expected = MACARONS_TO_Z_UP @ official_position(il, iw, ih) * 10.0
                assert space.position(ih, il, iw) == pytest.approx(expected)


def test_every_orientation_is_the_official_one(folder):
    space = load_macarons_scene(folder).spec.action_space()
    for ie in range(3):
        for ia in range(8):
            axis = space.pose((0, 0, 0, ie, ia))[:3, 2]
            assert axis == pytest.approx(MACARONS_TO_Z_UP @ official_axis(ie, ia), abs=1e-12)


def test_axis_map_is_a_proper_rotation_taking_y_up_to_z_up():
    assert np.linalg.det(MACARONS_TO_Z_UP) == pytest.approx(1.0)
    assert MACARONS_TO_Z_UP @ np.array([0.0, 1.0, 0.0]) == pytest.approx((0.0, 0.0, 1.0))


def test_the_mesh_is_converted_with_the_same_axes_and_scale(folder):
    mesh = load_macarons_scene(folder).mesh
    # Y-up box x -1..3, y 0..2, z -3..3  ->  X = z: -30..30, Y = x: -10..30, Z = y: 0..20
    assert mesh.bounds[0] == pytest.approx((-30.0, -10.0, 0.0)) and mesh.bounds[1] == pytest.approx((30.0, 30.0, 20.0))
    assert mesh.is_watertight and mesh.volume > 0  # a proper rotation keeps the faces facing out


def test_metric_parameters_are_the_official_constants(folder):
    spec = load_macarons_scene(folder).spec
    assert (spec.coverage_epsilon, spec.sensor_range, spec.gt_voxel_size, spec.robot_clearance) == pytest.approx((1.0, 70.0, 0.5, 0.5))


def test_a_scale_factor_in_the_settings_or_the_call_rescales_everything(tmp_path):
    folder = write_folder(tmp_path / "unit", SETTINGS | {"scene_scale_factor": 1.0})
    scene = load_macarons_scene(folder)
    assert scene.spec.bounds.max == pytest.approx((3.0, 3.0, 2.0))
    assert (scene.spec.coverage_epsilon, scene.spec.sensor_range) == pytest.approx((0.1, 7.0))
    assert scene.mesh.bounds[1] == pytest.approx((3.0, 3.0, 2.0))
    assert load_macarons_scene(folder, scale_factor=2.0).spec.bounds.max == pytest.approx((6.0, 6.0, 4.0))


def test_original_macarons_integer_camera_box_is_available(tmp_path):
    camera = SETTINGS["camera"] | {"x_min": [-3.5, 0.5, -5.0]}
    folder = write_folder(tmp_path / "trunc", SETTINGS | {"camera": camera})
    assert load_macarons_scene(folder).spec.camera_box.min == pytest.approx((-50.0, -35.0, 5.0))
    assert load_macarons_scene(folder, truncate_camera_box=True).spec.camera_box.min == pytest.approx((-50.0, -30.0, 0.0))


def test_orientation_counts_default_to_the_official_five_by_ten(tmp_path):
    camera = {k: v for k, v in SETTINGS["camera"].items() if k not in ("pose_n_theta", "pose_n_azim")}
    spec = load_macarons_scene(write_folder(tmp_path / "defaults", SETTINGS | {"camera": camera})).spec
    assert (spec.n_elevation, spec.n_azimuth) == (5, 10)
    assert np.degrees(spec.action_space().elevations()) == pytest.approx([-60.0, -30.0, 0.0, 30.0, 60.0])


def test_pose_n_elev_is_accepted_for_pose_n_theta(tmp_path):
    camera = {k: v for k, v in SETTINGS["camera"].items() if k != "pose_n_theta"} | {"pose_n_elev": 3}
    assert load_macarons_scene(write_folder(tmp_path / "elev", SETTINGS | {"camera": camera})).spec.n_elevation == 3


def test_load_scene_opens_a_macarons_folder(folder):
    scene = load_scene(str(folder))
    assert scene.name == "tiny_castle"
    assert scene.spec == load_macarons_scene(folder).spec


def test_a_missing_settings_field_is_a_clear_error(tmp_path):
    camera = {k: v for k, v in SETTINGS["camera"].items() if k != "pose_l"}
    folder = write_folder(tmp_path / "broken", SETTINGS | {"camera": camera})
    with pytest.raises(ValueError, match="pose_l"):
        load_macarons_scene(folder)


def test_a_start_outside_the_pose_grid_is_a_clear_error(tmp_path):
    camera = SETTINGS["camera"] | {"start_positions": [[4, 0, 0, 0, 0]]}
    with pytest.raises(ValueError, match=r"start_positions\[0\]"):
        load_macarons_scene(write_folder(tmp_path / "outside", SETTINGS | {"camera": camera}))


def test_a_folder_without_a_mesh_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no mesh"):
        load_macarons_scene(write_folder(tmp_path / "empty", meshes=()))


def test_a_folder_with_two_meshes_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="several"):
        load_macarons_scene(write_folder(tmp_path / "two", meshes=("a.obj", "b.obj")))


def test_a_folder_without_settings_is_not_a_macarons_scene(tmp_path):
    with pytest.raises(ValueError, match="settings.json"):
        load_macarons_scene(tmp_path)
