"""MACARONS / Macarons++ scene folders: a mesh plus the official ``settings.json``, as a Z-up scene.

The official code (MACARONS, NextBestPath and MAGICIAN) keeps one folder per scene: the mesh (an
``.obj``; the loader takes the one it finds), ``settings.json`` and ``occupied_pose.pt`` (not
needed here). The fields of ``settings.json`` that matter, in the official Y-up world and in
*settings units* (the official code multiplies every length by ``scene_scale_factor`` = 10 at
load time, from its run config, not from this file):

``scene``
    ``x_min``, ``x_max``: the scene box (3 numbers each), which is reconstructed and evaluated.
    ``grid_l``/``grid_w``/``grid_h`` (the surface-map cells), ``cell_capacity``,
    ``cell_resolution`` and MAGICIAN's ``visibility_ratio`` are read by nobody here: our map
    has its own cells, and our ground truth is the visible surface already (what
    ``visibility_ratio`` normalises for).
``camera``
    ``x_min``, ``x_max``: the camera box. ``pose_l``, ``pose_w``, ``pose_h``: camera positions
    along x, y, z, at the cell centres ``x_min + (i + 1/2) (x_max - x_min) / pose_*``.
    ``pose_n_theta`` (elevations; ``pose_n_elev`` accepted too; default 5) and ``pose_n_azim``
    (azimuths; default 10). ``start_positions``: a list of 5-index starts
    ``[i_l, i_w, i_h, i_elev, i_azim]``. ``contrast_factor`` (rendering only) is ignored.

The official orientations: elevation ``e_k = -90 + 180 (k + 1) / (n + 1)`` degrees (positive looks
up; 5 gives -60..60 by 30), azimuth ``a_j = 360 j / n`` degrees, and the optical axis of (e, a) is
``(cos e sin a, sin e, cos e cos a)`` in the Y-up world: azimuth 0 looks along +Z, 90 along +X.

Conversion to our metric, Z-up world (DESIGN §3):

- **Axes**: ``(X, Y, Z) = (z, x, y)``, a cyclic permutation, so a proper rotation (det +1), that
  takes the official up (+y) to +Z. It is not the +90 degree turn about X of ``load_mesh(...,
  up_axis="y")``: this one also maps the official azimuth 0 (+z) to our azimuth 0 (+X) and +x to
  +Y, so the official optical axis ``(cos e sin a, sin e, cos e cos a)`` becomes exactly our
  ``(cos e cos a, cos e sin a, sin e)`` for the same (e, a): both orientation grids map index for
  index.
- **Scale**: metres = settings units x ``scale_factor`` (default 10, the official
  ``scene_scale_factor``; a ``scene_scale_factor`` key in ``settings.json``, top level or under
  ``scene``, overrides the default, and an explicit argument overrides both). One official
  scaled unit is one metre here, so the official constants keep their values: coverage
  epsilon 1.0 (``2 x test_resolution 0.05 x 10``), sensor range 70; both, and the drone's
  clearance (0.5 m), scale with ``scale_factor / 10`` if another factor is used.
- **Boxes**: ``bounds`` = the scene box, ``camera_box`` = the camera box, each corner mapped
  through the axes and scaled. The original MACARONS (not the MAGICIAN fork) truncated the
  camera box to integers before scaling; ``truncate_camera_box=True`` reproduces that.
- **Grid**: ``nx = pose_h``, ``ny = pose_l``, ``nz = pose_w``; the same cell-centre rule, so a
  grid position lands exactly where the official one does. Elevations -90 + 180 / (n + 1) ..
  90 - 180 / (n + 1) in ``n_elevation`` steps, ``n_azimuth`` azimuths from 0: the official values.
- **Starts**: ``[i_l, i_w, i_h, i_e, i_a]`` becomes ``(i_h, i_l, i_w, i_e, i_a)``.
- **Mesh**: the vertices go through the same axes and scale.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from magician.schemas import Box

from .mesh import Scene, load_mesh, mesh_hash
from .spec import SceneSpec

SETTINGS_FILE = "settings.json"
DEFAULT_SCALE_FACTOR = 10.0
"""The official ``scene_scale_factor``: settings units to metres (one official scaled unit = 1 m)."""

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
"""Mesh files looked for in a scene folder, in order of preference (the official format is OBJ)."""

MACARONS_TO_Z_UP = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""[3, 3] rotation taking official Y-up coordinates (x, y, z) to ours (X, Y, Z) = (z, x, y)."""


