"""Procedural scenes as unions of watertight parts, and the convex primitives they are built from.

A procedural scene is kept as its list of parts rather than only as one mesh because the
occupancy-training work needs an *exact* point-inside test as labels, and no boolean engine is
available to fuse parts into one clean solid. A union of closed parts gives both: the ray caster
sees the concatenated mesh (overlaps only add hidden faces), and ``contains`` is the union of the
per-part tests.

Almost every part is convex (or a union of known convex pieces), so its inside test is a set of
half-space inequalities taken from its own faces: exact with respect to the mesh that is ray cast,
not to the ideal shape it approximates. Anything else falls back to trimesh's ray test.

Conventions: world metres, Z up; outdoor scenes stand on a ground whose top is z = 0, indoor floors
have their floor top at z = 0. The generators live in :mod:`procedural_outdoor` and
:mod:`procedural_indoor`; this module holds what they share.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np
import trimesh

if TYPE_CHECKING:
    from .procedural_indoor import FloorPlan

SCENE_KINDS = ("outdoor", "indoor")
ROBOTS = ("drone", "planar")

# ---------------------------------------------------------------- parts


def face_planes(mesh: trimesh.Trimesh) -> np.ndarray:
    """Outward half-spaces [F, 4] ``(n, d)`` of a convex mesh: inside iff ``n . x <= d`` for every row.

    Coplanar triangles (a box face is two) give the same plane, so duplicates are dropped.
    """
    normals = np.asarray(mesh.face_normals, dtype=np.float64)
    offsets = np.einsum("ij,ij->i", normals, mesh.triangles[:, 0])
    planes = np.column_stack([normals, offsets])
    _, keep = np.unique(np.round(planes, 9), axis=0, return_index=True)
    return planes[np.sort(keep)]


def _inside_convex(points: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """[N] bool: points on the inner side of every plane (boundary counts as inside)."""
    return np.all(points @ planes[:, :3].T <= planes[:, 3], axis=1)


@dataclass(frozen=True, eq=False)
class Part:
    """One closed solid of a scene.

    ``pieces`` is a convex decomposition of exactly the volume ``mesh`` bounds, each piece as its
    half-spaces [F, 4]; ``None`` means no decomposition is known and trimesh's (slower, ray based)
    ``contains`` is used instead.
    """

    mesh: trimesh.Trimesh
    pieces: Optional[tuple[np.ndarray, ...]]
    label: str = ""

    @property
    def bounds(self) -> np.ndarray:
        """[2, 3] axis-aligned bounding box, metres."""
        return self.mesh.bounds

    def contains(self, points: np.ndarray) -> np.ndarray:
        """[N] bool for world points [N, 3]: inside this part (ill-defined only on its surface)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.pieces is None:
            return np.asarray(self.mesh.contains(points), dtype=bool)
        inside = np.zeros(len(points), dtype=bool)
        for planes in self.pieces:
            inside |= _inside_convex(points, planes)
        return inside


def convex_part(points: np.ndarray, label: str = "") -> Part:
    """The convex hull of ``points`` [K, 3] as a part: every convex primitive below is one of these."""
    hull = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    return Part(mesh=hull, pieces=(face_planes(hull),), label=label)


def mesh_part(mesh: trimesh.Trimesh, label: str = "") -> Part:
    """A watertight mesh as a part; convex ones get the exact half-space test, others trimesh's."""
    if not mesh.is_watertight:
        raise ValueError("a part must be watertight (a closed surface) to have an inside")
    return Part(mesh=mesh, pieces=(face_planes(mesh),) if mesh.is_convex else None, label=label)


# ---------------------------------------------------------------- convex primitives


