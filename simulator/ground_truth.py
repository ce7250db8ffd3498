"""Visible-surface ground truth (supplementary B.1, DESIGN §8).

Instead of sampling the whole mesh surface (which would count faces nobody can see, such as the
inside of a wall or a face pressed against another), render depth from every accessible viewpoint
of the scene's robot (the drone's pose grid, or the planar robot's reachable free floor x
headings; see :func:`accessible_poses`), back-project it, keep the points inside the scene bounds
and thin them to one point per ``gt_voxel_size`` voxel. Only surfaces that some allowed camera can
see count.

Rendering uses a reduced resolution (default 1/8 of 456x256, i.e. 57x32): the result is thinned
to one point per voxel anyway, and with every grid position times every orientation each visible
patch is seen by many views, so more pixels add rays but hardly any voxels. On the castle (18k
views) 1/8 finds 99 % of the voxels that 1/4 finds, in a third of the time (5 s against 17 s on
2 cores).
The result is cached on disk, keyed by the mesh, the spec fields it depends on and the resolution.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Optional

import numpy as np
import trimesh
from tqdm import tqdm

from magician.schemas import DEFAULT_SENSOR_INTRINSICS, Intrinsics, depth_to_points

from .rig import Rig
from .robot import PlanarRobot, Robot
from .scenes.spec import SceneSpec, free_floor
from .sensor import DepthSensor

if TYPE_CHECKING:
    from .scenes import Scene

VIEWS_PER_CALL = 64
"""Views ray cast together in one Embree call (amortises per-call overhead, bounds memory)."""

_DENSE_VOXEL_LIMIT = 1 << 27
"""Up to this many voxels in the bounds, occupancy is a dense bool array (<= 128 MB)."""

CACHE_VERSION = 1
"""Bump when the ground-truth algorithm changes, so that old cache files are not reused."""


def default_cache_dir() -> Path:
    """``$MAGICIAN_CACHE_DIR/ground_truth`` if set, else ``~/.cache/magician/ground_truth``."""
    root = os.environ.get("MAGICIAN_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "magician") / "ground_truth"


def accessible_poses(spec: SceneSpec, robot: Robot) -> np.ndarray:
    """Every pose the spec's robot can take, as seen by the ground truth, [N, 4, 4] float64.

    Drone: every free grid position x every orientation of the grid. Planar: the free floor
    (:func:`~magician.simulator.scenes.spec.free_floor`: ``robot_radius`` clear, a floor below) on
    a grid of spacing ``step`` over the area at the camera height, restricted to the places the
    robot can drive to from a start, x ``360 / turn_deg`` (rounded up) headings at the spec's pitch.
    """
    if spec.robot == "planar":
        return _planar_poses(spec, robot)
    space = spec.action_space()
    positions = space.positions().reshape(-1, 3)
    free = positions[robot.positions_are_free(positions)]
    # orientations do not depend on the position: build the rotations once
    rotations = np.stack([
        space.pose((0, 0, 0, ie, ia))[:3, :3] for ie in range(space.n_elevation) for ia in range(space.n_azimuth)
    ])
    return _poses_at(free, rotations)


def _poses_at(positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """Every position [P, 3] with every rotation [R, 3, 3]: poses [P * R, 4, 4], position-major."""
    poses = np.zeros((len(positions) * len(rotations), 4, 4))
    poses[:, 3, 3] = 1.0
    poses[:, :3, :3] = np.tile(rotations, (len(positions), 1, 1))
    poses[:, :3, 3] = np.repeat(positions, len(rotations), axis=0)
    return poses


def _planar_poses(spec: SceneSpec, robot: Robot) -> np.ndarray:
    if not isinstance(robot, PlanarRobot):
        raise ValueError(f"a planar spec needs a PlanarRobot safety layer, got {type(robot).__name__}")
    planar = spec.planar
    space = spec.action_space()
    nodes, labels = free_floor(robot, planar.area, planar.camera_height, planar.step)
    # A start reaches the component of any nearby node it can drive to in a straight line.
    reached: set[int] = set()
    for k in range(spec.n_starts):
        here = spec.start_pose(k)[:3, 3]
        near = np.flatnonzero(np.linalg.norm(nodes - here, axis=1) <= 1.5 * planar.step)
        if len(near):
            ok = robot.segments_are_free(np.repeat(here[None], len(near), axis=0), nodes[near])
            reached.update(int(label) for label in labels[near[ok]])
    keep = nodes[np.isin(labels, sorted(reached))]
    n_yaws = planar.n_yaws()
    rotations = np.stack([space.pose((0.0, 0.0, 2.0 * math.pi * k / n_yaws))[:3, :3] for k in range(n_yaws)])
    return _poses_at(keep, rotations)


class VoxelThinner:
    """Keeps the first point that falls in each voxel of a box (deterministic given the input order).

    Args:
        origin: [3] minimum corner of the box, metres.
        extent: [3] size of the box, metres.
        voxel_size: voxel edge, metres.
    """

    def __init__(self, origin: np.ndarray, extent: np.ndarray, voxel_size: float):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.voxel_size = float(voxel_size)
        self.dims = np.maximum(np.ceil(np.asarray(extent) / voxel_size).astype(np.int64), 1)
        n_voxels = int(np.prod(self.dims))
        # Dense occupancy makes "already taken?" a gather; far bigger grids fall back to np.isin on the kept keys.
        self._taken = np.zeros(n_voxels, dtype=bool) if n_voxels <= _DENSE_VOXEL_LIMIT else None
        self._keys: list[np.ndarray] = []
        self._points: list[np.ndarray] = []

    def _voxel_keys(self, points: np.ndarray) -> np.ndarray:
        cells = np.floor((points - self.origin) / self.voxel_size).astype(np.int64)
        cells = np.clip(cells, 0, self.dims - 1)  # points on the far border belong to the last voxel
        return np.ravel_multi_index(cells.T, self.dims)

    def add(self, points: np.ndarray) -> None:
        """Offer points [K, 3] (inside the box); those landing in a still-empty voxel are kept."""
        if len(points) == 0:
            return
        keys = self._voxel_keys(points)
        if self._taken is not None:
            new = ~self._taken[keys]
        else:
            taken = np.concatenate(self._keys) if self._keys else np.zeros(0, np.int64)
            new = ~np.isin(keys, taken)
        keys, points = keys[new], points[new]
        keys, first = np.unique(keys, return_index=True)  # first occurrence of each new voxel
        if self._taken is not None:
            self._taken[keys] = True
        self._keys.append(keys)
        self._points.append(points[first])

    def points(self) -> np.ndarray:
        """The kept points [M, 3] float32, ordered by voxel index."""
        if not self._points:
            return np.zeros((0, 3), dtype=np.float32)
        keys, points = np.concatenate(self._keys), np.concatenate(self._points)
        return points[np.argsort(keys, kind="stable")].astype(np.float32)


def _render_batches(sensor: DepthSensor, poses: np.ndarray, workers: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield ``(poses, depths)`` per batch of :data:`VIEWS_PER_CALL` views, in order.

    Embree releases the GIL while it traces, so a few threads overlap ray casting with each other
    and with the caller's back-projection; at most ``2 * workers`` batches are in flight (memory).
    """
    batches = [poses[i:i + VIEWS_PER_CALL] for i in range(0, len(poses), VIEWS_PER_CALL)]
    sensor.caster.cast(np.zeros((1, 3)), np.ones((1, 3)))  # commit the Embree scene before threads share it
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        for batch in batches:
            pending.append((batch, pool.submit(sensor.render_many, batch)))
            if len(pending) >= 2 * workers:
                done, future = pending.popleft()
                yield done, future.result()
        while pending:
            done, future = pending.popleft()
            yield done, future.result()