class _Settings(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class MacaronsSceneBox(_Settings):
    x_min: tuple[float, float, float]
    x_max: tuple[float, float, float]
    scene_scale_factor: Optional[float] = Field(default=None, gt=0)


class MacaronsCamera(_Settings):
    x_min: tuple[float, float, float]
    x_max: tuple[float, float, float]
    pose_l: int = Field(ge=1)
    pose_w: int = Field(ge=1)
    pose_h: int = Field(ge=1)
    pose_n_theta: int = Field(default=5, ge=1)
    pose_n_azim: int = Field(default=10, ge=1)
    start_positions: list[tuple[int, int, int, int, int]] = Field(min_length=1)


class MacaronsSettings(_Settings):
    """The parts of an official ``settings.json`` the conversion uses (other keys are ignored)."""

    scene: MacaronsSceneBox
    camera: MacaronsCamera
    scene_scale_factor: Optional[float] = Field(default=None, gt=0)

    @classmethod
    def read(cls, path: str | Path) -> "MacaronsSettings":
        """Parse a ``settings.json``; ``ValueError`` naming the file and what is wrong or missing."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read MACARONS settings {path}: {exc}") from exc
        camera = data.get("camera") if isinstance(data, dict) else None
        if isinstance(camera, dict) and "pose_n_theta" not in camera and "pose_n_elev" in camera:
            camera = {**camera, "pose_n_theta": camera["pose_n_elev"]}
            data = {**data, "camera": camera}
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ValueError(f"{path} is not a MACARONS settings file (expected scene.x_min/x_max and "
                             f"camera.x_min/x_max/pose_l/pose_w/pose_h/start_positions): {exc}") from exc


def to_z_up(points_yup: np.ndarray, scale: float) -> np.ndarray:
    """Official Y-up points [..., 3] in settings units -> our Z-up metres."""
    return np.asarray(points_yup, dtype=np.float64) @ MACARONS_TO_Z_UP.T * scale


def _box(lo_yup, hi_yup, scale: float) -> Box:
    # A permutation with positive scale keeps min corners min: no re-sorting needed.
    return Box(min=tuple(to_z_up(lo_yup, scale)), max=tuple(to_z_up(hi_yup, scale)))


def official_elevations_deg(n: int) -> np.ndarray:
    """The official elevation grid ``-90 + 180 (k + 1) / (n + 1)``, degrees."""
    return -90.0 + 180.0 * (np.arange(n) + 1.0) / (n + 1.0)


def scale_of(settings: MacaronsSettings, scale_factor: Optional[float] = None) -> float:
    """Metres per settings unit: the argument, else the file's ``scene_scale_factor``, else 10."""
    scale = scale_factor or settings.scene_scale_factor or settings.scene.scene_scale_factor or DEFAULT_SCALE_FACTOR
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale factor must be a positive number, got {scale}")
    return float(scale)


def spec_from_settings(
    settings: MacaronsSettings, name: str, scale_factor: Optional[float] = None, truncate_camera_box: bool = False
) -> SceneSpec:
    """The Z-up metric :class:`SceneSpec` of official settings (conversion: see the module doc)."""
    scale = scale_of(settings, scale_factor)
    cam = settings.camera
    cam_lo, cam_hi = np.asarray(cam.x_min, dtype=np.float64), np.asarray(cam.x_max, dtype=np.float64)
    if truncate_camera_box:
        cam_lo, cam_hi = np.trunc(cam_lo), np.trunc(cam_hi)
    for label, lo, hi in (("scene", settings.scene.x_min, settings.scene.x_max), ("camera", cam_lo, cam_hi)):
        if not np.all(np.asarray(hi) > np.asarray(lo)):
            raise ValueError(f"settings {label}.x_max {tuple(hi)} must exceed {label}.x_min {tuple(lo)} on every axis")
    shape = (cam.pose_l, cam.pose_w, cam.pose_h, cam.pose_n_theta, cam.pose_n_azim)
    starts = []
    for k, index in enumerate(cam.start_positions):
        if not all(0 <= i < n for i, n in zip(index, shape)):
            raise ValueError(f"settings camera.start_positions[{k}] = {list(index)} is outside the official "
                             f"pose grid [pose_l, pose_w, pose_h, pose_n_theta, pose_n_azim] = {list(shape)}")
        i_l, i_w, i_h, i_e, i_a = index
        starts.append((i_h, i_l, i_w, i_e, i_a))
    elevations = official_elevations_deg(cam.pose_n_theta)
    ratio = scale / DEFAULT_SCALE_FACTOR
    epsilon = 1.0 * ratio
    return SceneSpec(
        name=name,
        bounds=_box(settings.scene.x_min, settings.scene.x_max, scale),
        camera_box=_box(cam_lo, cam_hi, scale),
        nx=cam.pose_h, ny=cam.pose_l, nz=cam.pose_w,
        n_elevation=cam.pose_n_theta, n_azimuth=cam.pose_n_azim,
        elevation_min_deg=float(elevations[0]), elevation_max_deg=float(elevations[-1]),
        start_indices=starts,
        coverage_epsilon=epsilon, sensor_range=70.0 * ratio, gt_voxel_size=epsilon / 2.0,
        robot_clearance=0.5 * ratio,
    )


def is_macarons_folder(path: str | Path) -> bool:
    """True for a folder that holds a ``settings.json``."""
    path = Path(path)
    return path.is_dir() and (path / SETTINGS_FILE).is_file()


def find_mesh(folder: str | Path) -> Path:
    """The scene folder's mesh: its only ``.obj``, else its only file of another mesh type."""
    folder = Path(folder)
    for suffix in MESH_SUFFIXES:
        found = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == suffix)
        if len(found) == 1:
            return found[0]
        if len(found) > 1:
            raise ValueError(f"{folder} holds several {suffix} meshes ({', '.join(p.name for p in found)}): "
                             "keep one scene per folder")
    raise ValueError(f"{folder} holds no mesh file (looked for {', '.join(MESH_SUFFIXES)})")


def load_macarons_scene(folder: str | Path, scale_factor: Optional[float] = None, truncate_camera_box: bool = False) -> Scene:
    """A :class:`~.mesh.Scene` from an official scene folder, in Z-up metres.

    The scene is named after the folder; the spec comes from ``settings.json``
    (:func:`spec_from_settings`), the mesh is converted with the same axes and scale.
    """
    folder = Path(folder)
    if not is_macarons_folder(folder):
        raise ValueError(f"{folder} is not a MACARONS scene folder: it has no {SETTINGS_FILE}")
    settings = MacaronsSettings.read(folder / SETTINGS_FILE)
    name = folder.resolve().name
    spec = spec_from_settings(settings, name, scale_factor=scale_factor, truncate_camera_box=truncate_camera_box)
    mesh = load_mesh(find_mesh(folder), up_axis="z")  # the axes are converted here, not by load_mesh
    transform = np.eye(4)
    transform[:3, :3] = MACARONS_TO_Z_UP * scale_of(settings, scale_factor)
    mesh.apply_transform(transform)
    return Scene(name=name, mesh=mesh, spec=spec, hash=mesh_hash(mesh))
