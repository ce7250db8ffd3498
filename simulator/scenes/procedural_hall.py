"""Drone interiors for the hard tier: a storage and market hall and a basilica church, explored by a
drone on a grid *inside* the building, as in the paper's indoor drone scenes.

Both are closed shells (walls, ceiling and roof on a ground slab whose top is z = 0), so nothing
outside is visible from the grid and the ground truth is the interior alone. What makes them hard
is what hides from a camera in the open middle of the room: the floor and walls under galleries
and lofts, stalls behind their counters, shelves seen only from their aisle, the aisles behind
an arcade of pillars, side chapels seen only through their openings, the upper side of a gallery
floor (seen only from above its balustrade), trusses, chandeliers and a pulpit's sounding board.
A 25 m sensor makes the drone fly the length of the room.

Each generator is ``fn(seed=0, length=...) -> FeatureScene`` with ``flight_box`` and
``flight_spacing`` set: :func:`~.library.load_scene` turns them into the drone grid
(:func:`~.spec.flight_spec`). ``features`` notes ``overhang`` (a free point whose up-ray hits
something below the ceiling), ``gallery`` (a free point above an upper floor: its down-ray meets
that floor above the ground) and ``arcade`` (a free point in an aisle with the direction through
an arch to the nave), for the tests to check against the geometry.
"""

from __future__ import annotations

import numpy as np

from .procedural import arch, box, cylinder, gable_roof, polygon, prism, ring, slab, strut
from .procedural_compound import FeatureScene, Site

INTERIOR_KINDS = ("overhang", "gallery", "arcade")
FLIGHT_MARGIN = 1.0  # metres the flight box keeps inside the walls, floor and ceiling
INTERIOR_RANGE = 25.0
"""Depth range inside, metres: an indoor depth sensor's, short of the far end of the room, so the
drone has to fly down the hall or the nave rather than see it whole from its start."""
INTERIOR_GROUND_MARGIN = 2.0


def _shell(site: Site, x0: float, y0: float, x1: float, y1: float, height: float, wall: float) -> None:
    """Walls round the inner rectangle, a ceiling slab at ``height`` and a gable roof over it."""
    site.parts += [slab(x0 - wall, y0 - wall, x1 + wall, y0, 0.0, height, "wall"),
                   slab(x0 - wall, y1, x1 + wall, y1 + wall, 0.0, height, "wall"),
                   slab(x0 - wall, y0, x0, y1, 0.0, height, "wall"),
                   slab(x1, y0, x1 + wall, y1, 0.0, height, "wall"),
                   slab(x0 - wall, y0 - wall, x1 + wall, y1 + wall, height, height + 0.6, "ceiling")]
    site.parts.append(gable_roof(((x0 + x1) / 2.0, (y0 + y1) / 2.0, height + 0.6), x1 - x0 + 2 * wall + 1.0,
                                 y1 - y0 + 2 * wall + 1.0, 0.3 * (y1 - y0)))


def _gallery(site: Site, x0: float, x1: float, y_wall: float, depth: float, level: float, bays: int) -> None:
    """An upper floor along the wall at ``y_wall`` reaching ``depth`` into the room at ``level``,
    on columns every bay, with a solid balustrade along its edge; notes the overhang under it and
    a point above its floor."""
    side = -np.sign(y_wall)  # into the room
    edge = y_wall + side * depth
    site.parts += [slab(x0, y_wall, x1, edge, level - 0.4, level, "gallery"),
                   slab(x0, edge - side * 0.3, x1, edge, level, level + 1.1, "balustrade")]
    for k in range(1, bays):
        x = x0 + k * (x1 - x0) / bays
        site.parts.append(box((x, edge - side * 0.4, (level - 0.4) / 2.0), (0.7, 0.7, level - 0.4), label="column"))
    x_mid = x0 + (x1 - x0) * (0.5 + 0.5 / bays)
    site.note("overhang", (x_mid, y_wall + side * depth / 2.0, 2.0))
    site.note("gallery", (x_mid, y_wall + side * depth / 2.0, level + 1.5))


