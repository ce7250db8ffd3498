"""The wire contract of a posed point cloud (``ObserveRequest.points``): a lidar scan or a pre-fused
cloud, [N, 3] float32 metres, each point the end of a ray from the sensor origin (the pose's
translation).

A cloud has no "no return" value, unlike a depth image (0, NaN, +inf): NaN and inf rows are refused,
not dropped, so that a sender's bug is not silently taken for empty space. Drop them before sending
(``points[np.isfinite(points).all(axis=1)]``).
"""

from __future__ import annotations

import numpy as np
from pydantic_core import PydanticCustomError

from .geometry import MAX_COORDINATE

MAX_CLOUD_POINTS = 4_000_000
"""Most points of one point-cloud frame (48 MB of float32, inside the default 64 MiB request
limit; a 128-beam lidar returns about 2.6M a revolution); more is ``resource_exhausted``."""


def check_points(points: np.ndarray) -> np.ndarray:
    """``points`` if it is a valid cloud, else a ``ValueError`` saying why (a
    ``resource_exhausted`` error past :data:`MAX_CLOUD_POINTS`)."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be an [N, 3] array (x, y, z per row), got shape {list(points.shape)}")
    if points.shape[0] > MAX_CLOUD_POINTS:
        raise PydanticCustomError(
            "resource_exhausted",
            "point cloud of {points} points exceeds the limit of {limit}",
            {"points": int(points.shape[0]), "limit": MAX_CLOUD_POINTS},
        )
    if points.dtype != np.float32:
        raise ValueError(f"points dtype must be float32 (metres), got {points.dtype}")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(f"points holds {bad.size} rows with NaN or inf (the first is row {int(bad[0])}); a point "
                         "cloud has no 'no return' value: drop them (points[np.isfinite(points).all(axis=1)])")
    if points.size and float(np.abs(points).max()) > MAX_COORDINATE:
        raise ValueError(f"points reach {float(np.abs(points).max()):g} m, beyond +-{MAX_COORDINATE:g} m "
                         "(MAX_COORDINATE); use a local frame")
    return points
