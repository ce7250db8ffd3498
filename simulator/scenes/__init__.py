"""Scene authoring: procedural scenes, mesh files and MACARONS folders, their specs, :func:`load_scene`."""

from .library import BUILTIN_SCENES, PROCEDURAL_SCENES, castle_scene, load_scene, scene_mesh
from .mesh import Scene, load_mesh, mesh_hash
from .spec import SceneSpec, auto_spec

__all__ = [
    "BUILTIN_SCENES", "PROCEDURAL_SCENES", "Scene", "SceneSpec", "auto_spec", "castle_scene", "load_mesh", "load_scene",
    "mesh_hash", "scene_mesh",
]