def compute_visible_surface(
    mesh: trimesh.Trimesh, spec: SceneSpec, intrinsics: Intrinsics, progress: bool = True, workers: Optional[int] = None
) -> np.ndarray:
    """Ground-truth points [M, 3] float32 of ``mesh`` seen from all accessible poses (no cache)."""
    rig = Rig.of(mesh, spec, intrinsics)
    sensor = rig.sensor
    poses = accessible_poses(spec, rig.robot)
    if len(poses) == 0:
        where = "free floor place reachable from a start" if spec.robot == "planar" else "grid position"
        raise ValueError(f"scene {spec.name!r}: no {where} is collision-free, nothing can be seen")
    bounds = spec.bounds
    thinner = VoxelThinner(np.asarray(bounds.min), bounds.extent, spec.gt_voxel_size)
    with tqdm(total=len(poses), desc=f"ground truth {spec.name}", unit="view", disable=not progress) as bar:
        for batch, depths in _render_batches(sensor, poses, workers or min(4, os.cpu_count() or 1)):
            for depth, pose in zip(depths, batch):
                points = depth_to_points(depth, intrinsics, pose, spec.sensor_range)
                thinner.add(points[bounds.contains(points)].astype(np.float64))
            bar.update(len(batch))
    return thinner.points()


def _cache_key(scene_hash: str, spec: SceneSpec, resolution_scale: float) -> str:
    """Hash of everything the ground truth depends on (not epsilon; not the drone's start poses)."""
    if spec.robot == "planar":  # the starts matter: they decide which floor regions are reachable
        fields = spec.model_dump(mode="json", include={"bounds", "robot", "planar", "sensor_range", "gt_voxel_size"})
    else:
        fields = spec.model_dump(
            mode="json",
            include={"bounds", "camera_box", "nx", "ny", "nz", "n_elevation", "n_azimuth", "elevation_min_deg",
                     "elevation_max_deg", "sensor_range", "gt_voxel_size", "robot_clearance"},
        )
    blob = json.dumps({"v": CACHE_VERSION, "mesh": scene_hash, "spec": fields, "scale": resolution_scale}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def visible_surface(
    scene: "Scene",
    cache_dir: Optional[str | Path] = None,
    resolution_scale: float = 0.125,
    progress: bool = True,
) -> np.ndarray:
    """Ground-truth visible surface points [M, 3] float32 of a scene, computed once and cached.

    Args:
        scene: the scene (its mesh hash and spec key the cache).
        cache_dir: folder of ``.npy`` files; default :func:`default_cache_dir`.
        resolution_scale: render resolution relative to the default 456x256 sensor.
        progress: show a tqdm progress bar.
    """
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    safe_name = "".join(c if c.isalnum() or c in "-_" else "_" for c in scene.name) or "scene"
    path = folder / f"{safe_name}-{_cache_key(scene.hash, scene.spec, resolution_scale)}.npy"
    if path.is_file():
        return np.load(path)
    intrinsics = DEFAULT_SENSOR_INTRINSICS.scaled(resolution_scale)
    points = compute_visible_surface(scene.mesh, scene.spec, intrinsics, progress=progress)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")
    np.save(tmp, points)
    os.replace(tmp, path)  # atomic: a concurrent reader never sees a half-written file
    return points
