"""Scenes: built-in procedural meshes, mesh files, and the :class:`Scene` bundle (DESIGN §8).

All meshes are in world metres with Z up. Procedural scenes are deterministic functions of a seed.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import trimesh

from .procedural import PartsScene, parts_of_mesh
from .procedural_indoor import indoor_floor
from .procedural_outdoor import amphitheatre, bridge, cathedral, fortress, lattice_tower, statue
from .scene_spec import SceneSpec, auto_spec

# ---------------------------------------------------------------- primitives


def _box(center: tuple[float, float, float], size: tuple[float, float, float]) -> trimesh.Trimesh:
    """Axis-aligned box, ``size`` (x, y, z) metres, centred at ``center``."""
    return trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(center))


def _cylinder(x: float, y: float, z0: float, radius: float, height: float, sections: int = 24) -> trimesh.Trimesh:
    """Vertical cylinder standing on z = ``z0``."""
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    return mesh.apply_translation([x, y, z0 + height / 2.0])


def _cone(x: float, y: float, z0: float, radius: float, height: float, sections: int = 24) -> trimesh.Trimesh:
    """Vertical cone with its base on z = ``z0`` (trimesh's cone already has its base at z = 0)."""
    return trimesh.creation.cone(radius=radius, height=height, sections=sections).apply_translation([x, y, z0])


def _merlons(start: np.ndarray, end: np.ndarray, z_top: float, thickness: float, size: float = 1.0) -> list[trimesh.Trimesh]:
    """Battlements: blocks of ``size`` metres every ``2 * size`` along the wall top from ``start`` to ``end`` (xy)."""
    length = float(np.linalg.norm(end - start))
    along = (end - start) / length
    count = int(length // (2 * size))
    boxes = []
    for i in range(count):
        c = start + along * (size * (2 * i + 1) + (length - 2 * size * count) / 2)
        extent = (size, thickness, size * 1.2) if abs(along[0]) > 0.5 else (thickness, size, size * 1.2)
        boxes.append(_box((c[0], c[1], z_top + size * 0.6), extent))
    return boxes


def _tower(x: float, y: float, radius: float, height: float, roof_height: float) -> list[trimesh.Trimesh]:
    """Round tower with a conical roof overhanging its wall a little."""
    return [_cylinder(x, y, 0.0, radius, height), _cone(x, y, height, radius * 1.15, roof_height)]


# ---------------------------------------------------------------- built-in scenes


def castle_scene(seed: int = 0) -> trimesh.Trimesh:
    """A castle on a ground slab: ~40 x 40 m of curtain walls with battlements around a courtyard,
    a gate (a tunnel through the south wall between two gate towers), four round corner towers with
    conical roofs (~20 m to the tip) and a tall keep with a turret. Concave and self-occluding.

    The ground's top face is z = 0. ``seed`` jitters the proportions by up to ~10 %; the same seed
    always gives the same mesh. About 2.3k triangles.
    """
    rng = np.random.default_rng(seed)

    def jitter(value: float, rel: float = 0.1) -> float:
        return float(value * rng.uniform(1.0 - rel, 1.0 + rel))

    half = jitter(18.0)  # curtain-wall centre line: a square of side 2 * half
    wall_t, wall_h = 2.0, jitter(10.0)
    gate_w, gate_h = jitter(5.0), jitter(6.0)
    tower_r, tower_h, roof_h = jitter(3.5), jitter(15.0), jitter(6.0)
    margin = jitter(4.0)  # ground around the walls
    parts: list[trimesh.Trimesh] = []

    # Ground slab, 0.5 m thick, top at z = 0.
    ground = 2 * (half + tower_r + margin)
    parts.append(_box((0.0, 0.0, -0.25), (ground, ground, 0.5)))

    # Curtain walls; the south one (y = -half) is split around the gate and bridged by a lintel.
    side = 2 * half
    parts.append(_box((0.0, half, wall_h / 2), (side, wall_t, wall_h)))  # north
    parts.append(_box((half, 0.0, wall_h / 2), (wall_t, side, wall_h)))  # east
    parts.append(_box((-half, 0.0, wall_h / 2), (wall_t, side, wall_h)))  # west
    seg = half - gate_w / 2
    for sign in (-1.0, 1.0):
        parts.append(_box((sign * (gate_w / 2 + seg / 2), -half, wall_h / 2), (seg, wall_t, wall_h)))
    parts.append(_box((0.0, -half, (gate_h + wall_h) / 2), (gate_w, wall_t, wall_h - gate_h)))

    corners = [np.array(c, dtype=float) for c in ((-half, -half), (half, -half), (half, half), (-half, half))]
    for a, b in zip(corners, corners[1:] + corners[:1]):
        parts += _merlons(a, b, wall_h, wall_t)

    # Corner towers and two smaller gate towers.
    for cx, cy in corners:
        parts += _tower(cx, cy, tower_r, tower_h, roof_h)
    for sign in (-1.0, 1.0):
        parts += _tower(sign * (gate_w / 2 + 1.8), -half - 1.0, 1.8, wall_h + 3.0, 3.0)

    # Keep: a tall block north of the courtyard centre, with battlements and a corner turret.
    kx, ky = jitter(12.0), jitter(10.0)
    kh = jitter(16.0)
    kc = np.array([0.0, half - wall_t / 2 - ky / 2 - jitter(3.0)])
    parts.append(_box((kc[0], kc[1], kh / 2), (kx, ky, kh)))
    keep_corners = [kc + np.array(o) * [kx / 2, ky / 2] for o in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    for a, b in zip(keep_corners, keep_corners[1:] + keep_corners[:1]):
        parts += _merlons(a, b, kh, 1.0, size=0.8)
    tx, ty = keep_corners[1]
    parts += _tower(tx, ty, 1.6, kh + 2.0, 3.5)

    mesh = trimesh.util.concatenate(parts)
    mesh.metadata["name"] = "castle"
    return mesh


def castle_parts(seed: int = 0) -> PartsScene:
    """The castle as its watertight parts (same mesh, same hash), for an exact inside test."""
    return parts_of_mesh(castle_scene(seed), "castle")


def _indoor(level: str) -> Callable[[int], PartsScene]:
    def make(seed: int = 0) -> PartsScene:
        return indoor_floor(seed, level=level)

    make.__name__, make.__doc__ = f"indoor_{level}", indoor_floor.__doc__
    return make


PROCEDURAL_SCENES: dict[str, Callable[[int], PartsScene]] = {
    "castle": castle_parts,
    "fortress": fortress,
    "cathedral": cathedral,
    "bridge": bridge,
    "lattice_tower": lattice_tower,
    "amphitheatre": amphitheatre,
    "statue": statue,
    **{f"indoor_{level}": _indoor(level) for level in ("simple", "normal", "hard", "insane")},
}
"""Procedural scenes by name as unions of watertight parts: ``PROCEDURAL_SCENES[name](seed)``
gives a :class:`~.procedural.PartsScene` (its ``.mesh``, an exact ``.contains``, indoor or outdoor)."""


def _mesh_of(make: Callable[[int], PartsScene]) -> Callable[[int], trimesh.Trimesh]:
    def build(seed: int = 0) -> trimesh.Trimesh:
        return make(seed).mesh

    build.__name__, build.__doc__ = make.__name__, make.__doc__
    return build


BUILTIN_SCENES: dict[str, Callable[[int], trimesh.Trimesh]] = {"castle": castle_scene} | {
    name: _mesh_of(make) for name, make in PROCEDURAL_SCENES.items() if name != "castle"
}
"""Procedural scenes by name: ``BUILTIN_SCENES[name](seed) -> mesh``. Indoor meshes say so in
``mesh.metadata`` (``kind``, ``robot``, ``floor_z``, ``ceiling_z``, ``camera_height``)."""


# ---------------------------------------------------------------- mesh files

_Y_UP_TO_Z_UP = trimesh.transformations.rotation_matrix(math.pi / 2, [1.0, 0.0, 0.0])
"""+90 degrees about +X: maps +Y to +Z (and +Z to -Y)."""


def load_mesh(path: str | Path, up_axis: str = "z") -> trimesh.Trimesh:
    """Load an OBJ/GLB/GLTF/PLY/STL (anything trimesh reads) as one triangle mesh in metres, Z up.

    Multi-geometry files (GLB, multi-object OBJ) are flattened with their scene transforms.
    ``up_axis="y"`` converts a Y-up file (glTF's convention) by a +90 degree rotation about X.
    Open (non-watertight) meshes are fine. Raises ``ValueError`` for missing, unreadable or
    empty files and for an unknown ``up_axis``.
    """
    up_axis = up_axis.lower()
    if up_axis not in ("y", "z"):
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unknown or corrupt files
        raise ValueError(f"cannot load mesh {path}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path} holds no triangles (empty, point cloud or unsupported content)")
    mesh = trimesh.Trimesh(vertices=np.asarray(loaded.vertices), faces=np.asarray(loaded.faces), process=True)
    if len(mesh.faces) == 0:
        raise ValueError(f"{path} holds only degenerate triangles")
    if up_axis == "y":
        mesh.apply_transform(_Y_UP_TO_Z_UP)
    return mesh


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """Content hash of a mesh (first 16 hex digits of sha256 over float32 vertices and int64 faces).

    Stable across runs and machines (explicit little-endian dtypes); float32 makes it insensitive
    to last-bit float64 noise.
    """
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------- scenes


@dataclass
class Scene:
    """A mesh to explore, its spec (bounds, camera grid, start poses, metric parameters) and hash."""

    name: str
    mesh: trimesh.Trimesh
    spec: SceneSpec
    hash: str


def _spec_beside(path: Path) -> Optional[Path]:
    """``foo.spec.json`` next to ``foo.obj``, if it exists."""
    candidate = path.with_name(path.stem + ".spec.json")
    return candidate if candidate.is_file() else None


def load_scene(name_or_path: str, up_axis: str = "z", seed: int = 0, spec_path: Optional[str] = None) -> Scene:
    """A built-in scene by name (generated from ``seed``), a mesh file by path, or a MACARONS /
    Macarons++ scene folder (a folder with a mesh and ``settings.json``; see
    :mod:`magician.simulator.macarons`; always Y-up, so ``up_axis`` does not apply to it).

    The spec comes from ``spec_path`` if given, else from ``<mesh stem>.spec.json`` beside a mesh
    file (or from a folder's ``settings.json``), else it is generated by :func:`auto_spec` (with
    the same ``seed``); a mesh whose ``metadata["robot"]`` is ``"planar"`` (the indoor floors) gets
    a planar-robot spec at its ``metadata["camera_height"]``, any other a drone spec.
    """
    from .macarons import is_macarons_folder, load_macarons_scene

    if name_or_path not in BUILTIN_SCENES and is_macarons_folder(name_or_path):
        scene = load_macarons_scene(name_or_path)
        if spec_path is not None:
            scene.spec = SceneSpec.load(spec_path)
        return scene
    if name_or_path in BUILTIN_SCENES:
        name = name_or_path
        mesh = BUILTIN_SCENES[name](seed)
        found_spec = None
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ValueError(
                f"{name_or_path!r} is neither a built-in scene ({', '.join(sorted(BUILTIN_SCENES))}) "
                "nor an existing mesh file nor a MACARONS scene folder (with settings.json)"
            )
        name = path.stem
        mesh = load_mesh(path, up_axis=up_axis)
        found_spec = _spec_beside(path)
    if spec_path is not None:
        spec = SceneSpec.load(spec_path)
    elif found_spec is not None:
        spec = SceneSpec.load(found_spec)
    elif mesh.metadata.get("robot") == "planar":
        # Indoor procedural floors are explored by the wheeled robot at the camera height they were
        # built for; a drone grid around the bounding box would mostly see the roof from outside.
        spec = auto_spec(mesh, name, seed=seed, robot="planar", camera_height=mesh.metadata.get("camera_height"))
    else:
        spec = auto_spec(mesh, name, seed=seed)
    return Scene(name=name, mesh=mesh, spec=spec, hash=mesh_hash(mesh))
