"""Posed point clouds (lidar scans, pre-fused clouds) as the depth views the observe path integrates.

Every point of a cloud is a return at the end of a ray from the sensor origin (the pose's
translation). A lidar has no frustum, so the cloud is z-buffered into a cube of six 90-degree
pinhole depth images around the origin, and :meth:`ProxyPoints.integrate_views` carves, counts and
votes with them exactly as with a depth frame. Why a cube of views and not a ray march over the
proxy lattice: the carving rule (the 0.95 score, the tolerance before the surface, the view band,
the occlusion depth, "in the frustum") then has one implementation, every occupancy model gets the
same ``FrameUpdate`` from a cloud as from a camera, and the cost stays one projection of the
proxies per face that holds points, whatever the number of points. Six faces cover the sphere and
never overlap (a direction belongs to the face of its largest sensor-frame component), so a proxy
is counted at most once per cloud.

What this means for the carving, per pixel of a face (the conservative choices):
- the pixel holds the **nearest** of its points (a z-buffer): space is carved only in front of the
  nearest return the pixel saw, never through a foreground object into the background;
- a pixel without a point carries no information (depth 0), not free space: a lidar does not
  report rays that returned nothing, so a gap in the cloud is unknown, never carved;
- points beyond the session's ``sensor_range`` are kept in the z-buffer, so their rays carve up to
  the range (the proxies' frustum test stops there), but they do not join the map, as for a depth
  frame.

A face's resolution follows the angular density of the points it holds (:func:`face_side`): the
finest at which the scan still fills its pixels without holes. A finer grid would leave empty pixels
between the scan lines of a sparse lidar (gaps carve nothing); a coarser one blurs a dense cloud,
and a pixel that mixes a foreground and a background return carves only up to the foreground.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from magician.schemas import Intrinsics

from .proxies import DepthView

REFINE_FILL = 0.9
"""A face's side is the finest at which at least this fraction of the sub-pixels of the interior
pixels of the side half as fine hold a point too (no holes): a scan of angular steps a <= b gets
pixels of about b (a 1 x 2.6-degree fan: 2.8-degree pixels, no pixel row between two scan lines),
a uniform cloud ~4 points per pixel. Interior: filled, with its 8 neighbours filled; the edges of
what the cloud covers lose sub-pixels at any resolution and say nothing of holes."""
MIN_FACE_SIDE = 4
MAX_FACE_SIDE = 1024
"""Bounds of a face's side, pixels, both powers of two (a face is coarsened by halving): 6 faces
of 1024^2 are 24 MB of depth at most, and 0.09-degree pixels are finer than any lidar."""
MIN_RAY_LENGTH = 1e-6
"""Points closer than this to the origin (metres) have no ray direction: dropped."""

# The six faces, as sensor-from-face rotations (columns: the face camera's OpenCV x, y, z axes in the
# sensor frame), in the order of face_index: +X, -X, +Y, -Y, +Z, -Z.
_FACE_AXES = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0))


def _face_rotation(axis: int, sign: float) -> np.ndarray:
    z = np.zeros(3)
    z[axis] = sign
    helper = np.array([0.0, 1.0, 0.0]) if axis != 1 else np.array([0.0, 0.0, 1.0])
    x = np.cross(helper, z)  # a proper rotation: x = y_hint x z, y = z x x
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


FACE_ROTATIONS = np.stack([_face_rotation(axis, sign) for axis, sign in _FACE_AXES])
"""[6, 3, 3] float64 sensor-from-face rotations; det +1 each."""


class CloudFrame(NamedTuple):
    """A point cloud ready to integrate."""

    views: list[DepthView]  # the faces that hold at least one point (depth float32 on the CPU)
    points: np.ndarray  # [M, 3] float32 world points within sensor_range (the map's candidates)


def face_side(u: torch.Tensor, v: torch.Tensor) -> int:
    """Side in pixels of a face whose points fall at the normalised image coordinates ``u``, ``v``
    [n] in [0, 1]: the finest that the points fill without holes (see :data:`REFINE_FILL`),
    searched from the finest down (holes show at the fine levels first). The search starts at
    about 4 sqrt(n) pixels a side (16 pixels a point), finer only for a cloud packed into a
    sixteenth of the face: it keeps a sparse scan's cost low."""
    finest = min(MAX_FACE_SIDE, max(MIN_FACE_SIDE, 1 << math.ceil(math.log2(4.0 * math.sqrt(len(u)) + 1.0))))
    grid = torch.zeros(finest * finest, dtype=torch.float32)
    grid[_pixel(v, finest) * finest + _pixel(u, finest)] = 1.0
    levels = [grid.reshape(1, 1, finest, finest)]  # finest first
    while levels[-1].shape[-1] > MIN_FACE_SIDE:
        levels.append(F.max_pool2d(levels[-1], 2))  # pixel (r, c) covers (2r..2r+1, 2c..2c+1) one finer
    for fine, coarse in zip(levels, levels[1:]):
        # Erosion (max-pooling pads with -inf: the image border is no edge of the cloud).
        interior = -F.max_pool2d(-coarse, 3, stride=1, padding=1)
        n_interior = float(interior.sum())
        kept = float((F.interpolate(interior, scale_factor=2.0, mode="nearest") * fine).sum())
        if n_interior > 0 and kept >= REFINE_FILL * 4 * n_interior:
            return fine.shape[-1]
    return MIN_FACE_SIDE