def _rotation_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box(center: Sequence[float], size: Sequence[float], yaw: float = 0.0, label: str = "") -> Part:
    """A box of ``size`` (x, y, z) metres centred at ``center``, turned by ``yaw`` radians about Z.

    Built by trimesh directly rather than as a hull: boxes are most parts of a scene and this is
    several times faster.
    """
    transform = trimesh.transformations.rotation_matrix(yaw, [0.0, 0.0, 1.0])
    transform[:3, 3] = center
    mesh = trimesh.creation.box(extents=size, transform=transform)
    return Part(mesh=mesh, pieces=(face_planes(mesh),), label=label)


def slab(x0: float, y0: float, x1: float, y1: float, z0: float, z1: float, label: str = "") -> Part:
    """An axis-aligned box from its corner coordinates (walls and floors read better this way)."""
    lo, hi = np.array([min(x0, x1), min(y0, y1), z0]), np.array([max(x0, x1), max(y0, y1), z1])
    return box((lo + hi) / 2.0, hi - lo, label=label)


def prism(footprint: np.ndarray, z0: float, z1: float, label: str = "") -> Part:
    """A vertical prism over a *convex* footprint [K, 2] (metres), from z0 to z1."""
    footprint = np.asarray(footprint, dtype=np.float64)
    bottom = np.column_stack([footprint, np.full(len(footprint), z0)])
    top = np.column_stack([footprint, np.full(len(footprint), z1)])
    return convex_part(np.vstack([bottom, top]), label)


