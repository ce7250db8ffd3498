"""The built-in scenes by name, and :func:`load_scene`: a scene from a name, a mesh file or a
MACARONS folder, with its spec (DESIGN §8).

All meshes are in world metres with Z up. Procedural scenes are deterministic functions of a seed.

``open:NAME`` names a built-in scene exported as a mesh file that is not watertight (as scanned
meshes are not): :func:`export_open_scene` writes it once under the cache folder, and it is then
loaded from that file exactly as ``--scene FILE`` loads a user's mesh, spec included.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import trimesh

from magician.schemas import Box

from .macarons import is_macarons_folder, load_macarons_scene
from .mesh import Scene, load_mesh, mesh_hash
from .procedural import PartsScene
from .procedural_compound import compound_arcade, compound_courtyard, compound_village
from .procedural_hall import church, hall
from .procedural_indoor import indoor_floor
from .procedural_outdoor import amphitheatre, bridge, castle, cathedral, fortress, lattice_tower, statue
from .spec import SceneSpec, auto_spec, flight_spec


def _indoor(level: str) -> Callable[[int], PartsScene]:
    def make(seed: int = 0) -> PartsScene:
        return indoor_floor(seed, level=level)

    make.__name__, make.__doc__ = f"indoor_{level}", indoor_floor.__doc__
    return make


PROCEDURAL_SCENES: dict[str, Callable[[int], PartsScene]] = {
    "castle": castle,
    "fortress": fortress,
    "cathedral": cathedral,
    "bridge": bridge,
    "lattice_tower": lattice_tower,
    "amphitheatre": amphitheatre,
    "statue": statue,
    **{f"indoor_{level}": _indoor(level) for level in ("simple", "normal", "hard", "insane")},
    "compound_courtyard": compound_courtyard,
    "compound_arcade": compound_arcade,
    "compound_village": compound_village,
    "hall": hall,
    "church": church,
}
"""Procedural scenes by name as unions of watertight parts: ``PROCEDURAL_SCENES[name](seed)``
gives a :class:`~.procedural.PartsScene` (its ``.mesh``, an exact ``.contains``, indoor or outdoor)."""


def _mesh_of(make: Callable[[int], PartsScene]) -> Callable[[int], trimesh.Trimesh]:
    def build(seed: int = 0) -> trimesh.Trimesh:
        return make(seed).mesh

    build.__name__, build.__doc__ = make.__name__, make.__doc__
    return build


BUILTIN_SCENES: dict[str, Callable[[int], trimesh.Trimesh]] = {name: _mesh_of(make) for name, make in PROCEDURAL_SCENES.items()}
"""Procedural scenes by name: ``BUILTIN_SCENES[name](seed) -> mesh``. Indoor meshes say so in
``mesh.metadata`` (``kind``, ``robot``, ``floor_z``, ``ceiling_z``, ``camera_height``)."""

castle_scene = BUILTIN_SCENES["castle"]
"""``castle_scene(seed) -> mesh``: the built-in castle (see :func:`~.procedural_outdoor.castle`)."""


# ---------------------------------------------------------------- open meshes: built-in scenes as files

OPEN_PREFIX = "open:"
"""``open:NAME``: the built-in scene NAME as a non-watertight mesh file (:func:`export_open_scene`)."""


def scenes_cache_dir() -> Path:
    """``$MAGICIAN_CACHE_DIR/scenes`` if set, else ``~/.cache/magician/scenes`` (beside the
    ground-truth cache)."""
    root = os.environ.get("MAGICIAN_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "magician") / "scenes"


def open_mesh(mesh: trimesh.Trimesh, floor_z: float = 0.0) -> trimesh.Trimesh:
    """The mesh without the faces no camera sees and a scan never has: every downward-facing
    face at or below ``floor_z`` (the ground slab's underside and the footprints of everything
    standing on the ground). What is visible is unchanged; the mesh is no longer watertight."""
    centres, normals = mesh.triangles_center, mesh.face_normals
    hidden = (normals[:, 2] < -0.99) & (centres[:, 2] <= floor_z + 1e-6)
    return trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces[~hidden], process=False)


def export_open_scene(name: str, seed: int = 0, folder: Optional[Path] = None) -> Path:
    """Write built-in ``name`` (generated from ``seed``) without its hidden faces (:func:`open_mesh`)
    as ``<folder>/seed<seed>/<name>_open.obj`` and return the path; default folder
    :func:`scenes_cache_dir`. An existing file with the same content is kept as it is; another one
    is replaced atomically (the generator changed), so concurrent benches read whole files."""
    if name not in BUILTIN_SCENES:
        raise ValueError(f"{OPEN_PREFIX}{name}: {name!r} is not a built-in scene ({', '.join(sorted(BUILTIN_SCENES))})")
    path = Path(folder or scenes_cache_dir()) / f"seed{seed}" / f"{name}_open.obj"
    text = trimesh.exchange.obj.export_obj(open_mesh(BUILTIN_SCENES[name](seed)), include_normals=False,
                                           include_color=False, include_texture=False, digits=6)
    if path.is_file() and path.read_text() == text:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    scratch = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    scratch.write_text(text)
    os.replace(scratch, path)
    return path


def resolve_source(name_or_path: str, seed: int = 0) -> str:
    """``open:NAME`` -> the path of its exported file (written if needed); anything else as given."""
    if name_or_path.startswith(OPEN_PREFIX) and not Path(name_or_path).exists():
        return str(export_open_scene(name_or_path[len(OPEN_PREFIX):], seed))
    return name_or_path


# ---------------------------------------------------------------- loading


def scene_mesh(name_or_path: str, up_axis: str = "z", seed: int = 0) -> tuple[str, trimesh.Trimesh]:
    """(scene name, Z-up mesh) of a built-in scene, an ``open:`` scene, a MACARONS folder or a mesh
    file; no spec."""
    name_or_path = resolve_source(name_or_path, seed)
    if name_or_path in BUILTIN_SCENES:
        return name_or_path, BUILTIN_SCENES[name_or_path](seed)
    if is_macarons_folder(name_or_path):
        scene = load_macarons_scene(name_or_path)
        return scene.name, scene.mesh
    if not Path(name_or_path).is_file():
        raise ValueError(f"{name_or_path!r} is neither a built-in scene ({', '.join(sorted(BUILTIN_SCENES))}), "
                         "a mesh file nor a MACARONS scene folder")
    return Path(name_or_path).stem, load_mesh(name_or_path, up_axis=up_axis)


def _spec_beside(path: Path) -> Optional[Path]:
    """``foo.spec.json`` next to ``foo.obj``, if it exists."""
    candidate = path.with_name(path.stem + ".spec.json")
    return candidate if candidate.is_file() else None


def load_scene(name_or_path: str, up_axis: str = "z", seed: int = 0, spec_path: Optional[str] = None) -> Scene:
    """A built-in scene by name (generated from ``seed``), a mesh file by path, or a MACARONS /
    Macarons++ scene folder (a folder with a mesh and ``settings.json``; see
    :mod:`magician.simulator.scenes.macarons`; always Y-up, so ``up_axis`` does not apply to it).

    The spec comes from ``spec_path`` if given, else from ``<mesh stem>.spec.json`` beside a mesh
    file (or from a folder's ``settings.json``), else it is generated by :func:`auto_spec` (with
    the same ``seed``); a mesh whose ``metadata["robot"]`` is ``"planar"`` (the indoor floors) gets
    a planar-robot spec at its ``metadata["camera_height"]``, one with a ``metadata["flight_box"]``
    (the drone interiors and the compounds) a drone grid over that box (:func:`~.spec.flight_spec`,
    with ``flight_spacing`` and an optional ``sensor_range``), any other a drone spec round it.
    ``open:NAME`` is first written as a mesh file (:func:`export_open_scene`), then loaded as one.
    """
    name_or_path = resolve_source(name_or_path, seed)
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
    elif mesh.metadata.get("flight_box") is not None:
        lo, hi = np.asarray(mesh.metadata["flight_box"], dtype=np.float64)
        spec = flight_spec(mesh, name, Box(min=tuple(lo), max=tuple(hi)), float(mesh.metadata["flight_spacing"]),
                           seed=seed, sensor_range=mesh.metadata.get("sensor_range"))
    else:
        spec = auto_spec(mesh, name, seed=seed)
    if spec.robot == "planar" and spec.planar.floor_z is None:
        # A spec file written without the floor: the cylinder body stands on the mesh's floor.
        spec = spec.model_copy(update={"planar": spec.planar.with_floor(mesh)})
    return Scene(name=name, mesh=mesh, spec=spec, hash=mesh_hash(mesh))
