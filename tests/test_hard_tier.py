"""The hard tier (``magician-bench --suite hard``): large outdoor compounds and drone interiors that
build deterministically, have the features they claim (checked on the geometry by ray casts and
the exact inside test), specs whose starts are free and inside the grid, and a built-in scene
exported as a non-watertight mesh file and loaded back the way a user's ``--scene FILE`` is."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from magician.simulator.bench.cli import build_parser
from magician.simulator.bench.config import COMPOUND_SCENES, DRONE_INTERIOR_SCENES, INDOOR_SCENES, SUITES
from magician.simulator.robot import Robot
from magician.simulator.scenes import PROCEDURAL_SCENES, load_mesh, load_scene, mesh_hash
from magician.simulator.scenes.library import OPEN_PREFIX, export_open_scene, open_mesh
from magician.simulator.scenes.procedural_compound import FEATURE_KINDS
from magician.simulator.scenes.procedural_hall import INTERIOR_KINDS
from magician.simulator.scenes.spec import auto_spec
from magician.simulator.sensor import RayCaster

NEW = COMPOUND_SCENES + DRONE_INTERIOR_SCENES
HASHES = {  # seed 0: a change here changes every result recorded on the scene
    "compound_courtyard": "1529fa60072d4030",
    "compound_arcade": "2322ad8c02cc9069",
    "compound_village": "431c519c65c16cba",
    "hall": "d0cefcadb18a3eec",
    "church": "83e83411ebb4d0b3",
}
AXES = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
UP, DOWN = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
NARROW = 5.0  # metres: widest lane that counts as a narrow passage
REACH = 4.0  # metres an arcade point's view out through its arch must stay clear


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """Open scenes are written under a temporary cache folder."""
    monkeypatch.setenv("MAGICIAN_CACHE_DIR", str(tmp_path))
    return tmp_path


@lru_cache(maxsize=None)
def scene(name: str, seed: int = 0):
    return PROCEDURAL_SCENES[name](seed)


@lru_cache(maxsize=None)
def caster(name: str, seed: int = 0) -> RayCaster:
    return RayCaster(scene(name, seed).mesh)


@lru_cache(maxsize=None)
def loaded(name: str):
    return load_scene(name)


def cast(name: str, seed: int, points, direction, max_t=None) -> np.ndarray:
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    return caster(name, seed).cast(points, np.tile(direction, (len(points), 1)), max_t=max_t)[0]


def free(name: str, seed: int, points) -> np.ndarray:
    return ~scene(name, seed).contains(np.atleast_2d(points))


# ---------------------------------------------------------------- every new scene


@pytest.mark.parametrize("name", NEW)
def test_the_same_seed_gives_the_same_mesh_and_another_seed_another(name):
    assert mesh_hash(PROCEDURAL_SCENES[name](0).mesh) == mesh_hash(scene(name).mesh)
    assert mesh_hash(scene(name, 1).mesh) != mesh_hash(scene(name).mesh)
    assert mesh_hash(scene(name).mesh) == HASHES[name]


@pytest.mark.parametrize("name", NEW)
def test_the_scene_stands_on_ground_at_z_zero(name):
    lo = scene(name).mesh.bounds[0]
    corner = np.array([[lo[0] + 1.0, lo[1] + 1.0, -0.01], [lo[0] + 1.0, lo[1] + 1.0, 0.01]])
    np.testing.assert_array_equal(scene(name).contains(corner), [True, False])


# ---------------------------------------------------------------- compounds


@pytest.mark.parametrize("name", COMPOUND_SCENES)
def test_a_compound_is_at_least_100_m_across_without_its_ground(name):
    structure = [part for part in scene(name).parts if part.label != "ground"]
    lo = np.min([p.bounds[0] for p in structure], axis=0)
    hi = np.max([p.bounds[1] for p in structure], axis=0)
    assert np.all(hi[:2] - lo[:2] >= 100.0), hi - lo
    assert scene(name).kind == "outdoor" and scene(name).robot == "drone"


def check_courtyards(name: str, seed: int, points: list) -> None:
    """Free, open to the sky, and closed by the scene in all four horizontal axis directions."""
    points = np.array(points)
    assert free(name, seed, points).all()
    assert np.isinf(cast(name, seed, points, UP)).all()
    for direction in AXES:
        assert np.isfinite(cast(name, seed, points, direction)).all(), direction


def check_overhangs(name: str, seed: int, points: list) -> None:
    """Free, and something above."""
    points = np.array(points)
    assert free(name, seed, points).all()
    assert np.isfinite(cast(name, seed, points, UP)).all()


def check_arcades(name: str, seed: int, entries: list) -> None:
    """A covered walk: free, a roof above, a wall behind and a clear view out through an arch."""
    for point, out in entries:
        assert free(name, seed, point).all()
        assert np.isfinite(cast(name, seed, point, UP)).all()
        assert np.isfinite(cast(name, seed, point, -out, max_t=REACH)).all(), point
        assert np.isinf(cast(name, seed, point, out, max_t=REACH)).all(), point


def check_passages(name: str, seed: int, entries: list) -> None:
    """Narrow lanes: free along the centre line, walls on both sides within half the width (of
    three rays 10 cm apart the nearest hit: one may slip through the crack between two houses)."""
    for a, b, width in entries:
        length = float(np.linalg.norm(b - a))
        assert width <= NARROW and length >= 2.0 * width
        along = (b - a) / length
        points = a + np.linspace(0.0, 1.0, 9)[:, None] * (b - a)
        across = np.array([-along[1], along[0], 0.0])
        assert free(name, seed, points).all()
        for direction in (across, -across):
            nearest = np.min([cast(name, seed, points + shift * along, direction) for shift in (-0.1, 0.0, 0.1)], axis=0)
            assert np.all(nearest <= width / 2.0 + 0.05), (a, b)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", COMPOUND_SCENES)
def test_a_compound_has_courtyards_overhangs_arcades_and_narrow_passages(name, seed):
    features = scene(name, seed).features
    assert all(len(features[kind]) >= 1 for kind in FEATURE_KINDS), {k: len(v) for k, v in features.items()}
    check_courtyards(name, seed, features["courtyard"])
    check_overhangs(name, seed, features["overhang"])
    check_arcades(name, seed, features["arcade"])
    check_passages(name, seed, features["passage"])


# ---------------------------------------------------------------- drone interiors


def enclosed(name: str, points: np.ndarray) -> np.ndarray:
    """[N] bool: the scene is hit in all four horizontal axis directions and straight up."""
    hits = [np.isfinite(cast(name, 0, points, d)) for d in (*AXES, UP)]
    return np.all(hits, axis=0)


@pytest.mark.parametrize("name", DRONE_INTERIOR_SCENES)
def test_an_interior_is_a_closed_indoor_drone_scene_with_its_flight_box_inside(name):
    parts_scene = scene(name)
    assert (parts_scene.kind, parts_scene.robot) == ("indoor", "drone")
    lo, hi = (np.asarray(c) for c in parts_scene.flight_box)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    assert enclosed(name, corners).all()
    assert 0.0 < lo[2] and hi[2] < parts_scene.ceiling_z
    assert parts_scene.mesh.metadata["flight_box"] == [list(lo), list(hi)]


@pytest.mark.parametrize("name", DRONE_INTERIOR_SCENES)
def test_an_interior_has_overhangs_and_upper_floors(name):
    features = scene(name).features
    assert set(features) == set(INTERIOR_KINDS)
    assert features["overhang"] and features["gallery"]
    check_overhangs(name, 0, features["overhang"])
    galleries = np.array(features["gallery"])
    assert free(name, 0, galleries).all()
    below = cast(name, 0, galleries, DOWN)
    assert np.all(below < 2.0) and np.all(galleries[:, 2] - below > 2.0)  # an upper floor, not the ground
    check_arcades(name, 0, features["arcade"])


def test_the_church_has_an_arcade_between_nave_and_aisles():
    assert len(scene("church").features["arcade"]) >= 2


@pytest.mark.parametrize("name", DRONE_INTERIOR_SCENES)
def test_an_interior_spec_puts_the_grid_and_every_start_inside_the_building(name):
    spec = loaded(name).spec
    lo, hi = (np.asarray(c) for c in scene(name).flight_box)
    assert np.allclose(spec.camera_box.min, lo) and np.allclose(spec.camera_box.max, hi)
    centres = np.array([spec.start_pose(k)[:3, 3] for k in range(spec.n_starts)])
    assert enclosed(name, centres).all()
    assert spec.sensor_range == scene(name).sensor_range < max(spec.bounds.extent[:2])


@pytest.mark.parametrize("name", COMPOUND_SCENES)
def test_a_compound_is_flown_over_on_a_fine_grid_with_a_short_range_sensor(name):
    spec = loaded(name).spec
    assert np.all(spec.action_space().step[:2] <= 8.5) and spec.sensor_range < 0.5 * max(spec.bounds.extent[:2])
    assert spec.camera_box.min[2] > 0.0 and spec.camera_box.contains(np.array([[0.0, 0.0, 10.0]])).all()


# ---------------------------------------------------------------- specs of every new scene


@pytest.mark.parametrize("name", NEW)
def test_starts_are_distinct_collision_free_and_inside_the_grid(name):
    spec = loaded(name).spec
    assert spec.n_starts == 5 and spec.robot == "drone"
    centres = np.array([spec.start_pose(k)[:3, 3] for k in range(spec.n_starts)])
    assert len({tuple(index[:3]) for index in spec.start_indices}) == 5
    assert spec.camera_box.contains(centres).all()
    assert Robot(loaded(name).mesh, clearance=spec.robot_clearance).positions_are_free(centres).all()
    assert free(name, 0, centres).all()


@pytest.mark.parametrize("name", NEW + (OPEN_PREFIX + "compound_village",))
def test_no_grid_position_inside_a_building_passes_for_free(name, cache):
    """The ground truth renders from every position the drone's safety layer calls free: one
    inside a house would add surfaces no flight can see (see ``procedural_compound.GAP``)."""
    target = load_scene(name) if name.startswith(OPEN_PREFIX) else loaded(name)
    spec = target.spec
    positions = spec.action_space().positions().reshape(-1, 3)
    called_free = Robot(target.mesh, clearance=spec.robot_clearance).positions_are_free(positions)
    inside = scene(name.removeprefix(OPEN_PREFIX)).contains(positions)
    assert not np.any(called_free & inside), positions[called_free & inside]


# ---------------------------------------------------------------- the mesh-file scene


def test_the_open_export_drops_only_faces_under_the_ground_and_is_not_watertight():
    mesh = scene("compound_village").mesh
    opened = open_mesh(mesh)
    assert mesh.is_watertight and not opened.is_watertight
    kept = {tuple(face) for face in opened.faces.tolist()}
    dropped = np.array([k for k, face in enumerate(mesh.faces.tolist()) if tuple(face) not in kept])
    assert 0 < len(dropped) < 0.2 * len(mesh.faces)
    assert np.all(mesh.face_normals[dropped, 2] < -0.99) and np.all(mesh.triangles_center[dropped, 2] <= 1e-6)


def test_an_open_scene_is_written_once_and_loaded_through_the_user_s_file_path(cache):
    path = export_open_scene("compound_village", seed=0)
    assert path.suffix == ".obj" and path.is_relative_to(cache)
    stamp = path.stat().st_mtime_ns
    assert export_open_scene("compound_village", seed=0) == path and path.stat().st_mtime_ns == stamp
    by_name = load_scene(OPEN_PREFIX + "compound_village")
    by_file = load_scene(str(path))  # what `magician-sim --scene FILE` and `magician-bench --scenes FILE` do
    assert not by_file.mesh.is_watertight
    assert (by_name.name, by_name.hash) == (by_file.name, by_file.hash) == ("compound_village_open", mesh_hash(load_mesh(path)))
    assert by_name.spec == by_file.spec == auto_spec(load_mesh(path), "compound_village_open", seed=0)


def test_an_open_scene_of_an_unknown_name_is_a_value_error(cache):
    with pytest.raises(ValueError, match="not a built-in scene"):
        load_scene(OPEN_PREFIX + "atlantis")


def test_a_stale_open_file_is_replaced(cache):
    path = export_open_scene("compound_village", seed=1)
    path.write_text("# stale\n")
    assert export_open_scene("compound_village", seed=1) == path
    assert len(load_mesh(path).faces) == len(open_mesh(scene("compound_village", 1).mesh).faces)


# ---------------------------------------------------------------- the suite


def test_the_hard_suite_has_three_compounds_two_drone_interiors_the_floors_and_an_open_mesh():
    suite = SUITES["hard"]
    bare = [name.removeprefix(OPEN_PREFIX) for name in suite.scenes]
    assert set(COMPOUND_SCENES) | set(DRONE_INTERIOR_SCENES) <= set(bare)
    assert any(name.startswith("indoor_") for name in bare)
    assert any(name.startswith(OPEN_PREFIX) for name in suite.scenes)
    assert suite.starts == 3 and suite.steps == 100
    assert set(DRONE_INTERIOR_SCENES) <= set(INDOOR_SCENES)


def test_the_hard_suite_is_in_the_bench_s_help():
    text = " ".join(build_parser().format_help().split())
    assert "--suite {default,hard,quick}" in text
    described = text.split("suites:")[1].split("sweep parameters")[0]
    assert "hard:" in described and all(name in described for name in SUITES["hard"].scenes)