def _trusses(site: Site, x0: float, x1: float, y0: float, y1: float, height: float, bays: int) -> None:
    """Roof trusses across the room under the ceiling: a tie beam, a king post and two braces each."""
    tie = height - 2.4
    for k in range(1, bays):
        x = x0 + k * (x1 - x0) / bays
        site.parts += [strut((x, y0, tie), (x, y1, tie), 0.4, "tie beam"),
                       strut((x, 0.0, tie), (x, 0.0, height + 0.1), 0.3, "king post")]
        for y in (y0 + 1.0, y1 - 1.0):
            site.parts.append(strut((x, y, tie), (x, 0.4 * y, height + 0.1), 0.3, "brace"))


def _stalls(site: Site, x0: float, x1: float, y_wall: float, depth: float, bays: int) -> None:
    """Market stalls under a gallery, one per bay: partitions out from the wall and a counter
    across the front, so that a stall's inside is seen only from in front of it, low down."""
    side = -np.sign(y_wall)
    for k in range(bays):
        a, b = x0 + k * (x1 - x0) / bays, x0 + (k + 1) * (x1 - x0) / bays
        if site.rng.random() < 0.2:
            continue
        reach = y_wall + side * (depth - 1.2)
        site.parts += [slab(a + 0.4, y_wall, a + 0.55, reach, 0.0, 2.6, "partition"),
                       slab(a + 0.55, reach - side * 0.6, b - 0.4, reach, 0.0, 1.0, "counter")]
        for _ in range(int(site.rng.integers(1, 4))):  # crates in the stall
            x, y = site.rng.uniform(a + 1.2, b - 1.2), y_wall + side * site.rng.uniform(0.6, depth - 2.6)
            size = site.rng.uniform(0.6, 1.1)
            site.parts.append(box((x, y, size / 2.0), (size, size, size), float(site.rng.uniform(0.0, np.pi)), "crate"))


def _rack(site: Site, x0: float, x1: float, y: float, levels: int, pitch: float = 1.05, half_d: float = 1.2) -> None:
    """A double-sided storage rack along x: a back panel, side frames every ~3 m, shelf boards
    ``pitch`` metres apart (closer than twice the drone's clearance: it cannot fly between them)
    and goods on them; notes the overhang between two boards."""
    top = levels * pitch
    site.parts.append(slab(x0, y - 0.05, x1, y + 0.05, 0.0, top, "rack back"))
    frames = max(2, int(round((x1 - x0) / 3.0)) + 1)
    for x in np.linspace(x0, x1 - 0.12, frames):
        site.parts.append(slab(x, y - half_d, x + 0.12, y + half_d, 0.0, top, "rack frame"))
    for k in range(1, levels + 1):
        site.parts.append(slab(x0, y - half_d, x1, y + half_d, k * pitch - 0.08, k * pitch, "shelf"))
    for k in range(levels):  # goods on the floor and every board but the top one
        for sign in (-1.0, 1.0):
            for _ in range(int(site.rng.integers(2, 6))):
                w, h = site.rng.uniform(0.6, 1.6), site.rng.uniform(0.4, pitch - 0.2)
                x = site.rng.uniform(x0 + w, x1 - w)
                site.parts.append(box((x, y + sign * 0.6, k * pitch + h / 2.0), (w, 1.0, h), label="goods"))
    gap = (x1 - 0.12 - x0) / (frames - 1)  # between the first two frames, in front of the goods
    site.note("overhang", (x0 + 0.06 + gap / 2.0, y + half_d - 0.05, 1.5 * pitch))


