"""The wheeled robot's body as a vertical cylinder, checked against the true mesh with FCL.

A wheeled base is a column from just above the floor up to its camera, not a ball round the camera:
a ball at 1.4 m drives straight under a table top at 0.75 m. The indoor benchmarks' robots are
cylinders, so ours is one too.

A horizontal move sweeps the cylinder into a stadium prism: a box as long as the move and as wide
as the body, capped by the cylinder at both ends. Its union with the two end cylinders is that
swept volume exactly, so three discrete FCL collisions against the mesh's bounding-volume
hierarchy decide a move, exact and not sampled. FCL (python-fcl, the Flexible Collision Library) is
maintained and fast: about 0.04 ms a move on the indoor floors, less than the exact capsule test it
replaces (``python bench/robot_body_cost.py`` measures both).
"""

from __future__ import annotations

import numpy as np
import trimesh

GROUND_CLEARANCE = 0.05
"""Metres between the floor and the body's bottom: the floor itself must not count as an obstacle,
and a real base clears a door sill or a cable."""


def _fcl():
    try:
        import fcl
    except ImportError as exc:  # pragma: no cover - part of the [sim] extra
        raise ImportError("the wheeled robot's cylinder body needs python-fcl: pip install 'magician[sim]'") from exc
    return fcl


class CylinderBody:
    """A vertical cylinder of ``radius`` spanning ``bottom``..``top`` (world z, metres), at any (x, y).

    Args:
        mesh: the scene (its triangles go into one FCL bounding-volume hierarchy).
        radius: the body's radius, metres.
        bottom, top: z of the body's bottom and top faces, metres (``bottom < top``).
    """

    def __init__(self, mesh: trimesh.Trimesh, radius: float, bottom: float, top: float):
        if not radius > 0:
            raise ValueError(f"body radius must be > 0 metres, got {radius}")
        if not top > bottom:
            raise ValueError(f"body top ({top} m) must be above its bottom ({bottom} m)")
        fcl = _fcl()
        self.radius, self.bottom, self.top = float(radius), float(bottom), float(top)
        model = fcl.BVHModel()
        model.beginModel(len(mesh.vertices), len(mesh.faces))
        model.addSubModel(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32))
        model.endModel()
        self._mesh = fcl.CollisionObject(model, fcl.Transform())
        self._request = fcl.CollisionRequest()

    @property
    def height(self) -> float:
        return self.top - self.bottom

    def _hits(self, shape, rotation: np.ndarray | None, centre: np.ndarray) -> bool:
        fcl = _fcl()
        transform = fcl.Transform(centre) if rotation is None else fcl.Transform(rotation, centre)
        return bool(fcl.collide(fcl.CollisionObject(shape, transform), self._mesh, self._request, fcl.CollisionResult()))

    def segments_free(self, a: np.ndarray, b: np.ndarray, inflate: float = 0.0) -> np.ndarray:
        """Mask [N]: the body (its radius grown by ``inflate``) moved from ``a[i]`` to ``b[i]`` ([N, 3];
        only x and y count) touches no triangle. ``a == b`` tests the body standing there."""
        fcl = _fcl()
        a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
        radius = self.radius + float(inflate)
        z = 0.5 * (self.bottom + self.top)
        cylinder = fcl.Cylinder(radius, self.height)
        free = np.ones(len(a), dtype=bool)
        for i, (p, q) in enumerate(zip(a[:, :2], b[:, :2])):
            if self._hits(cylinder, None, np.array([p[0], p[1], z])):
                free[i] = False
                continue
            d = q - p
            length = float(np.hypot(*d))
            if length < 1e-9:
                continue
            c, s = d / length
            rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            mid = 0.5 * (p + q)
            free[i] = not (self._hits(fcl.Box(length, 2.0 * radius, self.height), rotation, np.array([mid[0], mid[1], z]))
                           or self._hits(cylinder, None, np.array([q[0], q[1], z])))
        return free
