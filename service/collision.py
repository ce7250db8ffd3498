"""Map-based collision test for planned moves: no ground truth, ever (DESIGN §6).

A move is rejected when its segment passes within ``radius`` of an obstacle point: an observed
surface point or the centre of an occupied Imagined Gaussian. The test is exact point-to-segment
distance on the candidates a KD-tree returns, so it never misses a point between samples.

A move the robot was sent but did not make (its safety layer refused it) is evidence of an
obstacle the map has not seen, usually a wall the camera was not facing. It blocks that segment
both ways and adds a *refusal wall*: obstacle points on a square perpendicular to the move at its
target, one move length either side. Without the wall the planner would find the same unseen wall
again from every neighbouring pose (castle start 1: four refusals in a row along one wall).
"""

from __future__ import annotations

import itertools
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree


class CollisionChecker:
    """Obstacle points [M, 3] (world metres), a clearance radius (metres), and segments the robot
    is known not to pass (moves it was sent but did not make), blocked both ways."""

    def __init__(self, points: np.ndarray, radius: float, blocked_segments: Sequence[tuple[np.ndarray, np.ndarray]] = ()):
        self.radius = float(radius)
        walls = [refusal_wall(a, b, self.radius) for a, b in blocked_segments]
        self.points = np.concatenate([np.asarray(points, dtype=np.float64).reshape(-1, 3), *walls])
        self.tree = cKDTree(self.points) if len(self.points) else None
        self.blocked = {_segment_key(a, b) for a, b in blocked_segments}
        self.blocked |= {_segment_key(b, a) for a, b in blocked_segments}

    def segments_free(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """bool [K]: whether each segment start -> end keeps ``radius`` from every obstacle.

        A point already closer than ``radius`` to the start only blocks a move that brings the
        robot closer to it still, so a robot that finds itself too close can always back away; a
        pure rotation (start == end) is therefore always free.
        """
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
        ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
        free = np.ones(len(starts), dtype=bool)
        if self.blocked:
            free &= [_segment_key(a, b) not in self.blocked for a, b in zip(starts, ends)]
        lengths = np.linalg.norm(ends - starts, axis=1)
        todo = np.flatnonzero(free & (lengths >= 1e-9))
        if self.tree is None or len(todo) == 0:
            return free
        # All segments in one k-d query and one vectorised distance test (a query per segment cost
        # ~20 us of call overhead, ~800 segments a plan).
        a, b, length = starts[todo], ends[todo], lengths[todo]
        near = self.tree.query_ball_point((a + b) / 2.0, length / 2.0 + self.radius)
        counts = np.fromiter(map(len, near), dtype=np.intp, count=len(near))
        if counts.sum() == 0:
            return free
        segment = np.repeat(np.arange(len(todo)), counts)
        p = self.points[np.fromiter(itertools.chain.from_iterable(near), dtype=np.intp, count=int(counts.sum()))]
        a, ab = a[segment], (b - a)[segment]
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / length[segment] ** 2, 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
        closer = d < np.linalg.norm(p - a, axis=1) - 1e-9
        blocked = np.bincount(segment[(d < self.radius) & closer], minlength=len(todo)) > 0
        free[todo[blocked]] = False
        return free


def refusal_wall(start: np.ndarray, target: np.ndarray, radius: float) -> np.ndarray:
    """[K, 3] points every ``radius / 2`` metres (so no segment slips between them) on the square of
    half-width ``|target - start|`` through ``target``, perpendicular to the move."""
    start, target = np.asarray(start, dtype=np.float64), np.asarray(target, dtype=np.float64)
    move = target - start
    length = float(np.linalg.norm(move))
    if length < 1e-9:
        return np.zeros((0, 3))
    axis = move / length
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    steps = np.linspace(-length, length, int(np.ceil(2 * length / (radius / 2.0))) + 1)
    a, b = np.meshgrid(steps, steps, indexing="ij")
    return target + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v


def _segment_key(a: np.ndarray, b: np.ndarray) -> tuple:
    """Hashable key of a directed segment, to the millimetre (grid poses repeat exactly)."""
    return tuple(np.round(np.concatenate([a, b]), 3).tolist())