def hall(seed: int = 0, length: float = 64.0) -> FeatureScene:
    """A storage and market hall ``length`` metres long inside (~0.5 x as wide, 13-15 m to the
    ceiling): galleries on columns along both long sides with market stalls under them, a loft
    across one end, roof trusses under the ceiling and three rows of double-sided storage racks
    (5-6 m high, ~4 m aisles, a cross aisle) full of goods; ~70 x 39 x 25 m with the ground by
    default. The drone flies inside, on a 4 m grid, with a 25 m sensor."""
    site = Site(seed, INTERIOR_KINDS)
    width, height = site.jitter(0.5 * length), site.jitter(14.0, 0.07)
    x0, x1, y0, y1 = -length / 2.0, length / 2.0, -width / 2.0, width / 2.0
    _shell(site, x0, y0, x1, y1, height, 0.6)
    bays = int(round(length / site.jitter(8.0)))
    depth, level = site.jitter(5.0), site.jitter(5.5)
    for y_wall in (y0, y1):
        _gallery(site, x0, x1, y_wall, depth, level, bays)
        _stalls(site, x0, x1, y_wall, depth, bays)
    loft = site.jitter(4.5)
    end = site.pick([-1.0, 1.0])
    x_wall = x1 if end > 0 else x0
    site.parts += [slab(x_wall - end * loft, y0 + depth, x_wall, y1 - depth, level - 0.4, level, "loft"),
                   slab(x_wall - end * loft, y0 + depth, x_wall - end * (loft - 0.3), y1 - depth, level, level + 1.1, "balustrade")]
    site.note("overhang", (x_wall - end * loft / 2.0, 0.0, 2.0))
    _trusses(site, x0, x1, y0, y1, height, bays)
    spread, cross = site.jitter(6.4, 0.05), site.rng.uniform(-0.15, 0.15) * length
    levels = int(site.rng.integers(5, 7))
    for y in (-spread, 0.0, spread):
        for a, b in ((x0 + loft + 3.0, cross - 1.6), (cross + 1.6, x1 - loft - 3.0)):
            _rack(site, a, b, y, levels)
    box_lo = (x0 + FLIGHT_MARGIN, y0 + FLIGHT_MARGIN, FLIGHT_MARGIN)
    box_hi = (x1 - FLIGHT_MARGIN, y1 - FLIGHT_MARGIN, height - FLIGHT_MARGIN)
    return site.on_ground("hall", INTERIOR_GROUND_MARGIN, kind="indoor", robot="drone", ceiling_z=height,
                          flight_box=(box_lo, box_hi), flight_spacing=4.0, sensor_range=INTERIOR_RANGE)


def _nave_arcade(site: Site, x0: float, x1: float, y: float, aisle: float, bays: int, low: float) -> None:
    """Round pillars along y = ``y`` between nave and aisle, arches springing from them up to the
    aisle ceiling ``low`` (above it the aisle roof is the clerestory wall) and imposts filling the
    arches' haunches; notes an aisle point looking through every fourth arch to the nave."""
    spacing, radius_p, thickness = (x1 - x0) / bays, 0.6, 0.6
    radius = (spacing - 2 * radius_p) / 2.0
    spring = low - radius - thickness
    side = np.sign(y)
    for k in range(bays):
        x = x0 + k * spacing
        if k:
            site.parts += [cylinder(x, y, 0.0, radius_p, spring, 12, "pillar"),
                           box((x, y, (spring + low) / 2.0), (2 * radius_p, 1.0, low - spring), label="impost")]
        site.parts += arch((x + spacing / 2.0, y, spring), radius, thickness, 1.0, blocks=7)
        if k % 4 == 2:  # an even bay: the side chapels open off the odd ones
            site.note("arcade", (x + spacing / 2.0, y + side * aisle / 2.0, 1.5), (0.0, -side, 0.0))


def _apse(site: Site, x: float, half_w: float, height: float, wall: float) -> None:
    """A half-round apse east of ``x``: a curved wall, its ceiling, a raised sanctuary and an altar."""
    site.parts += [ring((x, 0.0), (half_w, half_w), (half_w + wall, half_w + wall), 0.0, height, -np.pi / 2, np.pi / 2, 12, "apse"),
                   prism(polygon(x, 0.0, half_w + wall, 24, -np.pi / 2)[:13], height, height + 0.8, "apse vault")]
    site.parts += [slab(x - 4.0, -half_w + 1.0, x + 0.5 * half_w, half_w - 1.0, 0.0, 0.6, "sanctuary"),
                   box((x + 1.0, 0.0, 1.1), (1.2, 3.0, 1.0), label="altar")]


