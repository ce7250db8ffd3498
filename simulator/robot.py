"""The simulated robot's safety layer: it moves only along collision-free segments (DESIGN §8).

A real robot has a safety controller; ours checks each move against the true mesh with Embree rays
(no slow distance queries): the segment must not cross the surface, and the end point must keep
``clearance`` metres from it and must not lie inside a closed solid.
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
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n, k = len(points), len(PROBE_DIRECTIONS)
        origins = np.repeat(points, k, axis=0)
        directions = np.tile(PROBE_DIRECTIONS, (n, 1))
        t, prim = self.caster.cast(origins, directions)
        t, prim = t.reshape(n, k), prim.reshape(n, k)
        too_close = np.any(t <= self.clearance, axis=1)
        hit = prim >= 0
        normals = self.caster.face_normals[np.maximum(prim, 0)]
        back = hit & (np.einsum("nkj,kj->nk", normals, PROBE_DIRECTIONS) > 0)
        inside = back.sum(axis=1) * 2 > np.maximum(hit.sum(axis=1), 1)
        return ~(too_close | inside)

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