def _pixel(coordinate: torch.Tensor, side: int) -> torch.Tensor:
    """Column (or row) of normalised coordinates in [0, 1] at ``side`` pixels; pixel k spans
    [k, k + 1) / side, the far edge joins the last pixel."""
    return (coordinate * side).floor().long().clamp(0, side - 1)


def face_intrinsics(side: int) -> Intrinsics:
    """The 90-degree pinhole of a ``side``-pixel face: its pixels tile the face exactly."""
    half = side / 2.0
    return Intrinsics(fx=half, fy=half, cx=half, cy=half, width=side, height=side)


def cloud_frame(points: np.ndarray, T_ws: np.ndarray, frame: str, sensor_range: float) -> CloudFrame:
    """The cube of depth views of a posed cloud, and its world points within range.

    Args:
        points: [N, 3] float32 metres, finite (validated by ``ObserveRequest``).
        T_ws: [4, 4] float64 sensor-to-world pose (OpenCV camera axes); its translation is every
            ray's origin.
        frame: ``"world"`` (points in world metres) or ``"sensor"`` (in the pose's camera frame).
        sensor_range: metres; points farther (Euclidean) from the origin carve up to the range and
            are left out of ``CloudFrame.points``.
    """
    if frame not in ("world", "sensor"):
        raise ValueError(f"points_frame must be 'world' or 'sensor', got {frame!r}")
    T = np.asarray(T_ws, dtype=np.float64)
    p = torch.from_numpy(np.array(points, dtype=np.float32)).reshape(-1, 3)  # a copy: wire arrays are read-only
    R = torch.from_numpy(T[:3, :3])
    t = torch.from_numpy(T[:3, 3])
    # The map's points in float64 arithmetic, as depth_to_points does; the projection below only
    # needs float32 (as the proxies' own projection).
    if frame == "sensor":
        world = (p.double() @ R.T + t).float()
        local = p
    else:
        world = p
        local = ((p - t.float()) @ R.float())  # R^T (p - t), row vectors
    distance = torch.linalg.vector_norm(local, dim=1)
    has_ray = distance > MIN_RAY_LENGTH
    axis = local.abs().argmax(dim=1)
    negative = local.gather(1, axis[:, None]).squeeze(1) < 0
    face_index = 2 * axis + negative.long()
    views = []
    for face in range(6):
        selected = has_ray & (face_index == face)
        if not bool(selected.any()):
            continue
        R_sf = FACE_ROTATIONS[face]
        camera = local[selected] @ torch.from_numpy(R_sf).float()  # R_sf^T x: face-camera coordinates
        z = camera[:, 2]  # the largest component, > 0
        # Normalised image coordinates: u * side is the pixel coordinate of face_intrinsics(side).
        u, v = 0.5 * (camera[:, 0] / z + 1.0), 0.5 * (camera[:, 1] / z + 1.0)
        side = face_side(u, v)
        depth = torch.zeros(side * side, dtype=torch.float32)  # 0: no point in this pixel, no information
        depth.scatter_reduce_(0, _pixel(v, side) * side + _pixel(u, side), z, reduce="amin", include_self=False)
        T_wf = T.copy()
        T_wf[:3, :3] = T[:3, :3] @ R_sf
        views.append(DepthView(depth.reshape(side, side), face_intrinsics(side), T_wf))
    in_range = has_ray & (distance <= sensor_range)
    return CloudFrame(views=views, points=world[in_range].numpy())