def _west_loft(site: Site, x_wall: float, half_w: float) -> None:
    """An organ loft across the nave's west end on two columns, with a balustrade and an organ."""
    depth, level = site.jitter(5.0), site.jitter(7.0)
    edge = x_wall + depth
    site.parts += [slab(x_wall, -half_w + 0.5, edge, half_w - 0.5, level - 0.5, level, "loft"),
                   slab(edge - 0.3, -half_w + 0.5, edge, half_w - 0.5, level, level + 1.1, "balustrade"),
                   slab(x_wall, -0.25 * half_w * 2, x_wall + 1.5, 0.25 * half_w * 2, level, level + site.jitter(6.0), "organ")]
    for y in (-0.5 * half_w, 0.5 * half_w):
        site.parts.append(cylinder(edge - 0.6, y, 0.0, 0.4, level - 0.5, 12, "column"))
    site.note("overhang", (x_wall + depth / 2.0, 0.0, 2.0))
    site.note("gallery", (x_wall + 0.65 * depth, 0.7 * half_w, level + 1.5))


def _furnish_nave(site: Site, x0: float, x1: float, half_w: float, top: float, pulpit_x: float) -> None:
    """Pews down both sides of the central aisle, a pulpit under a sounding board against a
    pillar, and chandeliers hanging from the ceiling."""
    for x in np.arange(x0, x1, site.jitter(1.3, 0.05)):
        for sign in (-1.0, 1.0):
            site.parts.append(slab(x, sign * 1.2, x + 0.5, sign * (half_w - 1.2), 0.0, 0.9, "pew"))
    y = half_w - 1.6
    site.parts += [cylinder(pulpit_x, y, 0.0, 0.25, 2.0, 8, "pulpit post"), cylinder(pulpit_x, y, 2.0, 0.9, 1.2, 12, "pulpit"),
                   cylinder(pulpit_x, y, 5.0, 1.3, 0.3, 12, "sounding board"),
                   strut((pulpit_x, y + 1.0, 5.15), (pulpit_x, half_w + 0.1, 5.15), 0.25, "bracket")]
    site.note("overhang", (pulpit_x - 0.6, y, 4.0))
    for x in np.linspace(x0, x1, 4)[1:-1]:
        drop = site.jitter(6.0)
        site.parts += [strut((x, 0.0, top - drop), (x, 0.0, top + 0.1), 0.12, "chain"),
                       cylinder(x, 0.0, top - drop - 0.4, 1.6, 0.4, 12, "chandelier")]
        site.note("overhang", (x + 0.8, 0.0, top - drop - 2.0))


def _aisle_wall(site: Site, x0: float, x1: float, y_in: float, y_out: float, low: float, bays: int) -> None:
    """The outer wall of an aisle, opened every other bay into a side chapel: a small room behind
    the wall (its own walls, ceiling and altar) seen only through its arch-high opening from the
    aisle in front of it; notes the overhang under each opening's lintel."""
    side, spacing = np.sign(y_out - y_in), (x1 - x0) / bays
    depth, height, opening = site.jitter(4.5), site.jitter(5.5), site.jitter(4.5)
    edges, x = [], x0
    for k in range(1, bays - 1, 2):
        a, b = x0 + k * spacing + 0.8, x0 + (k + 1) * spacing - 0.8
        edges.append((x, a))
        x = b
        y_back = y_out + side * depth
        site.parts += [slab(a, y_in, b, y_out, opening, low, "lintel"),
                       slab(a - 0.6, y_out, a, y_back, 0.0, height, "chapel wall"),
                       slab(b, y_out, b + 0.6, y_back, 0.0, height, "chapel wall"),
                       slab(a - 0.6, y_back, b + 0.6, y_back + side * 0.6, 0.0, height, "chapel wall"),
                       slab(a - 0.6, y_out, b + 0.6, y_back + side * 0.6, height, height + 0.5, "chapel ceiling"),
                       box(((a + b) / 2.0, y_back - side * 0.6, 0.6), (2.0, 1.0, 1.2), label="altar")]
        site.note("overhang", ((a + b) / 2.0, (y_in + y_out) / 2.0, opening - 1.5))
    edges.append((x, x1))
    site.parts += [slab(a, y_in, b, y_out, 0.0, low, "aisle wall") for a, b in edges]


