"""Ray-cast depth camera against a triangle mesh, through Embree (DESIGN §8).

One :class:`RayCaster` (the Embree scene of a mesh) serves both the depth sensor and the robot's
collision checks, so the BVH is built once per scene.

Conventions (DESIGN §3): world Z up, metres; camera OpenCV (+X right, +Y down, +Z forward); poses are
4x4 camera-to-world float64; depth is float32 z-depth in metres, shape (H, W), ``+inf`` where the
sensor gets no return (the ray misses, or the hit is beyond the sensor range).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import trimesh

from magician.schemas import DEFAULT_SENSOR_INTRINSICS, Intrinsics, pixel_rays

# Rays per Embree call: bounds the temporary float32 arrays (~12 bytes per ray each) on huge batches.
_MAX_RAYS_PER_CALL = 1 << 21


def require_embree() -> None:
    """Raise ``RuntimeError`` unless trimesh can use Embree (the embreex package)."""
    if not trimesh.ray.has_embree:
        raise RuntimeError(
            "the simulator needs Embree ray casting: `pip install embreex` "
            "(trimesh's pure-Python fallback is thousands of times slower)"
        )


class RayCaster:
    """First-hit ray queries against one mesh.

    The Embree scene is built directly (rather than through ``trimesh.ray.ray_pyembree``) for two
    reasons: the robust flag, which stops rays leaking through shared triangle edges (a leak would
    let the sensor see through a wall), and hit parameters in metres (trimesh's wrapper rescales
    the scene, so its ``tfar`` is in scaled units). Vertices are shifted to the mesh's minimum
    corner because Embree works in float32: that keeps precision for meshes far from the origin.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        require_embree()
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        if len(mesh.faces) == 0:
            raise ValueError("cannot ray-cast an empty mesh")
        self.mesh = mesh
        self.origin = np.asarray(mesh.bounds[0], dtype=np.float64)
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self._scene = rtcore_scene.EmbreeScene(robust=True)
        TriangleMesh(
            scene=self._scene,
            vertices=(np.asarray(mesh.vertices, dtype=np.float64) - self.origin).astype(np.float32),
            indices=np.asarray(mesh.faces, dtype=np.int32),
        )

    def cast(
        self, origins: np.ndarray, directions: np.ndarray, max_t: Optional[np.ndarray | float] = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each ray ``origins + t * directions``, ``t`` in ``(0, max_t]``.

        Args:
            origins: [N, 3] world metres.
            directions: [N, 3], any non-zero length: ``t`` is measured in units of that length.
            max_t: scalar or [N] upper bound on ``t`` (default: unbounded).

        Returns:
            ``t`` [N] float64 (``+inf`` where nothing is hit within ``max_t``) and the hit triangle
            index [N] int64 (``-1`` on a miss).
        """
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        n = len(origins)
        limits = None
        if max_t is not None:
            limits = np.broadcast_to(np.asarray(max_t, dtype=np.float64), (n,))
        t_out = np.full(n, np.inf)
        prim_out = np.full(n, -1, dtype=np.int64)
        for start in range(0, n, _MAX_RAYS_PER_CALL):
            sl = slice(start, min(n, start + _MAX_RAYS_PER_CALL))
            o = (origins[sl] - self.origin).astype(np.float32)
            d = directions[sl].astype(np.float32)
            kwargs = {}
            if limits is not None:
                kwargs["dists"] = np.minimum(limits[sl], np.finfo(np.float32).max).astype(np.float32)
            result = self._scene.run(o, d, output=1, **kwargs)
            prim = result["primID"].astype(np.int64)
            hit = prim >= 0
            t_out[sl] = np.where(hit, result["tfar"].astype(np.float64), np.inf)
            prim_out[sl] = prim
        return t_out, prim_out


class DepthSensor:
    """Pinhole z-depth camera, ray cast with Embree.

    Args:
        mesh: the scene (need not be watertight).
        intrinsics: default camera for :meth:`render` (456x256, 60 degrees vertical FOV).
        max_range: z-depth beyond which the sensor reports no return, metres.
        caster: an existing :class:`RayCaster` of the same mesh, to share its BVH.
    """

    def __init__(
        self,
        mesh: trimesh.Trimesh,
        intrinsics: Intrinsics = DEFAULT_SENSOR_INTRINSICS,
        max_range: float = 40.0,
        caster: Optional[RayCaster] = None,
    ):
        if not max_range > 0:
            raise ValueError(f"max_range must be positive, got {max_range}")
        self.caster = caster if caster is not None else RayCaster(mesh)
        self.intrinsics = intrinsics
        self.max_range = float(max_range)
        self._ray_cache: dict[Intrinsics, np.ndarray] = {}

    def _camera_rays(self, intrinsics: Intrinsics) -> np.ndarray:
        """Camera-frame rays [H*W, 3] with z = 1 (see ``pixel_rays``), cached per intrinsics."""
        rays = self._ray_cache.get(intrinsics)
        if rays is None:
            rays = pixel_rays(intrinsics).reshape(-1, 3)
            self._ray_cache[intrinsics] = rays
        return rays

    def render(self, T_wc: np.ndarray, intrinsics: Optional[Intrinsics] = None) -> np.ndarray:
        """Z-depth image (H, W) float32 metres from camera-to-world pose ``T_wc`` (4x4)."""
        return self.render_many(np.asarray(T_wc, dtype=np.float64)[None], intrinsics)[0]

    def render_many(self, poses: np.ndarray, intrinsics: Optional[Intrinsics] = None) -> np.ndarray:
        """Z-depth images (B, H, W) float32 for poses (B, 4, 4), all rays in one Embree call.

        The camera rays have z = 1 in the camera frame, so the hit parameter ``t`` along the
        rotated ray *is* the z-depth: no cosine correction, and capping ``t`` at ``max_range``
        caps the z-depth exactly.
        """
        K = intrinsics or self.intrinsics
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        rays = self._camera_rays(K)
        directions = np.einsum("bij,nj->bni", poses[:, :3, :3], rays).reshape(-1, 3)
        origins = np.repeat(poses[:, :3, 3], len(rays), axis=0)
        t, _ = self.caster.cast(origins, directions, max_t=self.max_range)
        return t.astype(np.float32).reshape(len(poses), K.height, K.width)

    def first_hit_distance(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Euclidean distance (metres) to the first surface along each ray, ``+inf`` on a miss.

        ``origins`` and ``directions`` are [N, 3]; directions need not be unit. Not limited by
        ``max_range``: this is geometry, not the sensor.
        """
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        t, _ = self.caster.cast(origins, unit)
        return t
