"""Procedural scenes: deterministic from the seed, closed parts, an exact inside test, metric sizes,
and indoor floors whose every room can be reached."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from magician.simulator.scenes.procedural import PartsScene, mesh_part, ring
from magician.simulator.scenes.procedural_indoor import LEVELS, indoor_floor
from magician.simulator.scenes import BUILTIN_SCENES, PROCEDURAL_SCENES, castle_scene, load_scene, mesh_hash

NAMES = sorted(PROCEDURAL_SCENES)
NEW_NAMES = [name for name in NAMES if name != "castle"]
INDOOR = [name for name in NAMES if name.startswith("indoor_")]
OUTDOOR = [name for name in NAMES if name not in INDOOR]
DRONE_INTERIORS = ["hall", "church"]  # indoor, explored by a drone: their own tests are in tests/test_hard_tier.py
OUTDOOR = [name for name in OUTDOOR if name not in DRONE_INTERIORS]

# (min, max) of the horizontal extents and of the height, metres, ground or floor slab included
SIZES = {
    "castle": ((35.0, 70.0), (15.0, 30.0)),
    "fortress": ((50.0, 100.0), (20.0, 40.0)),
    "cathedral": ((50.0, 110.0), (30.0, 60.0)),
    "bridge": ((35.0, 110.0), (15.0, 35.0)),
    "lattice_tower": ((25.0, 60.0), (45.0, 80.0)),
    "amphitheatre": ((70.0, 130.0), (18.0, 40.0)),
    "statue": ((20.0, 50.0), (20.0, 45.0)),
    **{name: ((8.0, 50.0), (2.8, 3.7)) for name in INDOOR},
}
SIZES.update({  # the hard tier: compounds over 100 m across, halls tens of metres inside
    **{name: ((110.0, 140.0), (15.0, 50.0)) for name in ("compound_courtyard", "compound_arcade", "compound_village")},
    "hall": ((35.0, 80.0), (18.0, 30.0)),
    "church": ((28.0, 75.0), (20.0, 35.0)),
})
MAX_TRIANGLES = 20_000
ROBOT_RADIUS = 0.25  # metres: the planar robot's footprint in the reachability test


@lru_cache(maxsize=None)
def scene(name: str, seed: int = 0) -> PartsScene:
    return PROCEDURAL_SCENES[name](seed)


def ray_parity(mesh: trimesh.Trimesh, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """[N] bool: an odd number of surface crossings along a random ray, by majority over three rays
    (a ray grazing an edge may count a crossing twice). Uses trimesh's exact float64 triangle test,
    which reports every hit in one pass, rather than Embree, which re-casts from each hit and
    would skip a second face at the same distance."""
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    votes = np.zeros(len(points), dtype=int)
    for _ in range(3):
        direction = rng.normal(size=3)
        directions = np.tile(direction / np.linalg.norm(direction), (len(points), 1))
        _, index_ray = intersector.intersects_id(points, directions, multiple_hits=True)
        votes += np.bincount(index_ray, minlength=len(points)) % 2
    return votes >= 2


def sample_around_parts(parts_scene: PartsScene, rng: np.random.Generator, n_parts: int = 60, per_part: int = 6):
    """Points in and around the bounding boxes of up to ``n_parts`` random parts (padded by 10 %):
    uniform points in a whole scene's box would almost all be empty air."""
    chosen = rng.choice(len(parts_scene.parts), size=min(n_parts, len(parts_scene.parts)), replace=False)
    points = []
    for k in chosen:
        lo, hi = parts_scene.parts[k].bounds
        pad = 0.1 * (hi - lo) + 0.05
        points.append(rng.uniform(lo - pad, hi + pad, size=(per_part, 3)))
    return np.vstack(points)


# ---------------------------------------------------------------- every scene


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_gives_the_same_mesh(name):
    assert mesh_hash(PROCEDURAL_SCENES[name](0).mesh) == mesh_hash(scene(name).mesh)


@pytest.mark.parametrize("name", NAMES)
def test_another_seed_gives_another_mesh(name):
    assert mesh_hash(scene(name, 1).mesh) != mesh_hash(scene(name).mesh)