def church(seed: int = 0, length: float = 54.0) -> FeatureScene:
    """A basilica ``length`` metres long inside: a nave (~12 m wide, ~20 m high) between two lower
    aisles (~6 m wide, ~9 m high) behind arcades of round pillars and arches, a clerestory wall
    above them, side chapels off the aisles every other bay, a half-round apse with a raised
    sanctuary, an organ loft on columns across the west end, pews, a pulpit and chandeliers;
    ~67 x 41 x 26 m with the ground by default. The drone flies in the nave and aisles, on a
    3.5 m grid with a 25 m sensor (the space above the aisles is solid; the chapels lie outside
    its box)."""
    site = Site(seed, INTERIOR_KINDS)
    nave, aisle, top = site.jitter(12.0), site.jitter(6.0), site.jitter(20.0)
    low, wall = site.jitter(9.0), 1.0
    bays = int(round(length / site.jitter(5.5)))
    x0, x1, half_w = -length / 2.0, length / 2.0, nave / 2.0
    outer = half_w + aisle + 0.5
    # Solids that meet do so across whole faces or not at all (see procedural_compound.GAP): the
    # aisle roofs run through the west wall's ends and include the clerestory wall.
    site.parts += [slab(x0 - wall, -outer - wall, x0, outer + wall, 0.0, low, "west wall"),
                   slab(x0 - wall, -half_w + 0.5, x0, half_w - 0.5, low, top, "west wall")]
    for sign in (-1.0, 1.0):
        y_in, y_out = sign * outer, sign * (outer + wall)
        _aisle_wall(site, x0, x1 + wall, y_in, y_out, low, bays)
        site.parts += [slab(x1, sign * (half_w + 0.5), x1 + wall, y_in, 0.0, low, "aisle end wall"),
                       slab(x0 - wall, sign * (half_w - 0.5), x1 + wall, y_out, low, top + 0.8, "aisle roof")]
        _nave_arcade(site, x0, x1, sign * half_w, aisle, bays, low)
    site.parts.append(slab(x0 - wall, -half_w + 0.5, x1, half_w - 0.5, top, top + 0.8, "nave ceiling"))
    site.parts.append(gable_roof((0.5 * wall, 0.0, top + 0.8), length + 3 * wall, nave + 2.0 + 2 * wall, 0.5 * nave))
    _apse(site, x1, half_w + 0.5, top, wall)
    _west_loft(site, x0, half_w)
    pulpit_x = x0 + (x1 - x0) * int(round(bays * site.rng.uniform(0.55, 0.7))) / bays  # against a pillar
    _furnish_nave(site, x0 + 8.0, x1 - 6.0, half_w, top, pulpit_x)
    box_lo = (x0 + FLIGHT_MARGIN, -outer + FLIGHT_MARGIN, FLIGHT_MARGIN)
    box_hi = (x1 - FLIGHT_MARGIN, outer - FLIGHT_MARGIN, top - FLIGHT_MARGIN)
    return site.on_ground("church", INTERIOR_GROUND_MARGIN, kind="indoor", robot="drone", ceiling_z=top,
                          flight_box=(box_lo, box_hi), flight_spacing=3.5, sensor_range=INTERIOR_RANGE)