def _prism_planes(footprint: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """Half-spaces [K + 2, 4] of the prism over a convex footprint [K, 2] (either winding)."""
    following = np.roll(footprint, -1, axis=0)
    area2 = float(np.sum(footprint[:, 0] * following[:, 1] - following[:, 0] * footprint[:, 1]))
    edges = following - footprint
    normals = np.column_stack([edges[:, 1], -edges[:, 0]]) * np.sign(area2)  # outward for either winding
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    sides = np.column_stack([normals, np.zeros(len(normals)), np.einsum("ij,ij->i", normals, footprint)])
    return np.vstack([sides, [[0.0, 0.0, 1.0, z1], [0.0, 0.0, -1.0, -z0]]])


def polygon(x: float, y: float, radius: float, sections: int, phase: float = 0.0) -> np.ndarray:
    """[sections, 2] vertices of a regular polygon (the cross-section of our cylinders)."""
    angles = phase + np.arange(sections) * 2.0 * np.pi / sections
    return np.column_stack([x + radius * np.cos(angles), y + radius * np.sin(angles)])


def cylinder(x: float, y: float, z0: float, radius: float, height: float, sections: int = 16, label: str = "") -> Part:
    """A vertical polygonal cylinder standing on z = ``z0``."""
    return prism(polygon(x, y, radius, sections), z0, z0 + height, label)


def frustum(
    x: float, y: float, z0: float, r0: float, r1: float, height: float, sections: int = 16,
    phase: float = 0.0, label: str = "",
) -> Part:
    """A vertical truncated cone (a cone when ``r1 == 0``, a pyramid with ``sections=4``)."""
    base = np.column_stack([polygon(x, y, r0, sections, phase), np.full(sections, z0)])
    if r1 <= 0.0:
        top = np.array([[x, y, z0 + height]])
    else:
        top = np.column_stack([polygon(x, y, r1, sections, phase), np.full(sections, z0 + height)])
    return convex_part(np.vstack([base, top]), label)


def gable_roof(
    center: Sequence[float], length: float, width: float, rise: float, yaw: float = 0.0, label: str = "roof"
) -> Part:
    """A triangular prism roof: ridge along local x (``length``), eaves ``width`` apart, base at
    ``center[2]``. Made wider than its walls it gives the eave overhangs seen only from below."""
    half_l, half_w = length / 2.0, width / 2.0
    local = np.array([
        [sx * half_l, sy * half_w, 0.0] for sx in (-1, 1) for sy in (-1, 1)
    ] + [[sx * half_l, 0.0, rise] for sx in (-1, 1)])
    return convex_part(local @ _rotation_z(yaw).T + np.asarray(center, dtype=np.float64), label)


def strut(p0: Sequence[float], p1: Sequence[float], thickness: float, label: str = "strut") -> Part:
    """A square-section beam of side ``thickness`` from ``p0`` to ``p1`` (3D), for trusses and braces."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    offsets = [(su * u + sv * v) * thickness / 2.0 for su in (-1, 1) for sv in (-1, 1)]
    return convex_part(np.array([end + o for end in (p0, p1) for o in offsets]), label)


def ellipsoid(center: Sequence[float], radii: Sequence[float], subdivisions: int = 1, label: str = "") -> Part:
    """A polyhedral ellipsoid (a scaled icosphere: 80 faces at 1 subdivision)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return convex_part(sphere.vertices * np.asarray(radii) + np.asarray(center, dtype=np.float64), label)


def dome(
    x: float, y: float, z0: float, radius: float, rise: float, sections: int = 16, rings: int = 4, label: str = "dome"
) -> Part:
    """A polyhedral half-ellipsoid dome on z = ``z0`` (``rise`` metres high)."""
    points = []
    for k in range(rings):
        elevation = k * (np.pi / 2.0) / rings
        ring = polygon(x, y, radius * np.cos(elevation), sections)
        points.append(np.column_stack([ring, np.full(sections, z0 + rise * np.sin(elevation))]))
    points.append(np.array([[x, y, z0 + rise]]))
    return convex_part(np.vstack(points), label)


# ---------------------------------------------------------------- compound primitives


def arch(
    origin: Sequence[float], radius: float, thickness: float, depth: float, yaw: float = 0.0,
    blocks: int = 9, rise_angle: float = 0.0, label: str = "voussoir",
) -> list[Part]:
    """An arch of convex voussoir blocks (no booleans needed), in the vertical plane through
    ``origin`` along local x. ``origin`` is the centre of the intrados circle; the arch runs from
    angle ``rise_angle`` to ``pi - rise_angle`` (0: a semicircle, > 0: a flatter segmental arch),
    ``thickness`` radially and ``depth`` across the span."""
    rotation, origin = _rotation_z(yaw), np.asarray(origin, dtype=np.float64)
    angles = np.linspace(rise_angle, np.pi - rise_angle, blocks + 1)
    parts = []
    for a, b in zip(angles[:-1], angles[1:]):
        corners = [
            [r * np.cos(t), w, r * np.sin(t)]
            for r in (radius, radius + thickness) for t in (a, b) for w in (-depth / 2.0, depth / 2.0)
        ]
        parts.append(convex_part(np.asarray(corners) @ rotation.T + origin, label))
    return parts


def _ellipse_points(center: Sequence[float], radii: Sequence[float], angles: np.ndarray) -> np.ndarray:
    return np.column_stack([center[0] + radii[0] * np.cos(angles), center[1] + radii[1] * np.sin(angles)])


def _is_convex_quad(quad: np.ndarray) -> bool:
    edges = np.roll(quad, -1, axis=0) - quad
    cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def ring(
    center: Sequence[float], inner: Sequence[float], outer: Sequence[float], z0: float, z1: float,
    theta0: float = 0.0, theta1: float = 2.0 * np.pi, segments: int = 32, label: str = "ring",
) -> Part:
    """An elliptical ring segment (a tier of seats, a curved wall) as one watertight, non-convex
    mesh. ``inner``/``outer`` are the (x, y) semi-axes; the sweep is ``theta0``..``theta1``
    radians (a full turn closes the ring). Its convex pieces are the per-segment trapezoid prisms,
    so the inside test stays exact without trimesh's ray test."""
    full = np.isclose(theta1 - theta0, 2.0 * np.pi)
    stations = segments if full else segments + 1
    angles = theta0 + np.arange(stations) * (theta1 - theta0) / segments
    xy_in, xy_out = _ellipse_points(center, inner, angles), _ellipse_points(center, outer, angles)
    # station k: 4k inner-bottom, 4k+1 outer-bottom, 4k+2 inner-top, 4k+3 outer-top
    vertices = np.vstack([
        [[*xy_in[k], z0], [*xy_out[k], z0], [*xy_in[k], z1], [*xy_out[k], z1]] for k in range(stations)
    ])
    faces, pieces = [], []
    for k in range(segments):
        a, b = 4 * k, 4 * ((k + 1) % stations)
        bottom, top = (a, b, b + 1, a + 1), (a + 2, a + 3, b + 3, b + 2)
        outside, inside = (a + 1, b + 1, b + 3, a + 3), (a, a + 2, b + 2, b)
        for p, q, r, s in (bottom, top, outside, inside):
            faces += [[p, q, r], [p, r, s]]
        quad = np.array([xy_in[k], xy_out[k], xy_out[(k + 1) % stations], xy_in[(k + 1) % stations]])
        if not _is_convex_quad(quad):
            raise ValueError("ring segment is not convex: use more segments or a rounder ellipse")
        pieces.append(_prism_planes(quad, z0, z1))
    if not full:
        last = 4 * (stations - 1)
        faces += [[0, 1, 3], [0, 3, 2], [last, last + 2, last + 3], [last, last + 3, last + 1]]
    mesh = trimesh.Trimesh(vertices=vertices, faces=np.asarray(faces), process=True)
    mesh.fix_normals()  # one consistent outward winding, whatever order the quads above were listed in
    return Part(mesh=mesh, pieces=tuple(pieces), label=label)


# ---------------------------------------------------------------- scenes


@dataclass(eq=False)
class PartsScene:
    """A procedural scene: its watertight parts, their union as one mesh, and how to explore it.

    ``kind`` is 'outdoor' (look at it from around and above: a drone) or 'indoor' (move through
    it at a fixed camera height: a planar robot). Indoor scenes give the floor top, the ceiling
    underside and a camera height between them, and their floor plan (rooms, doors).
    """

    name: str
    parts: list[Part]
    kind: str = "outdoor"
    robot: str = "drone"
    floor_z: float = 0.0
    ceiling_z: Optional[float] = None
    camera_height: Optional[float] = None
    plan: Optional["FloorPlan"] = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in SCENE_KINDS or self.robot not in ROBOTS:
            raise ValueError(f"kind must be one of {SCENE_KINDS} and robot one of {ROBOTS}")
        if self.camera_height is not None and self.ceiling_z is not None:
            if not self.floor_z < self.camera_height < self.ceiling_z:
                raise ValueError("the camera height must lie between the floor and the ceiling")

    @cached_property
    def mesh(self) -> trimesh.Trimesh:
        """All parts concatenated (faces in part order), with the scene's facts in ``metadata``."""
        mesh = trimesh.util.concatenate([part.mesh for part in self.parts])
        mesh.metadata = dict(  # not the merged metadata of the primitives ("shape": "box", ...)
            name=self.name, kind=self.kind, robot=self.robot, floor_z=self.floor_z,
            ceiling_z=self.ceiling_z, camera_height=self.camera_height,
        )
        return mesh

    @cached_property
    def part_bounds(self) -> np.ndarray:
        """[P, 2, 3] bounding box of each part."""
        return np.stack([part.bounds for part in self.parts])

    def contains(self, points: np.ndarray) -> np.ndarray:
        """[N] bool for world points [N, 3]: inside any part.

        Points are sorted along x once so each part only tests those within its own x-range
        (scenes have hundreds of parts and callers pass up to ~10^5 points).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inside = np.zeros(len(points), dtype=bool)
        order = np.argsort(points[:, 0], kind="stable")
        xs = points[order, 0]
        for part, (lo, hi) in zip(self.parts, self.part_bounds):
            start, stop = np.searchsorted(xs, lo[0], "left"), np.searchsorted(xs, hi[0], "right")
            candidates = order[start:stop]
            near = candidates[np.all((points[candidates] >= lo) & (points[candidates] <= hi), axis=1)]
            near = near[~inside[near]]
            if len(near):
                inside[near] = part.contains(points[near])
        return inside