@pytest.mark.parametrize("name", NAMES)
def test_every_part_is_a_closed_solid_with_outward_normals(name):
    for part in scene(name).parts:
        assert part.mesh.is_watertight and part.mesh.is_winding_consistent, part.label
        assert part.mesh.volume > 0.0, part.label


@pytest.mark.parametrize("name", NAMES)
def test_each_part_inside_test_agrees_with_ray_parity(name):
    rng = np.random.default_rng(1)
    parts_scene = scene(name)
    for k in rng.choice(len(parts_scene.parts), size=min(40, len(parts_scene.parts)), replace=False):
        part = parts_scene.parts[k]
        lo, hi = part.bounds
        points = rng.uniform(lo - 0.1 * (hi - lo) - 0.05, hi + 0.1 * (hi - lo) + 0.05, size=(12, 3))
        np.testing.assert_array_equal(part.contains(points), ray_parity(part.mesh, points, rng), err_msg=part.label)


@pytest.mark.parametrize("name", NAMES)
def test_scene_inside_test_is_the_union_of_ray_parity_over_parts(name):
    rng = np.random.default_rng(2)
    parts_scene = scene(name)
    points = sample_around_parts(parts_scene, rng)
    expected = np.zeros(len(points), dtype=bool)
    for part in parts_scene.parts:
        lo, hi = part.bounds
        near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1) & ~expected)
        if len(near):
            expected[near] = ray_parity(part.mesh, points[near], rng)
    inside = parts_scene.contains(points)
    np.testing.assert_array_equal(inside, expected)
    assert 0.1 < inside.mean() < 0.9  # the sample tests both answers


@pytest.mark.parametrize("name", NAMES)
def test_size_is_metric_and_the_triangle_count_modest(name):
    (lo_xy, hi_xy), (lo_z, hi_z) = SIZES[name]
    mesh = scene(name).mesh
    assert np.all((lo_xy <= mesh.extents[:2]) & (mesh.extents[:2] <= hi_xy)), mesh.extents
    assert lo_z <= mesh.extents[2] <= hi_z, mesh.extents
    assert len(mesh.faces) <= MAX_TRIANGLES


@pytest.mark.parametrize("name", NEW_NAMES)
def test_builtin_scene_is_the_parts_mesh(name):
    mesh = BUILTIN_SCENES[name](0)
    assert mesh_hash(mesh) == mesh_hash(scene(name).mesh)
    assert mesh.metadata["name"] == name and mesh.metadata["kind"] == scene(name).kind


@pytest.mark.parametrize("name", NEW_NAMES)
def test_load_scene_builds_it_with_five_starts(name):
    loaded = load_scene(name)
    assert loaded.hash == mesh_hash(scene(name).mesh)
    assert loaded.spec.n_starts == 5
    assert loaded.spec.robot == ("planar" if name in INDOOR else "drone")


def test_castle_parts_keep_the_benchmark_castle_hash():
    assert mesh_hash(scene("castle").mesh) == mesh_hash(castle_scene(0)) == "7be4f60d0408462c"


def test_a_part_without_a_convex_decomposition_falls_back_to_trimesh_and_matches_parity():
    rng = np.random.default_rng(3)
    part = mesh_part(ring((0.0, 0.0), (3.0, 2.0), (5.0, 4.0), 0.0, 2.0, 0.3, 4.0, 12).mesh)
    assert part.pieces is None  # a ring segment is not convex
    points = rng.uniform(part.bounds[0] - 0.5, part.bounds[1] + 0.5, size=(300, 3))
    np.testing.assert_array_equal(part.contains(points), ray_parity(part.mesh, points, rng))


# ---------------------------------------------------------------- outdoor


@pytest.mark.parametrize("name", OUTDOOR)
def test_outdoor_scene_is_for_a_drone_and_stands_on_ground_at_z_zero(name):
    parts_scene = scene(name)
    assert (parts_scene.kind, parts_scene.robot) == ("outdoor", "drone")
    lo = parts_scene.mesh.bounds[0]
    corner = np.array([[lo[0] + 1.0, lo[1] + 1.0, -0.01], [lo[0] + 1.0, lo[1] + 1.0, 0.01]])
    np.testing.assert_array_equal(parts_scene.contains(corner), [True, False])


