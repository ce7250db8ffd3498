"""The scenes the occupancy model learns from: procedural generators on training seeds, with a
random yaw and scale, and their exact occupancy labels.

Benchmark scenes are generated from seed 0; training seeds start at ``TRAINING_SEED_BASE`` so the
two never share a scene. One generator kind is held out entirely (``HELD_OUT_KIND``), and every
mesh file stays out of training, so a win measured on them is generalisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from magician.simulator.scenes.library import PROCEDURAL_SCENES
from magician.simulator.scenes.mesh import Scene, mesh_hash
from magician.simulator.scenes.spec import auto_spec

TRAINING_SEED_BASE = 1000
HELD_OUT_KIND = "cathedral"
"""The generator no training episode sees (the domain-shift check)."""
LABEL_BAND_FACTOR = 0.5 * math.sqrt(3.0)
"""A proxy within this many spacings of the true surface is occupied (thin walls become closed sheets)."""
DISTANCE_CAP = 8.0
"""Spacings: the true-surface distance snapshots record is exact up to here and this value beyond."""


@dataclass
class LabelledScene:
    """A scene with its exact occupancy: ``contains(points) | near the surface``."""

    scene: Scene
    kind: str
    seed: int
    contains: Callable[[np.ndarray], np.ndarray]
    surface: cKDTree  # dense samples of the true surface

    def labels(self, positions: np.ndarray, spacing: float) -> np.ndarray:
        """[P] bool occupancy of world points [P, 3] at proxy ``spacing`` metres."""
        return self.truth(positions, spacing)[0]

    def truth(self, positions: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """([P] bool occupancy, [P] float32 distance to the true surface in spacings, capped at
        ``DISTANCE_CAP``) of world points [P, 3]: the distance gives the surface-sheet labels."""
        positions = np.asarray(positions, dtype=np.float64)
        distance, _ = self.surface.query(positions, distance_upper_bound=DISTANCE_CAP * spacing)
        distance = np.minimum(distance / spacing, DISTANCE_CAP)
        return self.contains(positions) | (distance <= LABEL_BAND_FACTOR), distance.astype(np.float32)

    def visible_distance(self, positions: np.ndarray, spacing: float, visible: np.ndarray | None = None) -> np.ndarray:
        """[P] float32 distance in spacings, capped at ``DISTANCE_CAP``, of world points [P, 3] to the
        *visible* surface: the ground truth's points that some allowed camera sees (DESIGN §8), or
        ``visible`` when given (computed once and cached on disk otherwise). Unlike the true surface
        it leaves out faces inside other solids, such as the ground running on under a building."""
        if visible is None:
            from magician.simulator.ground_truth import visible_surface

            visible = visible_surface(self.scene, progress=False)
        distance, _ = cKDTree(visible).query(np.asarray(positions, dtype=np.float64),
                                             distance_upper_bound=DISTANCE_CAP * spacing)
        return np.minimum(distance / spacing, DISTANCE_CAP).astype(np.float32)


def _similarity(yaw: float, scale: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = scale * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return T


def labelled_scene(kind: str, seed: int, yaw: float = 0.0, scale: float = 1.0, surface_step: float = 0.25) -> LabelledScene:
    """Generator ``kind`` on ``seed``, turned by ``yaw`` radians about Z and scaled by ``scale``.

    Args:
        kind: a key of ``PROCEDURAL_SCENES``.
        seed: the generator's seed.
        yaw: rotation about world Z, radians.
        scale: isotropic scale factor.
        surface_step: metres between surface samples (before scaling) of the distance labels.
    """
    parts = PROCEDURAL_SCENES[kind](seed)
    T = _similarity(yaw, scale)
    T_inv = np.linalg.inv(T)
    mesh = parts.mesh.copy()
    mesh.apply_transform(T)
    metadata = dict(parts.mesh.metadata)
    mesh.metadata.update(metadata)
    name = f"{kind}_s{seed}"
    if metadata.get("robot") == "planar":
        height = metadata.get("camera_height")
        spec = auto_spec(mesh, name, seed=seed, robot="planar", camera_height=None if height is None else height * scale)
    else:
        spec = auto_spec(mesh, name, seed=seed)
    count = int(min(2_000_000, max(50_000, mesh.area / (surface_step * scale) ** 2)))
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)

    def contains(points: np.ndarray) -> np.ndarray:
        local = points @ T_inv[:3, :3].T + T_inv[:3, 3]
        return parts.contains(local)

    scene = Scene(name=name, mesh=mesh, spec=spec, hash=mesh_hash(mesh))
    return LabelledScene(scene, kind, seed, contains, cKDTree(samples))


def labelled_mesh(path: str | Path) -> LabelledScene:
    """A mesh file, loaded as ``magician-bench --scenes FILE`` loads it (its auto spec, seed 0),
    with the surface-sheet labels only: a file says nothing of what is inside (most are not
    watertight), so ``contains`` is empty and the ``sheet`` target is the one to score it on.

    The kind is the file's stem. Surface samples are 0.25 m apart, or 1/400 of the mean extent on
    a small object, so they stay well under its proxy spacing."""
    from magician.simulator.scenes import load_scene

    scene = load_scene(str(path))
    step = min(0.25, float(np.mean(scene.spec.bounds.extent)) / 400.0)
    count = int(min(2_000_000, max(50_000, scene.mesh.area / step**2)))
    samples, _ = trimesh.sample.sample_surface(scene.mesh, count, seed=0)

    def contains(points: np.ndarray) -> np.ndarray:
        return np.zeros(len(points), dtype=bool)

    return LabelledScene(scene, Path(path).stem, 0, contains, cKDTree(samples))


def labelled_from_meta(meta: dict, seed: int) -> LabelledScene:
    """The labelled scene a snapshot of ``seed`` was taken in, rebuilt from its metadata."""
    if meta.get("mesh"):
        return labelled_mesh(meta["mesh"])
    return labelled_scene(meta["kind"], seed, meta.get("yaw", 0.0), meta.get("scale", 1.0))


def training_kinds() -> list[str]:
    """Every procedural generator but the held-out one."""
    return [kind for kind in PROCEDURAL_SCENES if kind != HELD_OUT_KIND]
