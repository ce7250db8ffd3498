"""Large outdoor compounds for the hard tier (``magician-bench --suite hard``), as
:class:`FeatureScene` s: a college of cloistered quadrangles, a market town round an arcaded
plaza, and a village of perimeter blocks, terraces and a farmyard.

The outdoor landmarks of :mod:`.procedural_outdoor` are single objects a drone can circle: greedy
sees ~94 % of them in 100 moves, so they no longer tell planners apart. A compound is 100-125 m
across and made of what a circling camera cannot see: courtyards closed on every side (seen only
from above them), walks behind arcades and under eaves, skyways and balconies (their undersides
seen only from below, close by) and 2.5-4.5 m lanes between buildings (seen only from low down,
along them). The drone flies over a compound on an 8 m grid with a 35 m depth sensor
(:meth:`Site.site`, turned into a spec by :func:`~.spec.flight_spec`), so it has to choose where to
go and the few cells from which each of these is visible. Exported to a mesh file a compound gets
the landmarks' :func:`~.spec.auto_spec` instead (~17 m cells, the whole site in range), on which
greedy again sees almost all of it.

Every generator is ``fn(seed=0, span=...) -> FeatureScene``: ``span`` sets the site's metric size,
the seed jitters proportions and picks variants, so one seed always gives the same mesh. Each
scene records where its features are (:attr:`FeatureScene.features`) so that tests can check them
against the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Optional

import numpy as np
import trimesh

from .procedural import Part, PartsScene, arch, box, cylinder, ellipsoid, face_planes, frustum, gable_roof, slab, strut

FEATURE_KINDS = ("courtyard", "overhang", "passage", "arcade")
"""What a compound notes. ``courtyard``: a free point [3] open to the sky whose four horizontal
axis rays hit buildings; ``overhang``: a free point [3] whose up-ray hits the scene; ``arcade``:
(a free point [3] in a covered walk, the unit direction [3] out through an arch); ``passage``:
(centre-line ends [3], [3], width in metres) of a lane with buildings on both sides."""

GROUND_MARGIN = 8.0  # metres of open ground around a compound, as for the landmarks
LOW = 1.5  # height of the noted courtyard, passage and arcade points, metres
SITE_SPACING = 8.0
"""Drone grid cell over a compound, metres: a tenth of the site would be ~12 m (the landmarks'
rule), too coarse to drop into a lane or a courtyard."""
SITE_FLOOR = 1.5  # lowest camera height over a compound, metres
SITE_RANGE = 35.0
"""Depth range over a compound, metres (a drone's depth sensor, not the whole site as for a
landmark): the site has to be flown over, and a planner that looks ahead can choose the way."""


@dataclass(eq=False)
class FeatureScene(PartsScene):
    """A procedural scene that says where its hard places are, and, for a drone that flies inside
    a building, the box it flies in.

    ``features`` maps a kind (:data:`FEATURE_KINDS`, or the interiors' own) to what the generator
    noted; tests check each entry against the geometry, not against the generator's intent.
    ``flight_box`` ((x0, y0, z0), (x1, y1, z1)), ``flight_spacing`` and ``sensor_range`` (metres;
    ``None``: the spec's default) go into the mesh's metadata, where :func:`~.library.load_scene`
    finds them and builds the drone grid over that box (:func:`~.spec.flight_spec`) instead of
    round the mesh. A mesh file keeps no metadata: exported, the scene gets :func:`~.spec.auto_spec`.
    """

    features: dict = field(default_factory=dict)
    flight_box: Optional[tuple[tuple[float, float, float], tuple[float, float, float]]] = None
    flight_spacing: Optional[float] = None
    sensor_range: Optional[float] = None

    @cached_property
    def mesh(self) -> trimesh.Trimesh:
        """The parts' mesh (:attr:`PartsScene.mesh`) with the flight box in its metadata."""
        mesh = PartsScene.mesh.func(self)
        if self.flight_box is not None:
            mesh.metadata["flight_box"] = [[float(v) for v in corner] for corner in self.flight_box]
            mesh.metadata["flight_spacing"] = float(self.flight_spacing)
            if self.sensor_range is not None:
                mesh.metadata["sensor_range"] = float(self.sensor_range)
        return mesh


class Site:
    """A compound under construction: the seed's random draws, the parts and the noted features."""

    def __init__(self, seed: int, kinds: tuple[str, ...] = FEATURE_KINDS):
        self.rng = np.random.default_rng(seed)
        self.parts: list[Part] = []
        self.features: dict[str, list] = {kind: [] for kind in kinds}

    def jitter(self, value: float, rel: float = 0.1) -> float:
        return float(value * self.rng.uniform(1.0 - rel, 1.0 + rel))

    def pick(self, options: list):
        return options[int(self.rng.integers(len(options)))]

    def note(self, kind: str, *entry) -> None:
        """Record a feature: points and directions as float arrays, widths as floats."""
        items = tuple(np.asarray(e, dtype=np.float64) if np.ndim(e) else float(e) for e in entry)
        self.features[kind].append(items[0] if len(items) == 1 else items)

    def on_ground(self, name: str, margin: float = GROUND_MARGIN, **scene) -> FeatureScene:
        """The scene on a 0.5 m ground slab (top z = 0) ``margin`` metres past the structure."""
        lo = np.min([part.bounds[0] for part in self.parts], axis=0)
        hi = np.max([part.bounds[1] for part in self.parts], axis=0)
        ground = slab(lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin, -0.5, 0.0, "ground")
        return FeatureScene(name=name, parts=[ground] + self.parts, features=self.features, **scene)

    def site(self, name: str, ceiling: float) -> FeatureScene:
        """The compound on its ground, flown over on a :data:`SITE_SPACING` grid from
        :data:`SITE_FLOOR` up to ``ceiling`` metres across the whole ground, with a sensor of
        :data:`SITE_RANGE`."""
        lo = np.min([part.bounds[0] for part in self.parts], axis=0) - GROUND_MARGIN
        hi = np.max([part.bounds[1] for part in self.parts], axis=0) + GROUND_MARGIN
        box = ((lo[0], lo[1], SITE_FLOOR), (hi[0], hi[1], ceiling))
        return self.on_ground(name, flight_box=box, flight_spacing=SITE_SPACING, sensor_range=SITE_RANGE)


# ---------------------------------------------------------------- building blocks


GAP = 0.05
"""Metres left between bodies that would otherwise touch (terrace houses, a quad's wings). The
drone's safety layer calls a point inside a solid when most rays from it meet faces from behind;
two faces in one plane (a shared party wall, a roof on a wall top) answer either way and can make
a point inside a house look free. Nothing as narrow as this is seen by the sensor."""


def house(x0: float, y0: float, x1: float, y1: float, height: float, eave: float, gable: float, pitch: float = 0.45,
          ridge: Optional[str] = None, label: str = "house") -> Part:
    """A block with its gable roof as *one* closed solid (walls, the eaves' flat undersides, two
    slopes and two gable ends), so that no roof face lies on the wall top: the eaves overhang the
    long walls by ``eave`` and the gable ends by ``gable`` metres. Its convex pieces are the body
    and the roof prism. ``ridge`` 'x' or 'y' (default: along the longer side)."""
    lx, ly = x1 - x0, y1 - y0
    ridge = ridge or ("x" if lx >= ly else "y")
    half_l, half_w = (lx / 2.0, ly / 2.0) if ridge == "x" else (ly / 2.0, lx / 2.0)
    h, z = height, height + pitch * 2.0 * half_w
    # In a local frame (u along the ridge, v across it); corners counter-clockwise from (-u, -v).
    bottom = [(-half_l, -half_w, 0.0), (half_l, -half_w, 0.0), (half_l, half_w, 0.0), (-half_l, half_w, 0.0)]
    top = [(u, v, h) for u, v, _ in bottom]
    outer = [(-half_l - gable, -half_w - eave, h), (half_l + gable, -half_w - eave, h),
             (half_l + gable, half_w + eave, h), (-half_l - gable, half_w + eave, h)]
    apex = [(-half_l - gable, 0.0, z), (half_l + gable, 0.0, z)]
    loops = [bottom[::-1]] + [[bottom[k], bottom[(k + 1) % 4], top[(k + 1) % 4], top[k]] for k in range(4)]
    loops += [[outer[0], outer[1], apex[1], apex[0]], [outer[2], outer[3], apex[0], apex[1]]]  # the slopes
    for a, b, tip in ((1, 2, apex[1]), (3, 0, apex[0])):  # the gable ends, at +u and -u
        # Flush with the end wall, the gable keeps the wall's top corners (no T-junction there).
        loops.append([outer[a], outer[b], tip] if gable > 0.0 else [outer[a], top[a], top[b], outer[b], tip])
    for k in range(4):  # the eaves' undersides, between the wall tops and the roof's edge
        if gable > 0.0 or k in (0, 2):
            loops.append([top[k], outer[k], outer[(k + 1) % 4], top[(k + 1) % 4]])
    vertices, faces = [], []
    for loop in loops:  # every loop is convex: a fan from its last vertex
        base = len(vertices)
        vertices += loop
        faces += [[base + len(loop) - 1, base + i, base + i + 1] for i in range(len(loop) - 2)]

    def to_world(points) -> np.ndarray:
        local = np.asarray(points, dtype=np.float64)
        return (local[:, [1, 0, 2]] if ridge == "y" else local) + [(x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0]

    mesh = trimesh.Trimesh(vertices=to_world(vertices), faces=np.asarray(faces), process=True)
    mesh.fix_normals()
    body = box(((x0 + x1) / 2.0, (y0 + y1) / 2.0, h / 2.0), (lx, ly, h)).pieces[0]
    roof = trimesh.convex.convex_hull(to_world(outer + apex))
    return Part(mesh=mesh, pieces=(body, face_planes(roof)), label=label)


def gabled(x0: float, y0: float, x1: float, y1: float, height: float, eave: float, pitch: float = 0.45,
           ridge: Optional[str] = None, label: str = "house", gable: Optional[float] = None) -> list[Part]:
    """A block under a gable roof (:func:`house`) whose eaves overhang the long walls by ``eave``
    and the gable ends by ``gable`` metres (default ``eave``; 0 where a neighbour stands against
    the end)."""
    return [house(x0, y0, x1, y1, height, eave, eave if gable is None else gable, pitch, ridge, label)]


def _local(axis: str, face: float, outward: float):
    """Map (s along the façade, t out from it) to world (x, y) for a façade at x or y = ``face``."""
    if axis == "x":
        return lambda s, t: (s, face + outward * t)
    return lambda s, t: (face + outward * t, s)


def arcade(site: Site, axis: str, face: float, lo: float, hi: float, outward: float, depth: float = 3.5,
           spring: float = 3.0, bay: float = 4.0, pier: float = 0.7, door: Optional[tuple[float, float]] = None) -> None:
    """A portico in front of the façade at ``face`` (y = face for ``axis`` 'x', x = face for 'y')
    from ``lo`` to ``hi`` along it: square piers ``depth`` metres out, round arches of voussoirs
    between them and a roof slab over the walk. The walk and the façade behind are seen only
    through the arches, from low down; notes an arcade point every third bay, except in front of
    a ``door`` (s0, s1) through the façade."""
    at = _local(axis, face, outward)
    n = max(1, int(round((hi - lo - pier) / bay)))
    spacing = (hi - lo - pier) / n
    radius, thickness, t_pier = (spacing - pier) / 2.0, 0.45, depth + pier / 2.0
    yaw = 0.0 if axis == "x" else np.pi / 2
    for k in range(n + 1):
        s = lo + pier / 2.0 + k * spacing
        site.parts.append(box((*at(s, t_pier), spring / 2.0), (pier, pier, spring), label="pier"))
        if k < n:
            site.parts += arch((*at(s + spacing / 2.0, t_pier), spring), radius, thickness, pier, yaw, blocks=5)
            mid = s + spacing / 2.0
            if k % 3 == 1 and not (door is not None and door[0] - 1.0 < mid < door[1] + 1.0):
                direction = np.array([0.0, outward, 0.0]) if axis == "x" else np.array([outward, 0.0, 0.0])
                site.note("arcade", (*at(mid, depth / 2.0), LOW), direction)
    z = spring + radius + thickness
    (ax, ay), (bx, by) = at(lo, 0.0), at(hi, depth + pier + 0.3)
    site.parts.append(slab(ax, ay, bx, by, z, z + 0.6, "arcade roof"))


def balcony(site: Site, axis: str, face: float, lo: float, hi: float, outward: float, z: float, depth: float = 1.6) -> None:
    """A balcony slab ``depth`` metres out from a façade at height ``z``, with a parapet; notes the
    overhang under it."""
    at = _local(axis, face, outward)
    (ax, ay), (bx, by) = at(lo, 0.0), at(hi, depth)
    site.parts.append(slab(ax, ay, bx, by, z - 0.3, z, "balcony"))
    (px, py), (qx, qy) = at(lo, depth - 0.2), at(hi, depth)
    site.parts.append(slab(px, py, qx, qy, z, z + 1.0, "parapet"))
    site.note("overhang", (*at((lo + hi) / 2.0, depth / 2.0), z - 1.5))


def tower(x: float, y: float, half: float, height: float) -> list[Part]:
    """A square tower with an open belfry (corner posts under an overhanging cap) and a spire."""
    parts = [box((x, y, height / 2.0), (2 * half, 2 * half, height), label="tower")]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(box((x + sx * (half - 0.5), y + sy * (half - 0.5), height + 2.5), (1.0, 1.0, 5.0), label="belfry post"))
    cap = half + 0.8
    parts.append(slab(x - cap, y - cap, x + cap, y + cap, height + 5.0, height + 5.6, "belfry cap"))
    parts.append(frustum(x, y, height + 5.6, cap * np.sqrt(2.0), 0.0, 2.5 * half, 4, np.pi / 4, "spire"))
    return parts


def tree(site: Site, x: float, y: float, height: float = 7.0, crown: float = 2.6) -> None:
    """A trunk under an ellipsoid crown; notes the overhang under the crown beside the trunk."""
    site.parts += [cylinder(x, y, 0.0, 0.35, height - crown, 8, "trunk"),
                   ellipsoid((x, y, height - 0.8 * crown), (crown, crown, 0.8 * crown), label="crown")]
    site.note("overhang", (x + 0.45 * crown, y, 1.0))


def open_hall(site: Site, x0: float, y0: float, x1: float, y1: float, post_h: float, eave: float = 1.0) -> None:
    """A market hall open on every side: posts every ~5 m round its edge under a deck and a gable
    roof; notes the overhang at its centre."""
    nx, ny = max(1, int(round((x1 - x0) / 5.0))), max(1, int(round((y1 - y0) / 5.0)))
    for i in range(nx + 1):
        for k in range(ny + 1):
            if i in (0, nx) or k in (0, ny):
                x, y = x0 + 0.3 + i * (x1 - x0 - 0.6) / nx, y0 + 0.3 + k * (y1 - y0 - 0.6) / ny
                site.parts.append(box((x, y, post_h / 2.0), (0.6, 0.6, post_h), label="post"))
    site.parts.append(slab(x0 - eave, y0 - eave, x1 + eave, y1 + eave, post_h, post_h + 0.5, "hall deck"))
    length, width = max(x1 - x0, y1 - y0) + 2 * eave, min(x1 - x0, y1 - y0) + 2 * eave
    yaw = 0.0 if x1 - x0 >= y1 - y0 else np.pi / 2
    site.parts.append(gable_roof(((x0 + x1) / 2.0, (y0 + y1) / 2.0, post_h + 0.5), length, width, 0.4 * width, yaw))
    site.note("overhang", ((x0 + x1) / 2.0, (y0 + y1) / 2.0 + 1.0, LOW))


def terrace(site: Site, x0: float, y0: float, x1: float, y1: float, ridge: str, heights: tuple[float, float],
            eave: float, count: int) -> None:
    """A row of ``count`` houses filling the rectangle, split along ``ridge`` (:data:`GAP` apart),
    each its own height (drawn from ``heights``) under its own gable roof, flush at the ends."""
    cuts = np.sort(site.rng.uniform(0.25, 0.75, count - 1) + np.arange(count - 1)) / count if count > 1 else []
    lo, hi = (x0, x1) if ridge == "x" else (y0, y1)
    edges = [lo] + [lo + (hi - lo) * c for c in cuts] + [hi]
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        height = float(site.rng.uniform(*heights))
        a, b = a + (GAP / 2.0 if k else 0.0), b - (GAP / 2.0 if k < count - 1 else 0.0)
        rect = (a, y0, b, y1) if ridge == "x" else (x0, a, x1, b)
        site.parts += gabled(*rect, height, eave, ridge=ridge, gable=0.0)


def note_passage(site: Site, a, b, width: float) -> None:
    site.note("passage", (*a, LOW), (*b, LOW), width)


# ---------------------------------------------------------------- compound_courtyard


def _quad(site: Site, x0: float, y0: float, x1: float, y1: float, gate_side: str) -> None:
    """A quadrangle: four wings round an enclosed courtyard, a cloister walk (arcades) along the
    courtyard's sides and a gate tunnel through one wing, well off its centre (the courtyard stays
    closed along both axes through its centre); notes the courtyard."""
    wing, height, eave = site.jitter(9.0), site.jitter(11.0, 0.2), site.jitter(1.3)
    ix0, iy0, ix1, iy1 = x0 + wing, y0 + wing, x1 - wing, y1 - wing
    wings = {"S": (x0, y0, x1, iy0, "x"), "N": (x0, iy1, x1, y1, "x"),
             "W": (x0, iy0 + GAP, ix0, iy1 - GAP, "y"), "E": (ix1, iy0 + GAP, x1, iy1 - GAP, "y")}
    gate_w, gate_h = site.jitter(4.0), site.jitter(5.0)
    doors = dict.fromkeys(wings)
    for side, (a0, b0, a1, b1, ridge) in wings.items():
        block = gabled(a0, b0, a1, b1, height, eave, ridge=ridge, label="wing", gable=eave if ridge == "x" else 0.0)
        if side == gate_side:  # the wing body split round a tunnel, its roof apart (2 cm above: see GAP)
            lo, hi = (a0, a1) if ridge == "x" else (b0, b1)
            g = lo + (hi - lo) * site.rng.uniform(0.12, 0.28)
            doors[side] = (g, g + gate_w)
            pieces = [(lo, g), (g + gate_w, hi)]
            block = [slab(*((p, b0, q, b1) if ridge == "x" else (a0, p, a1, q)), 0.0, height, "wing") for p, q in pieces]
            lintel = (g, b0, g + gate_w, b1) if ridge == "x" else (a0, g, a1, g + gate_w)
            length, width = (a1 - a0, b1 - b0) if ridge == "x" else (b1 - b0, a1 - a0)
            block += [slab(*lintel, gate_h, height, "lintel"),
                      gable_roof(((a0 + a1) / 2.0, (b0 + b1) / 2.0, height + 0.02), length, width + 2 * eave, 0.45 * width,
                                 0.0 if ridge == "x" else np.pi / 2)]
        site.parts += block
    walk = 3.5
    corner = walk + 0.7 + 0.3
    arcade(site, "x", iy0, ix0, ix1, 1.0, walk, door=doors["S"])
    arcade(site, "x", iy1, ix0, ix1, -1.0, walk, door=doors["N"])
    arcade(site, "y", ix0, iy0 + corner, iy1 - corner, 1.0, walk, door=doors["W"])
    arcade(site, "y", ix1, iy0 + corner, iy1 - corner, -1.0, walk, door=doors["E"])
    site.note("courtyard", ((ix0 + ix1) / 2.0, (iy0 + iy1) / 2.0, LOW))
    if site.rng.random() < 0.7:
        tree(site, (ix0 + ix1) / 2.0 + 0.2 * (ix1 - ix0), (iy0 + iy1) / 2.0 + 0.15 * (iy1 - iy0))


def _chapel_close(site: Site, x0: float, y0: float, x1: float, y1: float) -> None:
    """A chapel along the cell's far side with a bell tower at one end, and a garden walled on its
    other sides with trees in it."""
    depth = site.jitter(14.0)
    height = site.jitter(13.0)
    site.parts += gabled(x0 + 6.0 + GAP, y1 - depth, x1, y1, height, site.jitter(1.0), pitch=0.6, ridge="x",
                         label="chapel", gable=0.0)
    site.parts += tower(x0 + 3.0, y1 - depth / 2.0, 3.0, site.jitter(2.0 * height))
    wall_h = 3.0
    site.parts += [slab(x0, y0, x1, y0 + 0.6, 0.0, wall_h, "garden wall"),
                   slab(x0, y0, x0 + 0.6, y1 - depth, 0.0, wall_h, "garden wall"),
                   slab(x1 - 0.6, y0, x1, y1 - depth, 0.0, wall_h, "garden wall")]
    for fx, fy in ((0.3, 0.3), (0.7, 0.4), (0.45, 0.65)):
        tree(site, x0 + fx * (x1 - x0), y0 + fy * (y1 - depth - y0), site.jitter(8.0), site.jitter(3.0))


def compound_courtyard(seed: int = 0, span: float = 100.0) -> FeatureScene:
    """A college of three cloistered quadrangles and a chapel close on a 2 x 2 grid of cells
    ``span`` metres across, split by two crossing lanes 3.5-4.5 m wide; a covered skyway spans one
    lane; ~119 x 119 x 40 m (the bell tower) with the ground by default.

    Each quadrangle (~47 m square, wings 8-10 m deep and 9-13 m high under eaved gable roofs) has a
    gate tunnel and a cloister arcade round its courtyard; the close has a chapel, a bell tower
    with an open belfry and a walled garden with trees.
    """
    site = Site(seed)
    lane = site.jitter(4.0, 0.12)
    cell = (span - lane) / 2.0
    lo, hi = -span / 2.0, span / 2.0
    cells = [(lo, lo, -lane / 2.0, -lane / 2.0), (lane / 2.0, lo, hi, -lane / 2.0),
             (lo, lane / 2.0, -lane / 2.0, hi), (lane / 2.0, lane / 2.0, hi, hi)]
    close = int(site.rng.integers(4))
    for k, rect in enumerate(cells):
        if k == close:
            _chapel_close(site, *rect)
        else:
            # Gates open onto the site's edge, never onto a lane.
            _quad(site, *rect, gate_side=site.pick(["W" if k % 2 == 0 else "E", "S" if k < 2 else "N"]))
    # The lane between the two quadrangles of a row or column has buildings on both sides.
    for a, b, axis in ((0, 1, "x"), (2, 3, "x"), (0, 2, "y"), (1, 3, "y")):
        if close in (a, b):
            continue
        if axis == "x":  # cells side by side: the lane runs along y at x = 0
            y0, y1 = cells[a][1], cells[a][3]
            note_passage(site, (0.0, y0 + 2.0), (0.0, y1 - 2.0), lane)
        else:
            x0, x1 = cells[a][0], cells[a][2]
            note_passage(site, (x0 + 2.0, 0.0), (x1 - 2.0, 0.0), lane)
    # A skyway across the lane between two quadrangles at first-floor height.
    a = 0 if close not in (0, 1) else 2
    y = (cells[a][1] + cells[a][3]) / 2.0 + site.jitter(6.0)
    site.parts += [slab(-lane / 2.0, y - 1.5, lane / 2.0, y + 1.5, 5.0, 8.0, "skyway"),
                   gable_roof((0.0, y, 8.0), lane, 3.6, 1.2, label="skyway roof")]
    site.note("overhang", (0.0, y, LOW))
    return site.site("compound_courtyard", ceiling=30.0)


# ---------------------------------------------------------------- compound_arcade


def _plaza_ring(site: Site, px: float, py: float, depth: float, alley: float) -> None:
    """Terraces closing the plaza [-px, px] x [-py, py]: the north and south ones run past its
    corners with arcades along the plaza, the east and west ones stop ``alley`` short of them
    (four alleys lead out at the corners) and carry balconies over the plaza."""
    eave = site.jitter(1.2)
    for sign in (-1.0, 1.0):
        y_in, y_out = sign * py, sign * (py + depth)
        terrace(site, -px - depth, min(y_in, y_out), px + depth, max(y_in, y_out), "x", (9.0, 15.0), eave, 6)
        arcade(site, "x", y_in, -px, px, -sign, site.jitter(3.5), site.jitter(3.2), site.jitter(4.2))
        x_in, x_out = sign * px, sign * (px + depth)
        terrace(site, min(x_in, x_out), -py + alley, max(x_in, x_out), py - alley, "y", (8.0, 13.0), eave, 3)
        for y in (-0.45 * py, 0.2 * py):
            balcony(site, "y", x_in, y, y + 6.0, -sign, site.jitter(5.0))
        for end in (-1.0, 1.0):  # the corner alleys, between this east/west terrace and the north/south ones
            y = end * (py - alley / 2.0)
            note_passage(site, (x_in + sign * 1.0, y), (x_out - sign * 1.0, y), alley)


def _town_hall(site: Site, y0: float, half: float, depth: float) -> None:
    """A town hall along y = ``y0`` .. ``y0 + depth`` with an arcade on its far side, a clock
    tower against its east end and balconies on its near side."""
    height = site.jitter(15.0)
    site.parts += gabled(-half, y0, half, y0 + depth, height, site.jitter(1.0), ridge="x", label="town hall")
    arcade(site, "x", y0 + depth, -half + 2.0, half - 2.0, 1.0, site.jitter(4.0), site.jitter(4.0), site.jitter(5.0), pier=1.0)
    tower_half = site.jitter(3.5)
    site.parts += tower(half + GAP + tower_half, y0 + depth / 2.0, tower_half, site.jitter(2.0 * height))
    for x in (-0.6 * half, 0.4 * half):
        balcony(site, "x", y0, x, x + 5.0, -1.0, site.jitter(6.0))


def _outer_row(site: Site, axis: str, near: float, far: float, lo: float, hi: float, count: int) -> None:
    """Detached houses between ``lo`` and ``hi`` along ``axis``, from ``near`` to ``far`` across
    it, with 2.5-3.5 m passages between them; notes the passages and the eaves on the far side."""
    widths = site.rng.uniform(0.8, 1.2, count)
    gaps = site.rng.uniform(2.5, 3.5, count - 1)
    unit = (hi - lo - gaps.sum()) / widths.sum()
    a, a_lo, a_hi = lo, min(near, far), max(near, far)
    eave = site.jitter(1.4)
    for k in range(count):
        b = a + widths[k] * unit
        rect = (a, a_lo, b, a_hi) if axis == "x" else (a_lo, a, a_hi, b)
        site.parts += gabled(*rect, site.jitter(9.0, 0.25), eave, ridge="y" if axis == "x" else "x")
        mid, out = (a + b) / 2.0, far + np.sign(far - near) * eave / 2.0
        site.note("overhang", (mid, out, LOW + 3.0) if axis == "x" else (out, mid, LOW + 3.0))
        if k < count - 1:
            c = b + gaps[k] / 2.0
            ends = ((c, a_lo + 1.0), (c, a_hi - 1.0)) if axis == "x" else ((a_lo + 1.0, c), (a_hi - 1.0, c))
            note_passage(site, *ends, gaps[k])
            b += gaps[k]
        a = b


def compound_arcade(seed: int = 0, span: float = 106.0) -> FeatureScene:
    """A market town ``span`` metres across: an arcaded plaza closed by terraces (arcades along two
    sides, balconies over the others, alleys out at its corners) with an open market hall and a
    fountain in it; across narrow streets a town hall with a clock tower, a portico and a skyway
    to the plaza, and rows of detached houses with passages between them; ~127 x 120 x 43 m with
    the ground by default."""
    site = Site(seed)
    px, py = site.jitter(0.25 * span), site.jitter(0.2 * span)
    depth, alley, street = site.jitter(12.0), site.jitter(3.5, 0.15), site.jitter(4.0, 0.1)
    _plaza_ring(site, px, py, depth, alley)
    hall_x = -px + site.jitter(8.0)
    open_hall(site, hall_x, -site.jitter(6.0), hall_x + site.jitter(16.0), site.jitter(6.0), site.jitter(4.5))
    fx, fy = 0.5 * px, 0.45 * py
    site.parts += [cylinder(fx, fy, 0.0, 3.0, 0.8, 16, "basin"), cylinder(fx, fy, 0.0, 0.6, 3.5, 8, "fountain"),
                   cylinder(fx, fy, 3.5, 1.4, 0.4, 12, "fountain bowl")]
    site.note("courtyard", (0.5 * px, -0.4 * py, LOW))
    y_hall = py + depth + street
    _town_hall(site, y_hall, px + depth - 2.0, site.jitter(16.0))
    x = site.jitter(0.2 * px)
    site.parts.append(slab(x - 2.0, py + depth, x + 2.0, y_hall, 5.0, 8.5, "skyway"))
    site.note("overhang", (x, py + depth + street / 2.0, LOW))
    note_passage(site, (-px - depth + 3.0, py + depth + street / 2.0), (px + depth - 3.0, py + depth + street / 2.0), street)
    row = site.jitter(12.0)
    y_row = -py - depth - street
    _outer_row(site, "x", y_row, y_row - row, -px - depth, px + depth, 5)
    for sign in (-1.0, 1.0):
        x_row = sign * (px + depth + street)
        _outer_row(site, "y", x_row, x_row + sign * row, -py - depth, py + depth, 4)
    return site.site("compound_arcade", ceiling=30.0)


# ---------------------------------------------------------------- compound_village


def _perimeter_block(site: Site, x0: float, y0: float, x1: float, y1: float) -> None:
    """Terraces on all four sides of a block round a closed yard, maybe with a tree in it."""
    depth, eave = site.jitter(8.5), site.jitter(1.4, 0.25)
    terrace(site, x0, y0, x1, y0 + depth, "x", (6.0, 12.0), eave, 3)
    terrace(site, x0, y1 - depth, x1, y1, "x", (6.0, 12.0), eave, 3)
    terrace(site, x0, y0 + depth + GAP, x0 + depth, y1 - depth - GAP, "y", (6.0, 11.0), eave, 2)
    terrace(site, x1 - depth, y0 + depth + GAP, x1, y1 - depth - GAP, "y", (6.0, 11.0), eave, 2)
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    site.note("courtyard", (cx, cy, LOW))
    if site.rng.random() < 0.6:
        tree(site, cx + 0.2 * (x1 - x0 - 2 * depth), cy - 0.15 * (y1 - y0 - 2 * depth), site.jitter(6.5), 2.2)


def _row_block(site: Site, x0: float, y0: float, x1: float, y1: float) -> None:
    """Three terraces along x with two narrow alleys between them and balconies over the alleys."""
    alleys = site.rng.uniform(2.6, 3.8, 2)
    depth = (y1 - y0 - alleys.sum()) / 3.0
    eave = site.jitter(1.0, 0.2)
    y = y0
    for k in range(3):
        terrace(site, x0, y, x1, y + depth, "x", (6.0, 11.0), eave, 3)
        y += depth
        if k < 2:
            note_passage(site, (x0 + 1.0, y + alleys[k] / 2.0), (x1 - 1.0, y + alleys[k] / 2.0), alleys[k])
            s = x0 + site.rng.uniform(0.2, 0.6) * (x1 - x0)
            balcony(site, "x", y, s, s + 4.0, 1.0, 4.5, depth=0.6 * alleys[k])
            y += alleys[k]


def _farmyard(site: Site, x0: float, y0: float, x1: float, y1: float) -> None:
    """A yard walled round, a barn along its north side with an open lean-to shed on posts in
    front, a farmhouse on its west side and a gate in the south wall, off its centre."""
    wall_t, wall_h = 0.6, site.jitter(3.5)
    gate = x0 + site.rng.uniform(0.8, 0.88) * (x1 - x0)  # east of the yard's centre line
    barn_d, barn_h, house_w = site.jitter(12.0), site.jitter(9.0), site.jitter(9.0)
    site.parts += [slab(x0 + house_w + GAP, y0, gate - 2.0, y0 + wall_t, 0.0, wall_h, "yard wall"),
                   slab(gate + 2.0, y0, x1, y0 + wall_t, 0.0, wall_h, "yard wall"),
                   slab(x1 - wall_t, y0, x1, y1 - barn_d - GAP, 0.0, wall_h, "yard wall")]
    site.parts += gabled(x0, y1 - barn_d, x1, y1, barn_h, 0.8, pitch=0.55, ridge="x", label="barn")
    shed_d, shed_h = site.jitter(4.0), site.jitter(3.2)
    for x in np.linspace(x0 + 10.0, x1 - 1.0, 6):
        site.parts.append(box((x, y1 - barn_d - shed_d + 0.25, shed_h / 2.0), (0.5, 0.5, shed_h), label="post"))
    site.parts.append(slab(x0 + 9.0, y1 - barn_d - shed_d, x1 - 0.6, y1 - barn_d, shed_h, shed_h + 0.4, "shed roof"))
    site.note("overhang", ((x0 + x1) / 2.0, y1 - barn_d - shed_d / 2.0, LOW))
    site.parts += gabled(x0, y0, x0 + house_w, y1 - barn_d - GAP, site.jitter(8.0), 1.2, ridge="y", label="farmhouse",
                         gable=0.0)
    site.note("courtyard", ((x0 + house_w + x1) / 2.0, (y0 + y1 - barn_d - shed_d) / 2.0, LOW))


def _square(site: Site, x0: float, y0: float, x1: float, y1: float) -> None:
    """An open square: a loggia (an arcade in front of a hall) on its north side, a water tower
    (a tank on four legs) and a tree."""
    depth, height = site.jitter(9.0), site.jitter(10.0)
    site.parts += gabled(x0 + 2.0, y1 - depth, x1 - 2.0, y1, height, 1.0, ridge="x", label="loggia")
    arcade(site, "x", y1 - depth, x0 + 2.0, x1 - 2.0, -1.0, site.jitter(3.5), site.jitter(3.5), site.jitter(4.0))
    cx, cy, legs = x0 + 0.35 * (x1 - x0), y0 + 0.35 * (y1 - y0), site.jitter(12.0)
    for sx in (-1, 1):
        for sy in (-1, 1):
            site.parts.append(strut((cx + 3.2 * sx, cy + 3.2 * sy, 0.0), (cx + 2.0 * sx, cy + 2.0 * sy, legs), 0.5, "leg"))
    site.parts += [cylinder(cx, cy, legs, 3.2, 5.0, 16, "tank"), frustum(cx, cy, legs + 5.0, 3.6, 0.0, 2.0, 16, label="roof")]
    site.note("overhang", (cx + 1.0, cy, LOW))
    tree(site, x0 + 0.75 * (x1 - x0), y0 + 0.3 * (y1 - y0), site.jitter(7.5), 2.8)


def compound_village(seed: int = 0, span: float = 110.0) -> FeatureScene:
    """A village on a 3 x 3 grid of blocks ``span`` metres across, split by streets 3-4.5 m wide:
    perimeter blocks (terraces round a closed yard), row blocks (three terraces with alleys and
    balconies between them), a walled farmyard and a square with a loggia and a water tower;
    ~128 x 129 x 20 m with the ground by default. Block kinds are shuffled by the seed."""
    site = Site(seed)
    streets = site.rng.uniform(3.0, 4.5, 2)
    block = (span - streets.sum()) / 3.0
    kinds = ["farmyard", "square", "rows", "rows", "perimeter", "perimeter", "perimeter"]
    kinds += [site.pick(["rows", "perimeter"]) for _ in range(2)]
    kinds = [kinds[k] for k in site.rng.permutation(9)]
    edges = [-span / 2.0]
    for width in streets:
        edges += [edges[-1] + block, edges[-1] + block + width]
    build = {"perimeter": _perimeter_block, "rows": _row_block, "farmyard": _farmyard, "square": _square}
    for k, kind in enumerate(kinds):
        i, j = divmod(k, 3)
        build[kind](site, edges[2 * i], edges[2 * j], edges[2 * i] + block, edges[2 * j] + block)
    # A street has buildings on both sides where it runs between two perimeter blocks.
    for k in range(9):
        i, j = divmod(k, 3)
        x0, y0 = edges[2 * i], edges[2 * j]
        if i < 2 and kinds[k] == kinds[k + 3] == "perimeter":
            x = x0 + block + streets[i] / 2.0
            note_passage(site, (x, y0 + 1.0), (x, y0 + block - 1.0), streets[i])
        if j < 2 and kinds[k] == kinds[k + 1] == "perimeter":
            y = y0 + block + streets[j] / 2.0
            note_passage(site, (x0 + 1.0, y), (x0 + block - 1.0, y), streets[j])
    return site.site("compound_village", ceiling=22.0)
