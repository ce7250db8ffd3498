"""Map-based collision test for planned moves: no ground truth, ever (DESIGN §6).

A move is rejected when its segment passes within ``radius`` of an obstacle point: an observed
surface point or the centre of an occupied Imagined Gaussian. The test is exact point-to-segment
distance on the candidates a KD-tree returns, so it never misses a point between samples.

A move the robot was sent but did not make (its safety layer refused it) is evidence of an
obstacle the map has not seen. It blocks that segment both ways and adds a *refusal patch*:
obstacle points on a small disc across the move, :data:`PATCH_RADIUS` collision radii wide, where
the robot was stopped (see :meth:`Refusal.obstacle_centre`). The patch keeps the planner from
driving into the same spot from another pose. It is deliberately small: an earlier square wall one
move length wide boxed the robot in on coarse grids (14-17 m moves, two refusals, 94 steps of
rotating in place), since it blocked the moves of every neighbouring pose as well. Only two
refusals side by side on a drone grow it (:data:`WALL_REACH`): then the surface between them is
evidence, and the same move beside them is closed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Sequence, Union

import numpy as np
from scipy.spatial import cKDTree

PATCH_RADIUS = 1.5
"""Radius of a refusal patch, in collision radii: an obstacle the robot was stopped by is larger than
a point, but how much larger nothing says. The patch blocks the moves that pass within 2.5 radii of
its centre: the planner keeps off that spot, and on a coarse grid (moves of 3 radii and more) the
same move one pose to the side stays free."""
WALL_REACH = 1.5
"""Refusals of one wall: two refused moves of the same direction (within 10 degrees) whose obstacle
centres lie on one plane across the move (within a collision radius) and at most this many move
lengths apart sideways. Each refusal's patch then reaches as far sideways as its farthest partner,
plus its own :data:`PATCH_RADIUS`. One refusal says a spot is blocked; two side by side say the
surface between them is, and the planner that only sees spots walks along a shelf floor the map
never observed, refused at every cell (a warehouse pod, 24 refusals in 60 steps). A drone only: a
wheeled robot meets walls with doorways in them, and its refusals stay spots."""
PATCH_OFFSET = 1.5
"""The patch stands this many collision radii beyond where the robot was stopped: the planner keeps
one radius from an obstacle, and the extra half keeps a move sideways from the stop point free of
rounding (it passes the patch at more than one radius)."""


@dataclass(frozen=True, eq=False)
class Refusal:
    """A move the robot was sent and did not make, and what it said of where it was stopped.

    ``start``, ``target``: camera centres [3] of the move, world metres. ``travelled``: the clear
    fraction of the move, from the robot's report; ``contact`` [3]: where it met the obstacle. A
    robot that said neither was stopped before it left, as far as the planner knows.
    """

    start: np.ndarray
    target: np.ndarray
    travelled: float | None = None
    contact: np.ndarray | None = None

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.asarray(self.target, dtype=np.float64) - np.asarray(self.start, dtype=np.float64)))

    def obstacle_centre(self, radius: float) -> np.ndarray:
        """Where the unseen obstacle is taken to be: the contact point if the robot gave one; else
        :data:`PATCH_OFFSET` radii beyond where it was stopped (``start + travelled * move``), never
        beyond the target. Without a fraction the obstacle may lie anywhere along the segment; the
        segment itself is blocked, and the patch goes where it matters for the robot's next moves,
        just ahead of the start (the earliest place the obstacle can be)."""
        if self.contact is not None:
            return np.asarray(self.contact, dtype=np.float64)
        start, target = np.asarray(self.start, dtype=np.float64), np.asarray(self.target, dtype=np.float64)
        length = self.length
        if length < 1e-9:
            return start
        along = min(length, (self.travelled or 0.0) * length + PATCH_OFFSET * radius)
        return start + (target - start) * (along / length)


SegmentLike = Union[Refusal, tuple[np.ndarray, np.ndarray]]
"""A refused move: a :class:`Refusal`, or a bare (start, target) pair (nothing known of the stop)."""


class CollisionChecker:
    """Obstacle points [M, 3] (world metres), a clearance radius (metres), and the moves the robot
    was sent but did not make: each blocks its segment both ways and, with ``patches``, adds its
    refusal patch to the obstacle points (see the module doc).

    ``band`` (bottom, top) z makes the body a vertical cylinder of ``radius`` spanning that band (a
    wheeled robot from just above its floor to its camera): only obstacles inside the band count, at
    their horizontal distance. Without it the body is a sphere of ``radius`` round the camera centre.
    The cylinder is the same distance test with every point and segment flattened onto z = 0.
    """

    def __init__(self, points: np.ndarray, radius: float, blocked_segments: Sequence[SegmentLike] = (),
                 patches: bool = True, band: tuple[float, float] | None = None):
        self.radius = float(radius)
        self.band = None if band is None else (float(band[0]), float(band[1]))
        self.refusals = [r if isinstance(r, Refusal) else Refusal(*r) for r in blocked_segments]
        self.patches = bool(patches)
        reach = wall_reach(self.refusals, self.radius) if band is None else [0.0] * len(self.refusals)
        extra = [refusal_patch(r, self.radius, d) for r, d in zip(self.refusals, reach)] if patches else []
        self.n_patch_points = int(sum(len(e) for e in extra))
        points = np.concatenate([np.asarray(points, dtype=np.float64).reshape(-1, 3), *extra])
        if self.band is not None:
            points = points[(points[:, 2] >= self.band[0]) & (points[:, 2] <= self.band[1])]
            points = points * np.array([1.0, 1.0, 0.0])
        self.points = points
        self.tree = cKDTree(self.points) if len(self.points) else None
        self.blocked = {_segment_key(r.start, r.target) for r in self.refusals}
        self.blocked |= {_segment_key(r.target, r.start) for r in self.refusals}

    def is_refused(self, start: np.ndarray, end: np.ndarray) -> bool:
        """Whether ``start -> end`` is a refused move (either way)."""
        return _segment_key(start, end) in self.blocked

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
        if self.band is not None:
            flat = np.array([1.0, 1.0, 0.0])
            starts, ends = starts * flat, ends * flat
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


def wall_reach(refusals: Sequence[Refusal], radius: float) -> list[float]:
    """Per refusal, how far sideways (metres) its farthest partner on the same wall lies (0 without
    one; see :data:`WALL_REACH`)."""
    n = len(refusals)
    reach = [0.0] * n
    if n < 2:
        return reach
    moves = np.array([np.asarray(r.target, dtype=np.float64) - np.asarray(r.start, dtype=np.float64) for r in refusals])
    lengths = np.linalg.norm(moves, axis=1)
    axes = moves / np.maximum(lengths, 1e-12)[:, None]
    centres = np.array([r.obstacle_centre(radius) for r in refusals])
    for i in range(n):
        if lengths[i] < 1e-9:
            continue
        offset = centres - centres[i]
        across = offset @ axes[i]
        sideways = np.linalg.norm(offset - across[:, None] * axes[i], axis=1)
        partner = ((axes @ axes[i] > np.cos(np.radians(10.0))) & (np.abs(across) <= radius)
                   & (sideways <= WALL_REACH * lengths[i]) & (lengths >= 1e-9))
        partner[i] = False
        if partner.any():
            reach[i] = float(sideways[partner].max())
    return reach


def refusal_patch(refusal: Refusal, radius: float, reach: float = 0.0) -> np.ndarray:
    """[K, 3] points every ``radius / 2`` metres (so no segment slips between them) on the disc of
    radius ``PATCH_RADIUS * radius + reach`` through :meth:`Refusal.obstacle_centre`, across the
    move (``reach``: the sideways distance to the farthest refusal of the same wall, see
    :func:`wall_reach`)."""
    move = np.asarray(refusal.target, dtype=np.float64) - np.asarray(refusal.start, dtype=np.float64)
    length = float(np.linalg.norm(move))
    if length < 1e-9:
        return np.zeros((0, 3))
    axis = move / length
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    half = PATCH_RADIUS * radius + reach
    steps = np.linspace(-half, half, int(np.ceil(2 * half / (radius / 2.0))) + 1)
    a, b = (g.reshape(-1, 1) for g in np.meshgrid(steps, steps, indexing="ij"))
    disc = (a**2 + b**2 <= (half + 1e-9) ** 2).ravel()
    return (refusal.obstacle_centre(radius) + a * u + b * v)[disc]


def _segment_key(a: np.ndarray, b: np.ndarray) -> tuple:
    """Hashable key of a directed segment, to the millimetre (grid poses repeat exactly)."""
    return tuple(np.round(np.concatenate([a, b]), 3).tolist())
