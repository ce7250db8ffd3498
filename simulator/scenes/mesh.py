"""Mesh files, the mesh hash, and the :class:`Scene` bundle: what every scene source (built-in,
mesh file, MACARONS folder) produces, with no knowledge of the sources themselves.

All meshes are in world metres with Z up.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

if TYPE_CHECKING:
    from .spec import SceneSpec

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


@dataclass
class Scene:
    """A mesh to explore, its spec (bounds, camera grid, start poses, metric parameters) and hash."""

    name: str
    mesh: trimesh.Trimesh
    spec: "SceneSpec"
    hash: str
