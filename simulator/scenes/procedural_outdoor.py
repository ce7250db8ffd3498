"""Outdoor landmark generators in the spirit of Macarons++ (the castle, a fortress, a cathedral, an
arched bridge, a lattice tower, an amphitheatre, a statue), each a :class:`~.procedural.PartsScene`.

Every generator is ``fn(seed=0, <one size knob>) -> PartsScene``: the knob sets the overall metric
scale and the seed jitters proportions and picks variants, so one seed always gives the same mesh.
The shapes are chosen for what makes exploration hard (DESIGN §8): courtyards, overhangs
(eaves, cornices, platforms, arms), see-through structure (trusses, arcades, open spandrels) and
surfaces that can only be seen from a few places (under arches, behind arcades, in a ravine).
"""

from __future__ import annotations

import numpy as np
import trimesh

from .procedural import (
    Part, PartsScene, arch, box, convex_part, cylinder, dome, ellipsoid, frustum, gable_roof, mesh_part, prism, ring,
    slab, strut,
)


class _Jitter:
    """The seed's random draws, in one place so every generator takes them the same way."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def __call__(self, value: float, rel: float = 0.1) -> float:
        return float(value * self.rng.uniform(1.0 - rel, 1.0 + rel))

    def pick(self, options: list):
        return options[int(self.rng.integers(len(options)))]


GROUND_MARGIN = 8.0  # metres of open ground around a landmark: room to circle it low down


def _on_ground(name: str, parts: list[Part], margin: float = GROUND_MARGIN) -> PartsScene:
    """The scene standing on a 0.5 m ground slab (top face z = 0) reaching ``margin`` metres past
    the structure on every side."""
    lo = np.min([part.bounds[0] for part in parts], axis=0)
    hi = np.max([part.bounds[1] for part in parts], axis=0)
    ground = slab(lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin, -0.5, 0.0, "ground")
    return PartsScene(name=name, parts=[ground] + parts)


def _wall(a: np.ndarray, b: np.ndarray, thickness: float, z0: float, z1: float, label: str = "wall") -> Part:
    """A straight wall whose centre line runs from ``a`` to ``b`` (xy)."""
    normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a) * thickness / 2.0
    return prism(np.array([a - normal, b - normal, b + normal, a + normal]), z0, z1, label)


def _yaw_of(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arctan2(b[1] - a[1], b[0] - a[0]))


def _turn(yaw: float, xy) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]]) @ np.asarray(xy, dtype=np.float64)


def _merlons(a: np.ndarray, b: np.ndarray, z_top: float, offset: float, size: float = 1.0) -> list[Part]:
    """Battlements every ``2 * size`` along ``a``..``b``, shifted ``offset`` metres to the line's left."""
    length = float(np.linalg.norm(b - a))
    along = (b - a) / length
    left = np.array([-along[1], along[0]])
    count = int(length // (2.0 * size))
    first = (length - (2 * count - 1) * size) / 2.0 + size / 2.0
    return [
        box((*(a + along * (first + 2.0 * size * i) + left * offset), z_top + 0.6 * size),
            (size, 0.8 * size, 1.2 * size), _yaw_of(a, b), "merlon")
        for i in range(count)
    ]


# ---------------------------------------------------------------- castle


def _castle_merlons(start: np.ndarray, end: np.ndarray, z_top: float, thickness: float, size: float = 1.0) -> list[Part]:
    """The castle's battlements: axis-aligned blocks of ``size`` metres every ``2 * size`` along the
    wall top from ``start`` to ``end`` (xy; the castle's walls run along x or y), ``thickness`` deep."""
    length = float(np.linalg.norm(end - start))
    along = (end - start) / length
    count = int(length // (2 * size))
    blocks = []
    for i in range(count):
        c = start + along * (size * (2 * i + 1) + (length - 2 * size * count) / 2)
        extent = (size, thickness, size * 1.2) if abs(along[0]) > 0.5 else (thickness, size, size * 1.2)
        blocks.append(box((c[0], c[1], z_top + size * 0.6), extent, label="merlon"))
    return blocks


def _castle_tower(x: float, y: float, radius: float, height: float, roof_height: float) -> list[Part]:
    """Round tower with a conical roof overhanging its wall a little.

    Not :func:`_round_tower` (the shared :func:`~.procedural.cylinder` and
    :func:`~.procedural.frustum`): those are convex hulls, whose caps and base have no centre
    vertex. These are trimesh's own cylinder and cone (24 sections, caps fanned around a centre
    vertex), which the castle was first built from: other vertices and faces would change its mesh
    hash, which keys every benchmark result and ground-truth cache recorded on it."""
    wall = trimesh.creation.cylinder(radius=radius, height=height, sections=24).apply_translation([x, y, height / 2.0])
    roof = trimesh.creation.cone(radius=radius * 1.15, height=roof_height, sections=24).apply_translation([x, y, height])
    return [mesh_part(wall, "tower"), mesh_part(roof, "roof")]


def castle(seed: int = 0) -> PartsScene:
    """A castle on a ground slab: ~40 x 40 m of curtain walls with battlements around a courtyard,
    a gate (a tunnel through the south wall between two gate towers), four round corner towers with
    conical roofs (~20 m to the tip) and a tall keep with a turret. Concave and self-occluding.

    The ground's top face is z = 0. ``seed`` jitters the proportions by up to ~10 %; the same seed
    always gives the same mesh. About 2.3k triangles.
    """
    j = _Jitter(seed)
    half = j(18.0)  # curtain-wall centre line: a square of side 2 * half
    wall_t, wall_h = 2.0, j(10.0)
    gate_w, gate_h = j(5.0), j(6.0)
    tower_r, tower_h, roof_h = j(3.5), j(15.0), j(6.0)
    margin = j(4.0)  # ground around the walls

    # Ground slab, 0.5 m thick, top at z = 0.
    ground = 2 * (half + tower_r + margin)
    parts = [box((0.0, 0.0, -0.25), (ground, ground, 0.5), label="ground")]

    # Curtain walls; the south one (y = -half) is split around the gate and bridged by a lintel.
    side = 2 * half
    parts += [box((0.0, half, wall_h / 2), (side, wall_t, wall_h), label="wall"),  # north
              box((half, 0.0, wall_h / 2), (wall_t, side, wall_h), label="wall"),  # east
              box((-half, 0.0, wall_h / 2), (wall_t, side, wall_h), label="wall")]  # west
    seg = half - gate_w / 2
    for sign in (-1.0, 1.0):
        parts.append(box((sign * (gate_w / 2 + seg / 2), -half, wall_h / 2), (seg, wall_t, wall_h), label="wall"))
    parts.append(box((0.0, -half, (gate_h + wall_h) / 2), (gate_w, wall_t, wall_h - gate_h), label="lintel"))

    corners = [np.array(c, dtype=float) for c in ((-half, -half), (half, -half), (half, half), (-half, half))]
    for a, b in zip(corners, corners[1:] + corners[:1]):
        parts += _castle_merlons(a, b, wall_h, wall_t)

    # Corner towers and two smaller gate towers.
    for cx, cy in corners:
        parts += _castle_tower(cx, cy, tower_r, tower_h, roof_h)
    for sign in (-1.0, 1.0):
        parts += _castle_tower(sign * (gate_w / 2 + 1.8), -half - 1.0, 1.8, wall_h + 3.0, 3.0)

    # Keep: a tall block north of the courtyard centre, with battlements and a corner turret.
    kx, ky = j(12.0), j(10.0)
    kh = j(16.0)
    kc = np.array([0.0, half - wall_t / 2 - ky / 2 - j(3.0)])
    parts.append(box((kc[0], kc[1], kh / 2), (kx, ky, kh), label="keep"))
    keep_corners = [kc + np.array(o) * [kx / 2, ky / 2] for o in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    for a, b in zip(keep_corners, keep_corners[1:] + keep_corners[:1]):
        parts += _castle_merlons(a, b, kh, 1.0, size=0.8)
    tx, ty = keep_corners[1]
    parts += _castle_tower(tx, ty, 1.6, kh + 2.0, 3.5)
    return PartsScene(name="castle", parts=parts)


# ---------------------------------------------------------------- fortress


def _round_tower(x: float, y: float, radius: float, height: float, roof: float) -> list[Part]:
    return [cylinder(x, y, 0.0, radius, height, label="tower"), frustum(x, y, height, 1.2 * radius, 0.0, roof, label="roof")]


def _square_tower(x: float, y: float, half: float, height: float, yaw: float) -> list[Part]:
    """A square tower under an overhanging parapet with battlements (its underside faces down)."""
    parts = [box((x, y, height / 2.0), (2 * half, 2 * half, height), yaw, "tower"),
             box((x, y, height + 0.5), (2 * half + 1.2, 2 * half + 1.2, 1.0), yaw, "parapet")]
    corners = [np.array([x, y]) + _turn(yaw, np.array(c) * (half + 0.6)) for c in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    for a, b in zip(corners, corners[1:] + corners[:1]):
        parts += _merlons(a, b, height + 1.0, 0.0, size=0.8)
    return parts


def _keep(center: np.ndarray, half: float, height: float, yaw: float) -> list[Part]:
    """A tall keep with corbelled corner turrets: they start high up, so their undersides overhang."""
    parts = [box((*center, height / 2.0), (2 * half, 2 * half, height), yaw, "keep"),
             frustum(*center, height, half * np.sqrt(2.0) + 0.8, 0.0, 0.8 * half, 4, yaw + np.pi / 4, "roof")]
    for c in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        tx, ty = center + _turn(yaw, np.array(c) * half)
        parts += [cylinder(tx, ty, height - 6.0, 1.6, 8.0, 12, "turret"),
                  frustum(tx, ty, height + 2.0, 2.0, 0.0, 3.5, 12, label="roof")]
    return parts


def _hall(a: np.ndarray, b: np.ndarray, wall_t: float, depth: float, height: float) -> list[Part]:
    """A hall against the courtyard side of the curtain wall ``a``..``b`` (its left side), under a
    gable roof whose eaves overhang the hall's walls."""
    along = (b - a) / np.linalg.norm(b - a)
    mid = (a + b) / 2.0 + np.array([-along[1], along[0]]) * (wall_t / 2.0 + depth / 2.0)
    length, yaw = 0.5 * float(np.linalg.norm(b - a)), _yaw_of(a, b)
    return [box((*mid, height / 2.0), (length, depth, height), yaw, "hall"),
            gable_roof((*mid, height), length + 1.0, depth + 1.6, 0.5 * depth, yaw)]


def _gate(a: np.ndarray, b: np.ndarray, wall_t: float, wall_h: float, width: float, height: float) -> list[Part]:
    """The curtain wall ``a``..``b`` with a gate passage through its middle between two towers."""
    along = (b - a) / np.linalg.norm(b - a)
    mid, outward = (a + b) / 2.0, np.array([along[1], -along[0]])
    g0, g1 = mid - along * width / 2.0, mid + along * width / 2.0
    parts = [_wall(a, g0, wall_t, 0.0, wall_h), _wall(g1, b, wall_t, 0.0, wall_h),
             _wall(g0, g1, wall_t, height, wall_h, "lintel")]
    for side in (-1.0, 1.0):
        x, y = mid + along * side * (width / 2.0 + 2.2) + outward * 1.0
        parts += _square_tower(x, y, 2.2, wall_h + 4.0, _yaw_of(a, b))
    return parts


def fortress(seed: int = 0, radius: float = 24.0) -> PartsScene:
    """A castle2-style fortress: a 5-7 sided curtain wall (corners ~``radius`` metres from the
    centre) with battlements, round or square corner towers, a gatehouse, halls against the inner
    walls and a keep with corbelled turrets in the courtyard; ~65 x 65 x 30 m by default."""
    j = _Jitter(seed)
    sides = int(j.rng.integers(5, 8))
    angles = np.arange(sides) * 2 * np.pi / sides + j.rng.uniform(-0.15, 0.15, sides) - np.pi / 2
    radii = radius * j.rng.uniform(0.85, 1.15, sides)
    corners = [np.array([r * np.cos(t), r * np.sin(t)]) for r, t in zip(radii, angles)]
    edges = list(zip(corners, corners[1:] + corners[:1]))
    wall_t, wall_h = 2.5, j(0.42 * radius)
    parts = []
    for k, (a, b) in enumerate(edges):
        parts += _gate(a, b, wall_t, wall_h, j(4.5), j(5.5)) if k == 0 else [_wall(a, b, wall_t, 0.0, wall_h)]
        parts += _merlons(a, b, wall_h, -wall_t / 4.0)  # on the outer half of the wall walk
    for (x, y), angle in zip(corners, angles):
        if j.rng.random() < 0.6:
            parts += _round_tower(x, y, j(4.0), wall_h + j(6.0), j(6.0))
        else:
            parts += _square_tower(x, y, j(3.5), wall_h + j(5.0), float(angle))
    for k in j.rng.choice(np.arange(1, sides), size=2, replace=False):
        parts += _hall(*edges[int(k)], wall_t, j(6.0), j(7.0))
    keep_at = np.array([j.rng.uniform(-0.15, 0.15), j.rng.uniform(0.0, 0.2)]) * radius
    parts += _keep(keep_at, j(0.25 * radius), j(0.9 * radius), float(j.rng.uniform(0, np.pi / 2)))
    parts.append(cylinder(keep_at[0] - 0.35 * radius, keep_at[1] - 0.3 * radius, 0.0, 1.2, 1.0, 12, "well"))
    return _on_ground("fortress", parts)


# ---------------------------------------------------------------- cathedral


def _lean_to(x0: float, x1: float, y_eave: float, y_ridge: float, z_eave: float, z_ridge: float) -> Part:
    """A single-slope aisle roof, 0.6 m thick, from its (outer, lower) eave up to the nave wall."""
    section = ((y_eave, z_eave), (y_eave, z_eave - 0.6), (y_ridge, z_ridge), (y_ridge, z_eave - 0.6))
    return convex_part(np.array([[x, y, z] for x in (x0, x1) for y, z in section]), "roof")


def _buttresses(x_bays: np.ndarray, y_wall: float, side: float, aisle_w: float, aisle_h: float, nave_h: float) -> list[Part]:
    """Flying buttresses: a pier outside the aisle per bay and a strut from its top to the nave
    wall. The aisle roof under each strut is seen only from low, close viewpoints."""
    parts, y_pier = [], y_wall + side * (aisle_w + 1.5)
    for x in x_bays:
        parts.append(box((x, y_pier, (aisle_h + 3.0) / 2.0), (1.2, 2.0, aisle_h + 3.0), label="buttress"))
        parts.append(strut((x, y_pier, aisle_h + 2.5), (x, y_wall, nave_h - 3.0), 0.8, "flying buttress"))
    return parts


def _bell_tower(x: float, y: float, radius: float, height: float, galleries: int) -> list[Part]:
    """A round campanile ringed by overhanging gallery ledges, with an open belfry (corner posts
    under a roof slab, seen through from the side only) and a spire."""
    parts = [cylinder(x, y, 0.0, radius, height, 16, "bell tower")]
    for k in range(1, galleries + 1):
        parts.append(cylinder(x, y, k * height / (galleries + 1), radius + 0.7, 0.5, 16, "gallery"))
    for angle in np.arange(4) * np.pi / 2 + np.pi / 4:
        post = (x + 0.8 * radius * np.cos(angle), y + 0.8 * radius * np.sin(angle), height + 3.0)
        parts.append(box(post, (0.8, 0.8, 6.0), label="belfry post"))
    parts.append(cylinder(x, y, height + 6.0, radius + 0.4, 0.6, 16, "belfry roof"))
    parts.append(frustum(x, y, height + 6.6, radius, 0.0, 2.0 * radius, 8, label="spire"))
    return parts


def _apse(x_east: float, half_w: float, height: float) -> list[Part]:
    """A half-round apse on the east end under a half-cone roof that overhangs it by 0.8 m."""
    t = np.linspace(0.0, np.pi, 9)
    arc = np.column_stack([x_east + half_w * np.sin(t), half_w * np.cos(t)])
    eave = np.column_stack([x_east + (half_w + 0.8) * np.sin(t), (half_w + 0.8) * np.cos(t), np.full(9, height)])
    return [prism(arc, 0.0, height, "apse"), convex_part(np.vstack([eave, [[x_east, 0.0, height + 0.5 * half_w]]]), "roof")]


def _crossing(x: float, nave_w: float, nave_h: float, drum_h: float) -> list[Part]:
    """A drum and dome over the crossing of nave and transept."""
    return [cylinder(x, 0.0, nave_h, 0.45 * nave_w, drum_h, 16, "drum"),
            dome(x, 0.0, nave_h + drum_h, 0.5 * nave_w, 0.45 * nave_w)]


def cathedral(seed: int = 0, length: float = 50.0) -> PartsScene:
    """A Latin-cross cathedral ``length`` metres long: a tall nave between lower aisles with lean-to
    roofs, a transept, an apse, a domed crossing, a screen facade, flying buttresses and a
    free-standing bell tower with gallery ledges; gable roofs overhang their walls."""
    j, s = _Jitter(seed), length / 50.0
    nave_w, nave_h, aisle_w, aisle_h = j(12.0 * s), j(20.0 * s), j(6.0 * s), j(11.0 * s)
    x_west, x_east = -length / 2.0, length / 2.0
    x_cross, arm = x_west + j(0.62, 0.05) * length, j(14.0 * s)
    parts = [slab(x_west, -nave_w / 2, x_east, nave_w / 2, 0.0, nave_h, "nave"),
             gable_roof((0.0, 0.0, nave_h), length + 1.5, nave_w + 1.6, j(6.0 * s))]
    for side in (-1.0, 1.0):
        y_wall, x_aisle_end = side * nave_w / 2, x_cross - nave_w / 2
        parts.append(slab(x_west, y_wall, x_aisle_end, y_wall + side * aisle_w, 0.0, aisle_h, "aisle"))
        y_eave = y_wall + side * (aisle_w + 0.8)
        parts.append(_lean_to(x_west - 0.5, x_aisle_end, y_eave, y_wall, aisle_h, aisle_h + 3.0 * s))
        parts += _buttresses(np.arange(x_west + 4.0, x_aisle_end - 2.0, j(6.0 * s)), y_wall, side, aisle_w, aisle_h, nave_h)
    half_transept = nave_w / 2 + arm
    parts.append(slab(x_cross - nave_w / 2, -half_transept, x_cross + nave_w / 2, half_transept, 0.0, nave_h, "transept"))
    parts.append(gable_roof((x_cross, 0.0, nave_h), nave_w + 2 * arm + 1.5, nave_w + 1.6, j(6.0 * s), yaw=np.pi / 2))
    parts += _crossing(x_cross, nave_w, nave_h, j(10.0 * s))
    parts += _apse(x_east, nave_w / 2, 0.75 * nave_h)
    parts.append(slab(x_west - 2.0, -nave_w / 2 - aisle_w, x_west, nave_w / 2 + aisle_w, 0.0, nave_h + j(8.0 * s), "facade"))
    tower_y = j.pick([-1.0, 1.0]) * (nave_w / 2 + aisle_w + j(12.0 * s))
    parts += _bell_tower(x_west + j(0.3) * length, tower_y, j(4.0 * s), j(30.0 * s), 5)
    return _on_ground("cathedral", parts)


# ---------------------------------------------------------------- bridge


def _ravine(gap: float, depth: float, half_y: float, land: float) -> list[Part]:
    """Two plateaus (tops at z = 0) either side of a ravine ``gap`` wide along x, ``depth`` deep."""
    x0, x1 = gap / 2.0, gap / 2.0 + land
    return [slab(-x1, -half_y, -x0, half_y, -depth - 1.0, 0.0, "plateau"),
            slab(x0, -half_y, x1, half_y, -depth - 1.0, 0.0, "plateau"),
            slab(-x0, -half_y, x0, half_y, -depth - 1.0, -depth, "ravine floor")]


def _spandrel_posts(cx: float, radius: float, z_center: float, half_span: float, z_deck: float, half_w: float) -> list[Part]:
    """Open spandrels: pairs of posts from the arch's back up to the deck, seen through from the side."""
    parts = []
    for x in np.arange(cx - half_span + 1.5, cx + half_span - 1.0, 3.0):
        z_back = z_center + np.sqrt(max(radius**2 - (x - cx) ** 2, 0.0)) - 0.5
        if z_deck - z_back > 1.0:
            for y in (-half_w + 0.6, half_w - 0.6):
                parts.append(slab(x - 0.4, y - 0.4, x + 0.4, y + 0.4, z_back, z_deck, "spandrel post"))
    return parts


def _parapets(x0: float, x1: float, half_w: float) -> list[Part]:
    """Posts every 2.5 m under a rail on both deck edges, and two lamps (overhanging heads) per side."""
    parts = []
    for y in (-half_w + 0.15, half_w - 0.15):
        parts += [slab(x - 0.12, y - 0.12, x + 0.12, y + 0.12, 0.0, 1.0, "baluster") for x in np.arange(x0, x1 + 1e-6, 2.5)]
        parts.append(slab(x0, y - 0.15, x1, y + 0.15, 1.0, 1.2, "rail"))
        for x in (x0 + (x1 - x0) / 3.0, x0 + 2.0 * (x1 - x0) / 3.0):
            parts += [cylinder(x, y, 0.0, 0.12, 5.0, 8, "lamp post"),
                      slab(x - 0.4, y - 0.4, x + 0.4, y + 0.4, 5.0, 5.5, "lamp")]
    return parts


def bridge(seed: int = 0, gap: float = 50.0) -> PartsScene:
    """A masonry bridge over a ravine ``gap`` metres wide: 2-3 semicircular or segmental arches of
    voussoir blocks on piers with cutwaters, open spandrels, a deck level with the plateaus,
    parapets and lamps, and boulders on the ravine floor; ~80 x 45 x 25 m by default."""
    j = _Jitter(seed)
    depth, width, spans = j(0.36 * gap), j(7.0), j.pick([2, 3])
    rise_angle, pier_w, thickness, z_deck = j.pick([0.0, 0.4]), 3.0, 1.2, -1.0
    clear = (gap - (spans - 1) * pier_w) / spans
    radius = clear / 2.0 / np.cos(rise_angle)
    z_center = z_deck - 0.3 - thickness - radius
    parts = _ravine(gap, depth, 2.0 * width + 8.0, j(15.0))
    for k in range(spans):
        cx = -gap / 2.0 + k * (clear + pier_w) + clear / 2.0
        parts += arch((cx, 0.0, z_center), radius, thickness, width, blocks=15, rise_angle=rise_angle)
        parts += _spandrel_posts(cx, radius + thickness, z_center, clear / 2.0, z_deck, width / 2.0)
        if k:
            x = cx - clear / 2.0 - pier_w / 2.0
            parts.append(slab(x - pier_w / 2, -width / 2, x + pier_w / 2, width / 2, -depth, z_deck, "pier"))
            cutwater = np.array([[x - pier_w / 2, -width / 2], [x, -width / 2 - 2.0], [x + pier_w / 2, -width / 2],
                                 [x + pier_w / 2, width / 2], [x, width / 2 + 2.0], [x - pier_w / 2, width / 2]])
            parts.append(prism(cutwater, -depth, -depth + 4.0, "cutwater"))
    parts.append(slab(-gap / 2 - 3.0, -width / 2, gap / 2 + 3.0, width / 2, z_deck, 0.0, "deck"))
    parts += _parapets(-gap / 2 - 3.0, gap / 2 + 3.0, width / 2)
    for _ in range(4):
        x, y = j.rng.uniform(-0.45, 0.45) * gap, j.rng.uniform(width, 2.0 * width)
        parts.append(ellipsoid((x, y * j.pick([-1.0, 1.0]), -depth), j.rng.uniform(0.8, 2.0, 3), label="boulder"))
    return PartsScene(name="bridge", parts=parts)


# ---------------------------------------------------------------- lattice tower


def _tower_profile(height: float, base_half: float, top_half: float, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Panel heights [L+1] and half-widths [L+1]: a curved, Eiffel-like taper that narrows fast near
    the ground and slowly near the top."""
    z = height * (np.arange(levels + 1) / levels) ** 1.15
    a = 3.0
    shape = (np.exp(-a * z / height) - np.exp(-a)) / (1.0 - np.exp(-a))
    return z, top_half + (base_half - top_half) * shape


def _truss_panel(c0: list[np.ndarray], c1: list[np.ndarray], leg_t: float, brace_t: float, style: str) -> list[Part]:
    """One storey of the truss between corner rings ``c0`` (below) and ``c1`` (above): legs, the
    upper horizontal ring and the face braces ('x': crossed, 'z': one alternating diagonal)."""
    parts = [strut(a, b, leg_t, "leg") for a, b in zip(c0, c1)]
    for k in range(4):
        parts.append(strut(c1[k], c1[(k + 1) % 4], brace_t, "horizontal"))
        parts.append(strut(c0[k], c1[(k + 1) % 4], brace_t, "brace"))
        if style == "x":
            parts.append(strut(c0[(k + 1) % 4], c1[k], brace_t, "brace"))
    return parts


def lattice_tower(seed: int = 0, height: float = 50.0) -> PartsScene:
    """A truss tower ``height`` metres to its top panel (a small Eiffel tower or pylon): four
    curved legs, horizontal rings and face braces of thin beams, two overhanging platforms, a
    cabin and a mast; ~20 x 20 x 60 m by default. Almost all of it is seen through."""
    j = _Jitter(seed)
    levels, style = int(j.rng.integers(9, 12)), j.pick(["x", "z"])
    z, half = _tower_profile(height, j(0.16 * height), j(0.03 * height), levels)
    rings = [[np.array([sx * h, sy * h, zk]) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))] for zk, h in zip(z, half)]
    base = rings[0]
    parts = [slab(c[0] - 1.5, c[1] - 1.5, c[0] + 1.5, c[1] + 1.5, 0.0, 1.2, "footing") for c in base]
    for k in range(levels):
        leg_t = 0.9 - 0.5 * k / levels
        parts += _truss_panel(rings[k], rings[k + 1], leg_t, 0.3, style)
    for k in sorted(j.rng.choice(np.arange(2, levels - 1), size=2, replace=False)):
        h = half[k] + 1.5  # the platform sticks out past the legs: its underside overhangs
        parts.append(slab(-h, -h, h, h, z[k] - 0.4, z[k], "platform"))
    parts.append(slab(-half[-1] - 0.5, -half[-1] - 0.5, half[-1] + 0.5, half[-1] + 0.5, z[-1], z[-1] + 3.0, "cabin"))
    parts.append(cylinder(0.0, 0.0, z[-1] + 3.0, 0.3, j(0.2 * height), 8, "mast"))
    return _on_ground("lattice_tower", parts)


# ---------------------------------------------------------------- amphitheatre


def _cavea(arena: np.ndarray, outer: np.ndarray, tiers: int, podium_h: float, gap: float) -> list[Part]:
    """Stepped seating: ``tiers`` rings rising outward from a podium wall around the arena, cut by
    four entrances (vomitoria, ``gap`` radians wide) on the axes."""
    parts = [ring((0.0, 0.0), arena, arena + 1.0, 0.0, podium_h, segments=48, label="podium")]
    for i in range(tiers):
        inner = arena + 1.0 + (outer - arena - 1.0) * i / tiers
        for q in range(4):
            theta0 = q * np.pi / 2 + gap / 2
            top = podium_h + 1.1 * (i + 1)
            parts.append(ring((0.0, 0.0), inner, outer, 0.0, top, theta0, theta0 + np.pi / 2 - gap, 12, "seats"))
    return parts


def _arcade_storey(
    inner: np.ndarray, outer: np.ndarray, z0: float, storey_h: float, bays: int, first: int, count: int
) -> list[Part]:
    """One storey of the outer wall: piers, round arch heads of voussoirs over the openings and a
    band above, for ``count`` consecutive bays from bay ``first`` (all ``bays`` for an intact storey)."""
    bay, open_h, parts = 2.0 * np.pi / bays, 0.75 * storey_h, []
    mid = (inner + outer) / 2.0
    for i in range(first, first + count):
        theta = i * bay
        parts.append(ring((0.0, 0.0), inner, outer, z0, z0 + open_h, theta - 0.2 * bay, theta + 0.2 * bay, 1, "pier"))
        if count < bays and i == first + count - 1:
            break  # a ruined storey ends on a pier
        t = theta + 0.5 * bay
        a, b = (mid * np.array([np.cos(u), np.sin(u)]) for u in (t - 0.3 * bay, t + 0.3 * bay))
        r = 0.5 * float(np.linalg.norm(b - a))
        center = mid * np.array([np.cos(t), np.sin(t)])
        parts += arch((*center, z0 + open_h - r - 0.3), r, 0.5, float(outer[0] - inner[0]), _yaw_of(a, b), blocks=4)
    if count == bays:
        parts.append(ring((0.0, 0.0), inner, outer, z0 + open_h, z0 + storey_h, segments=bays, label="band"))
    else:
        theta0 = first * bay - 0.2 * bay
        theta1 = theta0 + (count - 1 + 0.4) * bay
        parts.append(ring((0.0, 0.0), inner, outer, z0 + open_h, z0 + storey_h, theta0, theta1, count, "band"))
    return parts


def amphitheatre(seed: int = 0, radius_x: float = 45.0) -> PartsScene:
    """An elliptical amphitheatre ``2 * radius_x`` metres long: stepped seating around an arena with
    low walls (a ruined hypogeum), an ambulatory behind it reached only through the outer wall's
    arcades (2-3 storeys of arches), and a ruined sector where the top storey is gone."""
    j = _Jitter(seed)
    radii = np.array([radius_x, j(0.82) * radius_x])
    arena, cavea = radii * j(0.45, 0.05), radii - 6.0
    storeys, storey_h, bays = j.pick([2, 3]), j(10.0), 36
    parts = _cavea(arena, cavea, int(j.rng.integers(8, 12)), 3.5, 0.12)
    for y in np.linspace(-0.5, 0.5, 4) * arena[1]:
        parts.append(slab(-0.6 * arena[0], y - 0.4, 0.6 * arena[0], y + 0.4, 0.0, 2.5, "hypogeum wall"))
    ruin_first, ruin_count = int(j.rng.integers(bays)), int(j.rng.integers(bays // 2, bays - 4))
    for k in range(storeys):
        first, count = (ruin_first, ruin_count) if k == storeys - 1 else (0, bays)
        parts += _arcade_storey(radii - 2.5, radii, k * storey_h, storey_h, bays, first, count)
    return _on_ground("amphitheatre", parts)


# ---------------------------------------------------------------- statue


def _plinth(s: float) -> tuple[list[Part], float]:
    """Two steps and a pedestal with a base moulding and an overhanging cornice; returns the parts
    and the height of the pedestal's top."""
    def square(half: float, z0: float, z1: float, label: str) -> Part:
        return slab(-half * s, -half * s, half * s, half * s, z0 * s, z1 * s, label)

    parts = [square(8.0, 0.0, 1.5, "step"), square(6.5, 1.5, 3.0, "step"), square(4.0, 3.0, 13.0, "pedestal"),
             square(4.5, 3.0, 4.0, "moulding"), square(4.8, 12.0, 13.0, "cornice")]
    return parts, 13.0 * s


def _limb(shoulder: np.ndarray, elbow: np.ndarray, hand: np.ndarray, s: float) -> list[Part]:
    return [strut(shoulder, elbow, 0.9 * s, "arm"), strut(elbow, hand, 0.75 * s, "arm"),
            ellipsoid(hand, (0.45 * s,) * 3, label="hand")]


def _arms(pose: str, z_s: float, s: float, j: _Jitter) -> list[Part]:
    """Both arms for a pose: 'torch' (one raised, one holding a tablet), 'open' (both held out
    level: long overhangs) or 'pointing' (one forward, one down); angles jittered by the seed."""
    lift, reach = j(1.0, 0.2), j(1.0, 0.2)
    right, left = np.array([0.0, 2.2 * s, z_s]), np.array([0.0, -2.2 * s, z_s])
    if pose == "torch":
        hand = np.array([0.3 * s, 2.9 * s, z_s + 5.5 * s * lift])
        parts = _limb(right, np.array([0.0, 2.7 * s, z_s + 2.6 * s * lift]), hand, s)
        parts += [cylinder(hand[0], hand[1], hand[2], 0.35 * s, 2.0 * s, 8, "torch"),
                  frustum(hand[0], hand[1], hand[2] + 2.0 * s, 0.7 * s, 0.0, 1.6 * s, 8, label="flame")]
        tablet_hand = np.array([1.6 * s * reach, -1.8 * s, z_s - 1.4 * s])
        parts += _limb(left, np.array([0.8 * s, -2.5 * s, z_s - 2.6 * s]), tablet_hand, s)
        return parts + [box(tablet_hand + [0.2 * s, 0.0, 0.6 * s], (0.5 * s, 1.6 * s, 2.6 * s), yaw=0.3, label="tablet")]
    if pose == "open":
        parts = []
        for shoulder, side in ((right, 1.0), (left, -1.0)):
            elbow = shoulder + [0.0, side * 2.6 * s * reach, 0.1 * s * lift]
            parts += _limb(shoulder, elbow, shoulder + [0.0, side * 5.2 * s * reach, 0.4 * s * lift], s)
        return parts
    parts = _limb(right, right + [1.3 * s * reach, 0.3 * s, -0.4 * s], right + [3.6 * s * reach, 0.5 * s, 0.6 * s * lift], s)
    return parts + _limb(left, left + [0.3 * s, -0.4 * s, -2.6 * s], left + [0.8 * s, -0.5 * s, -5.0 * s], s)


def _cloak(z0: float, z_shoulder: float, s: float) -> Part:
    """A drape from the shoulders to a train on the plinth behind the figure (its -x side)."""
    top = [[-1.2 * s, y, z] for y in (-2.0 * s, 2.0 * s) for z in (z0, z_shoulder)]
    return convex_part(np.array(top + [[-2.6 * s, y, z0] for y in (-2.6 * s, 2.6 * s)]), "cloak")


def statue(seed: int = 0, height: float = 32.0) -> PartsScene:
    """A figure on a plinth, ``height`` metres to the head: stepped base, pedestal with an
    overhanging cornice, a robed body, a cloak at the back, a head (with a spiked crown for the
    torch pose) and arms in one of three poses picked by the seed."""
    j, s = _Jitter(seed), height / 32.0
    parts, z0 = _plinth(s)
    robe_h, torso_h = j(7.5 * s), j(4.0 * s)
    z_s = z0 + robe_h + torso_h
    parts += [frustum(0.0, 0.0, z0, j(2.6 * s), 1.7 * s, robe_h, 12, label="robe"),
              frustum(0.0, 0.0, z0 + robe_h, 1.7 * s, 2.1 * s, torso_h, 12, label="torso"),
              _cloak(z0, z_s, s),
              cylinder(0.0, 0.0, z_s, 0.6 * s, 0.8 * s, 8, "neck")]
    head = np.array([0.0, 0.0, z_s + 1.9 * s])
    parts.append(ellipsoid(head, (0.9 * s, 1.0 * s, 1.2 * s), label="head"))
    pose = j.pick(["torch", "open", "pointing"])
    if pose == "torch":
        for angle in np.linspace(-1.2, 1.2, 7):
            tip = head + s * np.array([1.6 * np.cos(angle), 1.6 * np.sin(angle), 1.9])
            parts.append(strut(head + [0.0, 0.0, 0.8 * s], tip, 0.25 * s, "crown spike"))
    parts += _arms(pose, z_s - 0.4 * s, s, j)
    return _on_ground("statue", parts)
