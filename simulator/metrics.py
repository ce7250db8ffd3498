"""Coverage metrics (DESIGN §8): coverage curve, AUC and final coverage.

Coverage at step t is the fraction of ground-truth points that lie within ``epsilon`` metres of a
point observed up to step t. A step's curve value counts everything observed up to and including it.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree


class CoverageTracker:
    """Incremental coverage of a fixed ground-truth point set.

    Each :meth:`update` looks only at the new points, and only at the ground-truth points that are
    still uncovered, so the cost of a step does not grow with the number of past frames.

    A ground-truth point is covered when its distance to an observed point is **<= epsilon**
    (inclusive: a point exactly ``epsilon`` away counts).

    Args:
        gt_points: [M, 3] ground-truth surface points, metres.
        epsilon: coverage radius, metres (> 0).
    """

    def __init__(self, gt_points: np.ndarray, epsilon: float):
        gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
        if len(gt) == 0:
            raise ValueError("coverage needs at least one ground-truth point")
        if not epsilon > 0:
            raise ValueError(f"epsilon must be positive, got {epsilon}")
        self.gt_points = gt
        self.epsilon = float(epsilon)
        self._covered = np.zeros(len(gt), dtype=bool)

    def update(self, points: np.ndarray) -> float:
        """Mark the ground-truth points within ``epsilon`` of any of ``points`` [K, 3]; return coverage."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        todo = np.flatnonzero(~self._covered)
        if len(pts) and len(todo):
            # Only uncovered points within epsilon of the frame's bounding box can be reached (exact).
            near = np.all((self.gt_points[todo] >= pts.min(0) - self.epsilon)
                          & (self.gt_points[todo] <= pts.max(0) + self.epsilon), axis=1)
            todo = todo[near]
        if len(pts) and len(todo):
            tree = cKDTree(pts, leafsize=32, balanced_tree=False, compact_nodes=False)  # build 3x faster on ~100k frame points, same answers
            # cKDTree's bound is strict (distance < r); nudging r up by one ulp makes the test <= epsilon.
            bound = np.nextafter(self.epsilon, np.inf)
            dist, _ = tree.query(self.gt_points[todo], k=1, distance_upper_bound=bound, workers=-1)
            self._covered[todo[dist <= self.epsilon]] = True
        return self.coverage

    @property
    def coverage(self) -> float:
        """Covered fraction of the ground truth, in [0, 1]."""
        return float(self._covered.mean())

    @property
    def covered(self) -> np.ndarray:
        """[M] bool mask of covered ground-truth points (a copy)."""
        return self._covered.copy()


def auc(curve: Sequence[float]) -> float:
    """Area under a coverage curve over steps 0..T, divided by T (trapezoid rule, unit steps).

    ``curve`` holds T + 1 values (step 0 is the start pose's frame). With a single value (T = 0)
    there is no interval to integrate: the AUC is that value, the limit of a constant curve.
    """
    values = np.asarray(curve, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        raise ValueError("a coverage curve needs at least one value")
    if len(values) == 1:
        return float(values[0])
    return float(np.trapezoid(values) / (len(values) - 1))


def final_coverage(curve: Sequence[float]) -> float:
    """Coverage at the last step T of the curve."""
    values = np.asarray(curve, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        raise ValueError("a coverage curve needs at least one value")
    return float(values[-1])
