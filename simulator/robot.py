"""The simulated robot's safety layer: it moves only along collision-free segments (DESIGN §8).

A real robot has a safety controller; ours checks each move against the true mesh.

- :class:`Robot` (the drone) uses Embree rays (no distance queries): the segment must not cross the
  surface, and the end point must keep ``clearance`` metres from it and must not lie inside a
  closed solid.
- :class:`PlanarRobot` (a wheeled robot) is a vertical cylinder from just above the floor to the
  camera (:mod:`.robot_body`, FCL) swept along the move; or, with ``body="sphere"``, a sphere round
  the camera centre swept into a capsule. Turning in place is always allowed.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import trimesh

from .sensor import RayCaster


def _probe_directions() -> np.ndarray:
    """The 26 unit directions to the neighbours of a cell in a 3x3x3 block: axes, edges, corners."""
    steps = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
    steps = steps[np.any(steps != 0, axis=1)].astype(np.float64)
    return steps / np.linalg.norm(steps, axis=1, keepdims=True)


PROBE_DIRECTIONS = _probe_directions()
"""[26, 3] unit directions used for the clearance and inside tests."""


class Robot:
    """Collision checks against the true mesh, and a count of the moves it refused.

    Args:
        mesh: the scene.
        clearance: metres the camera centre must keep from the surface after a move.
        caster: an existing :class:`RayCaster` of the same mesh (e.g. the sensor's), to share the BVH.
    """

    def __init__(self, mesh: trimesh.Trimesh, clearance: float = 0.5, caster: Optional[RayCaster] = None):
        if clearance < 0:
            raise ValueError(f"clearance must be >= 0, got {clearance}")
        self.caster = caster if caster is not None else RayCaster(mesh)
        self.clearance = float(clearance)
        self.refused_moves = 0
        self.accepted_moves = 0

    def positions_are_free(self, points: np.ndarray) -> np.ndarray:
        """Mask [N] of the points [N, 3] that keep ``clearance`` from the surface and are outside solids.

        Clearance is probed along the 26 :data:`PROBE_DIRECTIONS`, which are never more than ~28
        degrees from any direction: a plane nearer than ``0.88 * clearance`` is always caught, one
        between that and ``clearance`` may slip between two probes. "Inside" is decided from the same rays cast without a length limit: a ray from
        inside a closed solid first meets a face from behind (its outward normal points along the
        ray); the point counts as inside when most rays that hit something hit a back face. That
        tolerates open meshes and overlapping primitives, where a single ray can mislead.
        """
        t, inside = self._probe(points)
        too_close = np.any(t <= self.clearance, axis=1)
        return ~(too_close | inside)

    def _probe(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cast the 26 probe rays from each point [N, 3]: hit distances [N, 26] (inf on a miss) and
        the "inside a closed solid" mask [N] (see :meth:`positions_are_free`)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n, k = len(points), len(PROBE_DIRECTIONS)
        origins = np.repeat(points, k, axis=0)
        directions = np.tile(PROBE_DIRECTIONS, (n, 1))
        t, prim = self.caster.cast(origins, directions)
        t, prim = t.reshape(n, k), prim.reshape(n, k)
        hit = prim >= 0
        normals = self.caster.face_normals[np.maximum(prim, 0)]
        back = hit & (np.einsum("nkj,kj->nk", normals, PROBE_DIRECTIONS) > 0)
        inside = back.sum(axis=1) * 2 > np.maximum(hit.sum(axis=1), 1)
        return t, inside

    def position_is_free(self, p: np.ndarray) -> bool:
        """True when the point ``p`` [3] is a safe camera position (see :meth:`positions_are_free`)."""
        return bool(self.positions_are_free(np.asarray(p, dtype=np.float64)[None])[0])

    def segment_is_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when the straight move ``a`` -> ``b`` (world [3]) crosses no surface and ends free."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if np.linalg.norm(b - a) > 0:
            # direction b - a with t <= 1 is exactly the segment; no normalisation needed
            t, _ = self.caster.cast(a[None], (b - a)[None], max_t=1.0)
            if np.isfinite(t[0]):
                return False
        return self.position_is_free(b)

    def free_fraction(self, a: np.ndarray, b: np.ndarray, samples: int = 16, iterations: int = 8) -> float:
        """How far along the move ``a`` -> ``b`` (a fraction in [0, 1]) the way is clear: the robot
        could move to ``a + f (b - a)`` without being refused. 1 when the whole move is free; else the
        first of ``samples`` even prefixes that is refused, refined by ``iterations`` bisection steps
        (a resolution of 1 / (samples * 2**iterations)). A refused robot reports it so the planner
        knows where the obstacle it has not mapped is. About 25 segment tests: only for refusals."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if self.segment_is_free(a, b):
            return 1.0
        lo, hi = 0.0, 1.0
        for f in np.linspace(0.0, 1.0, samples + 1)[1:-1]:
            if not self.segment_is_free(a, a + f * (b - a)):
                hi = float(f)
                break
            lo = float(f)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.segment_is_free(a, a + mid * (b - a)) else (lo, mid)
        return lo

    def try_move(self, T_from: np.ndarray, T_to: np.ndarray) -> bool:
        """Whether the robot may move from pose ``T_from`` to ``T_to`` (4x4); counts refusals.

        Only the camera centre is checked: a rotation in place is free if the position is.
        """
        ok = self.segment_is_free(np.asarray(T_from)[:3, 3], np.asarray(T_to)[:3, 3])
        if ok:
            self.accepted_moves += 1
        else:
            self.refused_moves += 1
        return ok


# ---------------------------------------------------------------- exact distances (planar robot)

_EPS = 1e-12


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", u, v)


def _ratio(num: np.ndarray, den: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``num / den`` where ``ok``, else 0."""
    return np.divide(num, den, out=np.zeros_like(num), where=ok)


def segment_segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Exact distance [N] between the segments ``p0 p1`` and ``q0 q1`` (all [N, 3], metres).

    The closest pair by clamped parameters (Ericson, *Real-Time Collision Detection*, 5.1.9);
    degenerate segments (points) and parallel segments are handled.
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    b, c = _dot(d1, d2), _dot(d1, r)
    denom = a * e - b * b
    # s on the first segment from the unclamped closest pair (0 when parallel or degenerate) ...
    s = np.clip(_ratio(b * f - c * e, denom, denom > _EPS * np.maximum(a * e, _EPS)), 0.0, 1.0)
    t = _ratio(b * s + f, e, e > _EPS)
    # ... then t clamped to the second segment and s recomputed for that t when needed
    redo = (t < 0.0) | (t > 1.0) | (e <= _EPS)
    t = np.clip(t, 0.0, 1.0)
    s = np.where(redo, np.clip(_ratio(b * t - c, a, a > _EPS), 0.0, 1.0), s)
    return np.linalg.norm(p0 + d1 * s[:, None] - (q0 + d2 * t[:, None]), axis=1)


def segment_triangle_distance(a: np.ndarray, b: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact distance [N] between the segments ``a b`` ([N, 3] each) and ``triangles`` [N, 3, 3].

    The minimum over: both end points to the triangle, the point where the segment pierces the
    triangle's plane (0 when it pierces the triangle), and the segment to each triangle edge.
    Each candidate is the distance between a point of the segment and a point of the triangle,
    and the closest pair of two disjoint convex sets always has one of these forms, so the
    minimum is exact. ``a == b`` gives the point-to-triangle distance.
    """
    from trimesh.triangles import closest_point

    v0, v1, v2 = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    dist = np.minimum(np.linalg.norm(closest_point(triangles, a) - a, axis=1),
                      np.linalg.norm(closest_point(triangles, b) - b, axis=1))
    normal = np.cross(v1 - v0, v2 - v0)
    sa, sb = _dot(normal, a - v0), _dot(normal, b - v0)
    pierce = np.flatnonzero(sa * sb < 0.0)
    if len(pierce):
        x = a[pierce] + (sa[pierce] / (sa[pierce] - sb[pierce]))[:, None] * (b[pierce] - a[pierce])
        dist[pierce] = np.minimum(dist[pierce], np.linalg.norm(closest_point(triangles[pierce], x) - x, axis=1))
    for e0, e1 in ((v0, v1), (v1, v2), (v2, v0)):
        dist = np.minimum(dist, segment_segment_distance(a, b, e0, e1))
    return dist


class PlanarRobot(Robot):
    """A wheeled robot: with ``body="cylinder"`` (what scene specs build, see
    :class:`~.scenes.spec.PlanarRobotSpec`) a vertical cylinder of ``radius`` from just above the floor
    (``bottom``) up to ``radius`` above the camera; with ``body="sphere"`` (this class's default, the
    body before issue 12) a sphere of ``radius`` round the camera centre.

    **Cylinder.** A move sweeps the column horizontally; :class:`~.robot_body.CylinderBody` decides it
    exactly with FCL. A table is an obstacle whatever its height, as for a real base; a gap narrower
    than ``2 * radius`` is never driven through.

    **Sphere.** A move from ``a`` to ``b`` sweeps the sphere along the segment, a capsule. It is
    refused exactly when some triangle of the true mesh comes closer than ``radius`` to the segment
    (which includes crossing a wall, and ending inside a solid, whose surface the segment then
    crosses). The test is exact, not sampled: triangles whose bounding box is within ``radius`` of
    the segment's bounding box are candidates, and their exact segment-triangle distance decides
    (:func:`segment_triangle_distance`). Only what reaches within ``radius`` of the camera height
    counts: a low table whose top is further than ``radius`` below the camera does not block it.

    Turning in place (same position) is always allowed: the robot already stands there.

    Args:
        mesh: the scene.
        radius: metres the body keeps from the surface along every move.
        caster: an existing :class:`RayCaster` of the same mesh (used for the "inside a solid" test
            of :meth:`positions_are_free`).
        body: ``"cylinder"`` or ``"sphere"``.
        bottom: cylinder only: z of the body's bottom, metres (the floor plus
            :data:`~.robot_body.GROUND_CLEARANCE`); required for a cylinder.
        camera_height: cylinder only: the camera's z; the body's top is ``radius`` above it.
    """

    MAX_PAIRS = 1 << 20
    """Candidate (segment, triangle) pairs evaluated per numpy batch (bounds temporary memory)."""

    def __init__(self, mesh: trimesh.Trimesh, radius: float = 0.3, caster: Optional[RayCaster] = None,
                 body: str = "sphere", bottom: Optional[float] = None, camera_height: Optional[float] = None):
        if not radius > 0:
            raise ValueError(f"robot radius must be > 0 metres, got {radius}")
        if body not in ("cylinder", "sphere"):
            raise ValueError(f"robot body must be 'cylinder' or 'sphere', got {body!r}")
        super().__init__(mesh, clearance=radius, caster=caster)
        self.radius = float(radius)
        self.body = body
        self._triangles = np.asarray(mesh.triangles, dtype=np.float64)
        self._lo = self._triangles.min(axis=1)
        self._hi = self._triangles.max(axis=1)
        self._cylinder = None
        if body == "cylinder":
            if bottom is None or camera_height is None:
                raise ValueError("a cylinder body needs its bottom and the camera height (world z, metres)")
            from .robot_body import CylinderBody

            self._cylinder = CylinderBody(mesh, radius, float(bottom), float(camera_height) + radius)

    def distances(self, a: np.ndarray, b: Optional[np.ndarray] = None, reach: Optional[float] = None) -> np.ndarray:
        """Exact distance [N] from each segment ``a[i] b[i]`` (or point ``a[i]``) to the mesh, metres.

        Args:
            a: [N, 3] segment starts (or points).
            b: [N, 3] segment ends; default ``a`` (point distances).
            reach: only distances up to this are computed exactly; farther ones are ``+inf``
                (default: ``radius``). Bounds the candidate triangles.
        """
        a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
        b = a if b is None else np.asarray(b, dtype=np.float64).reshape(-1, 3)
        reach = self.radius if reach is None else float(reach)
        out = np.full(len(a), np.inf)
        lo, hi = np.minimum(a, b) - reach, np.maximum(a, b) + reach
        # chunks of segments so that the [chunk, F] overlap matrix stays small
        chunk = max(1, self.MAX_PAIRS // max(1, len(self._triangles)))
        for start in range(0, len(a), chunk):
            sl = slice(start, min(len(a), start + chunk))
            overlap = np.all((self._lo[None] <= hi[sl, None]) & (self._hi[None] >= lo[sl, None]), axis=2)
            seg, tri = np.nonzero(overlap)
            if len(seg) == 0:
                continue
            seg += start
            d = segment_triangle_distance(a[seg], b[seg], self._triangles[tri])
            np.minimum.at(out, seg, np.where(d <= reach, d, np.inf))
        return out

    def clear_of(self, points: np.ndarray, margin: float) -> np.ndarray:
        """Mask [N]: the body standing at each point [N, 3], grown by ``margin`` metres, touches nothing
        (a cheap sufficient test for every move shorter than ``margin``)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self._cylinder is not None:
            return self._cylinder.segments_free(points, points, inflate=margin)
        return self.distances(points, reach=self.radius + margin) >= self.radius + margin

    def positions_are_free(self, points: np.ndarray) -> np.ndarray:
        """Mask [N]: the body at the points [N, 3] touches no surface (exact) and they are outside solids."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        free = self.segments_are_free(points, points)
        if free.any():
            _, inside = self._probe(points[free])
            free[np.flatnonzero(free)[inside]] = False
        return free

    def segments_are_free(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Mask [N]: the body swept along each segment ``a[i] b[i]`` touches no triangle."""
        if self._cylinder is not None:
            return self._cylinder.segments_free(a, b)
        return self.distances(a, b) >= self.radius

    def segment_is_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when the body swept from ``a`` to ``b`` touches nothing (exact)."""
        return bool(self.segments_are_free(np.asarray(a)[None], np.asarray(b)[None])[0])

    def try_move(self, T_from: np.ndarray, T_to: np.ndarray) -> bool:
        """Whether the robot may drive from pose ``T_from`` to ``T_to`` (4x4); counts refusals.

        A turn in place (same camera centre) is always allowed; a translation needs a free capsule.
        """
        a, b = np.asarray(T_from)[:3, 3], np.asarray(T_to)[:3, 3]
        ok = bool(np.linalg.norm(b - a) <= 1e-9) or self.segment_is_free(a, b)
        if ok:
            self.accepted_moves += 1
        else:
            self.refused_moves += 1
        return ok
