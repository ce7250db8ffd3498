"""Novel-view evaluation (supplementary B.1): views no planner chose, and how much of what they
see a reconstruction covers.

Per scene, 15 views are picked by the submodular greedy rule: each round draws 100 random 6-DoF
poses at free positions inside the bounds and keeps the one that sees the most ground-truth points
no earlier pick saw. A method's score is the covered fraction of the union of what the 15 views
see. The views depend only on the scene, the ground truth and the seed, so every method is scored
on the same ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from magician.schemas import Intrinsics

from .robot import Robot
from .sensor import DepthSensor

N_VIEWS = 15
CANDIDATES_PER_ROUND = 100


@dataclass
class NovelViews:
    """poses: [V, 4, 4] camera-to-world; seen: [V, M] bool, ground-truth points each view sees."""

    poses: np.ndarray
    seen: np.ndarray

    @property
    def visible(self) -> np.ndarray:
        """[M] bool: ground-truth points at least one of the views sees."""
        return self.seen.any(axis=0)

    def coverage_of(self, covered: np.ndarray) -> float:
        """Fraction of the views' visible ground truth that a reconstruction covers (``covered`` [M]
        bool, e.g. :attr:`~magician.simulator.metrics.CoverageTracker.covered`)."""
        visible = self.visible
        if not visible.any():
            raise ValueError("the novel views see no ground-truth point")
        return float(np.asarray(covered, dtype=bool)[visible].mean())


def points_seen(sensor: DepthSensor, pose: np.ndarray, points: np.ndarray, intrinsics: Intrinsics,
                tolerance: float) -> np.ndarray:
    """[M] bool: ``points`` [M, 3] inside the image of ``pose`` and not hidden, i.e. within
    ``tolerance`` metres in front of (or behind) the rendered depth at their pixel."""
    depth = sensor.render(pose, intrinsics)
    R, t = pose[:3, :3], pose[:3, 3]
    cam = (points - t) @ R  # R^T (p - t)
    z = cam[:, 2]
    seen = np.zeros(len(points), dtype=bool)
    front = np.flatnonzero(z > 1e-6)
    u = intrinsics.fx * cam[front, 0] / z[front] + intrinsics.cx
    v = intrinsics.fy * cam[front, 1] / z[front] + intrinsics.cy
    inside = (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    idx = front[inside]
    d = depth[v[inside].astype(int), u[inside].astype(int)]
    seen[idx] = np.isfinite(d) & (np.abs(z[idx] - d) <= tolerance)
    return seen


def random_poses(robot: Robot, bounds_min, bounds_max, count: int, rng: np.random.Generator,
                 max_tries: int = 50) -> np.ndarray:
    """[count, 4, 4] poses at free positions uniform in the box, uniformly random orientations."""
    lo, hi = np.asarray(bounds_min, dtype=np.float64), np.asarray(bounds_max, dtype=np.float64)
    positions: list[np.ndarray] = []
    for _ in range(max_tries):
        candidates = rng.uniform(lo, hi, size=(count, 3))
        positions.extend(candidates[robot.positions_are_free(candidates)])
        if len(positions) >= count:
            break
    if len(positions) < count:
        raise ValueError(f"found only {len(positions)} free positions in the box after {max_tries} rounds")
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=rng).as_matrix()
    poses[:, :3, 3] = np.asarray(positions[:count])
    return poses


def select_novel_views(
    sensor: DepthSensor,
    robot: Robot,
    gt_points: np.ndarray,
    bounds_min,
    bounds_max,
    tolerance: float,
    seed: int = 0,
    n_views: int = N_VIEWS,
    candidates: int = CANDIDATES_PER_ROUND,
    intrinsics: Intrinsics | None = None,
) -> NovelViews:
    """The submodular greedy selection of ``n_views`` views (module docstring), reproducible from
    ``seed``. ``tolerance``: depth agreement for a point to count as seen (the coverage epsilon)."""
    rng = np.random.default_rng(seed)
    intrinsics = intrinsics or sensor.intrinsics.scaled(0.25)
    points = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    taken = np.zeros(len(points), dtype=bool)
    poses, seen = [], []
    for _ in range(n_views):
        pool = random_poses(robot, bounds_min, bounds_max, candidates, rng)
        masks = [points_seen(sensor, pose, points, intrinsics, tolerance) for pose in pool]
        best = int(np.argmax([int((m & ~taken).sum()) for m in masks]))
        poses.append(pool[best])
        seen.append(masks[best])
        taken |= masks[best]
    return NovelViews(np.stack(poses), np.stack(seen))