# ---------------------------------------------------------------- indoor


@pytest.mark.parametrize("name", INDOOR)
def test_indoor_scene_is_for_a_planar_robot_between_floor_and_ceiling(name):
    parts_scene = scene(name)
    assert (parts_scene.kind, parts_scene.robot) == ("indoor", "planar")
    assert parts_scene.floor_z == 0.0
    assert parts_scene.floor_z < parts_scene.camera_height < parts_scene.ceiling_z
    assert 2.7 <= parts_scene.ceiling_z <= 3.3
    metadata = parts_scene.mesh.metadata
    assert (metadata["floor_z"], metadata["ceiling_z"], metadata["camera_height"]) == (
        parts_scene.floor_z, parts_scene.ceiling_z, parts_scene.camera_height)


@pytest.mark.parametrize("level", list(LEVELS))
def test_indoor_door_graph_connects_every_room(level):
    for seed in range(5):
        assert indoor_floor(seed, level).plan.is_connected()


@pytest.mark.parametrize("name", INDOOR)
def test_every_door_is_an_open_gap_through_its_wall(name):
    parts_scene = scene(name)
    for door in parts_scene.plan.doors:
        x, y = door.center
        across = np.linspace(-0.3, 0.3, 7)
        line = [(x, y + d, z) if door.axis == "x" else (x + d, y, z) for d in across for z in (0.3, 1.4, 2.0)]
        assert not parts_scene.contains(np.array(line)).any()


def free_floor_grid(parts_scene: PartsScene, spacing: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells (``spacing`` metres) where a robot of ``ROBOT_RADIUS`` fits: free of solid at the
    heights of its body, eroded by its radius. Returns the mask [X, Y] and the cell centres."""
    outline = parts_scene.plan.outline
    xs = np.arange(outline.x0 + spacing / 2, outline.x1, spacing)
    ys = np.arange(outline.y0 + spacing / 2, outline.y1, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    free = np.ones(gx.shape, dtype=bool)
    for z in (0.3, 0.74, parts_scene.camera_height):  # legs and crates, table tops, shelves and pillars
        points = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
        free &= ~parts_scene.contains(points).reshape(gx.shape)
    radius = int(np.ceil(ROBOT_RADIUS / spacing))
    disk = np.hypot(*np.mgrid[-radius:radius + 1, -radius:radius + 1]) <= radius
    return ndimage.binary_erosion(free, structure=disk), xs, ys


@pytest.mark.parametrize("name", INDOOR)
def test_every_room_is_reachable_through_free_floor(name):
    parts_scene = scene(name)
    free, xs, ys = free_floor_grid(parts_scene)
    labels, _ = ndimage.label(free)
    component_of_cell = []
    for cell in parts_scene.plan.cells:
        ix = (xs > cell.x0) & (xs < cell.x1)
        iy = (ys > cell.y0) & (ys < cell.y1)
        found = np.unique(labels[np.ix_(ix, iy)])
        component_of_cell.append(set(found[found > 0]))
    shared = set.intersection(*component_of_cell)
    assert shared, "some room cannot be reached from the others by a robot of 0.25 m radius"


def test_higher_levels_have_more_rooms_corridor_and_clutter():
    def totals(level: str) -> np.ndarray:
        plans = [indoor_floor(seed, level).plan for seed in range(3)]
        return np.array([
            [len(p.rooms), sum(max(c.size) for c, k in zip(p.cells, p.corridor) if k), len(p.furniture) + len(p.pillars)]
            for p in plans
        ]).mean(axis=0)

    levels = [totals(level) for level in ("simple", "normal", "hard", "insane")]
    for lower, higher in zip(levels, levels[1:]):
        assert np.all(higher > lower), (lower, higher)


def test_an_unknown_level_is_a_value_error():
    with pytest.raises(ValueError, match="level"):
        indoor_floor(0, "nightmare")
