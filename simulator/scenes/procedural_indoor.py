"""Indoor multi-room floors in AiMDoom-like difficulty levels, as :class:`~.procedural.PartsScene`.

A floor is a rectangle cut by recursive subdivision into rooms and corridor strips; every boundary
two cells share becomes a wall, and doors are put in those walls along a random spanning tree of
the cells (plus a few extra doors, more of them onto corridors, so the plan has loops). Because
the doors follow a spanning tree, every room is reachable by construction; the plan keeps the
door graph so tests can check it.

Furniture stays out of a free lane along every wall (shelves stand against walls, tables, crates
and pillars only in each room's middle), so a robot can always walk around a room from one door
to the next. The floor top is z = 0 and the ceiling slab's underside is the wall height (~3 m).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .procedural import Part, PartsScene, slab

WALL_T = 0.2  # wall thickness, metres, centred on the cell boundary
DOOR_W, DOOR_H = 1.0, 2.1
MIN_ROOM = 3.0  # shortest side of a room
LANE = 1.3  # furniture-free margin from a wall's centre line, except shelves against it
CAMERA_HEIGHT = 1.4


@dataclass(frozen=True)
class Level:
    """How big and busy a difficulty level is."""

    size: tuple[float, float]  # floor outline, metres
    rooms: int  # target number of rooms (corridors not counted)
    corridors: int
    furniture: tuple[int, int]  # items tried per room, low..high
    pillar_chance: float  # chance that a room big enough gets a row of pillars


LEVELS = {
    "simple": Level((14.0, 10.0), 4, 0, (1, 2), 0.0),
    "normal": Level((22.0, 15.0), 8, 1, (2, 3), 0.25),
    "hard": Level((30.0, 21.0), 13, 2, (3, 5), 0.4),
    "insane": Level((40.0, 27.0), 20, 3, (4, 7), 0.6),
}


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle, metres."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def size(self) -> np.ndarray:
        return np.array([self.x1 - self.x0, self.y1 - self.y0])

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0])

    def shrunk(self, margin: float) -> "Rect":
        return Rect(self.x0 + margin, self.y0 + margin, self.x1 - margin, self.y1 - margin)

    def overlaps(self, other: "Rect", clearance: float = 0.0) -> bool:
        return not (self.x1 + clearance <= other.x0 or other.x1 + clearance <= self.x0
                    or self.y1 + clearance <= other.y0 or other.y1 + clearance <= self.y0)


@dataclass(frozen=True)
class Boundary:
    """The stretch of wall two cells share: along ``axis`` ('x': a wall running in x at y =
    ``at``; 'y': running in y at x = ``at``) from ``lo`` to ``hi``."""

    cells: tuple[int, int]
    axis: str
    at: float
    lo: float
    hi: float


@dataclass(frozen=True)
class Door:
    cells: tuple[int, int]
    center: tuple[float, float]  # on the wall's centre line, metres
    axis: str  # the wall's direction
    width: float


@dataclass
class FloorPlan:
    """Cells (rooms and corridors) tiling the outline, the doors between them, and furniture
    footprints; the connectivity tests read it."""

    outline: Rect
    cells: list[Rect]
    corridor: list[bool]
    doors: list[Door] = field(default_factory=list)
    furniture: list[Rect] = field(default_factory=list)
    pillars: list[Rect] = field(default_factory=list)
    wall_height: float = 3.0

    @property
    def rooms(self) -> list[Rect]:
        return [cell for cell, is_corridor in zip(self.cells, self.corridor) if not is_corridor]

    def is_connected(self) -> bool:
        """Whether every cell can be reached from cell 0 through doors."""
        reached, frontier = {0}, [0]
        while frontier:
            here = frontier.pop()
            for a, b in (door.cells for door in self.doors):
                for there in ((b,) if a == here else (a,) if b == here else ()):
                    if there not in reached:
                        reached.add(there)
                        frontier.append(there)
        return len(reached) == len(self.cells)


# ---------------------------------------------------------------- layout


def _split(cell: Rect, rng: np.random.Generator) -> tuple[Rect, Rect] | None:
    """Cut a cell across its longer side at 35-65 % (snapped to 10 cm), or None if too small."""
    longer = int(np.argmax(cell.size))
    if cell.size[longer] < 2.0 * MIN_ROOM:
        return None
    lo = (cell.x0, cell.y0)[longer]
    length = cell.size[longer]
    cut = lo + round(float(np.clip(rng.uniform(0.35, 0.65) * length, MIN_ROOM, length - MIN_ROOM)), 1)
    if longer == 0:
        return Rect(cell.x0, cell.y0, cut, cell.y1), Rect(cut, cell.y0, cell.x1, cell.y1)
    return Rect(cell.x0, cell.y0, cell.x1, cut), Rect(cell.x0, cut, cell.x1, cell.y1)


def _corridor_split(cell: Rect, width: float, along: int, rng: np.random.Generator) -> tuple[Rect, Rect, Rect] | None:
    """Cut a strip ``width`` wide running the whole cell along axis ``along`` (0: x, 1: y):
    (side, corridor, side), or None if the sides would be narrower than a room."""
    across = 1 - along
    span = cell.size[across]
    if span < 2.0 * MIN_ROOM + width:
        return None
    lo = (cell.x0, cell.y0)[across]
    a = lo + round(float(rng.uniform(MIN_ROOM, span - MIN_ROOM - width)), 1)
    if across == 1:
        return (Rect(cell.x0, cell.y0, cell.x1, a), Rect(cell.x0, a, cell.x1, a + width),
                Rect(cell.x0, a + width, cell.x1, cell.y1))
    return (Rect(cell.x0, cell.y0, a, cell.y1), Rect(a, cell.y0, a + width, cell.y1),
            Rect(a + width, cell.y0, cell.x1, cell.y1))


def _subdivide(outline: Rect, level: Level, rng: np.random.Generator) -> tuple[list[Rect], list[bool]]:
    """Corridors first, each cut from the biggest cell, the first along the outline's longer side
    (so it grows with the level) and the next ones alternating direction; then rooms: the cell to
    cut next is drawn with probability ~ area^2 among those that can still be cut."""
    cells, corridor = [outline], [False]
    main_axis = int(np.argmax(outline.size))
    for n in range(level.corridors):
        k = max((i for i in range(len(cells)) if not corridor[i]), key=lambda i: float(np.prod(cells[i].size)))
        along = main_axis if n % 2 == 0 else 1 - main_axis
        pieces = _corridor_split(cells[k], float(rng.uniform(1.8, 2.2)), along, rng)
        if pieces is not None:
            cells[k:k + 1], corridor[k:k + 1] = list(pieces), [False, True, False]
    while sum(not c for c in corridor) < level.rooms:
        options = [i for i in range(len(cells)) if not corridor[i] and np.max(cells[i].size) >= 2.0 * MIN_ROOM]
        if not options:
            break
        weights = np.array([np.prod(cells[i].size) ** 2 for i in options])
        k = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        cells[k:k + 1], corridor[k:k + 1] = list(_split(cells[k], rng)), [False, False]
    return cells, corridor


def _boundaries(cells: list[Rect]) -> list[Boundary]:
    """Every stretch of boundary two cells share (cells tile the outline, so these are all the
    inner walls)."""
    found = []
    for i, a in enumerate(cells):
        for j in range(i + 1, len(cells)):
            b = cells[j]
            for at_a, at_b, axis, lo, hi in (
                (a.x1, b.x0, "y", max(a.y0, b.y0), min(a.y1, b.y1)), (a.x0, b.x1, "y", max(a.y0, b.y0), min(a.y1, b.y1)),
                (a.y1, b.y0, "x", max(a.x0, b.x0), min(a.x1, b.x1)), (a.y0, b.y1, "x", max(a.x0, b.x0), min(a.x1, b.x1)),
            ):
                if abs(at_a - at_b) < 1e-6 and hi - lo > 1e-6:
                    found.append(Boundary((i, j), axis, at_a, lo, hi))
    return found


def _door_in(boundary: Boundary, rng: np.random.Generator) -> Door:
    """A door at a random place along ``boundary``, clear of the walls that meet its ends."""
    margin = WALL_T / 2.0 + 0.2 + DOOR_W / 2.0
    u = float(rng.uniform(boundary.lo + margin, boundary.hi - margin))
    center = (u, boundary.at) if boundary.axis == "x" else (boundary.at, u)
    return Door(boundary.cells, center, boundary.axis, DOOR_W)


def _place_doors(boundaries: list[Boundary], corridor: list[bool], n_cells: int, rng: np.random.Generator) -> list[Door]:
    """Doors along a random spanning tree of the cells (Kruskal on shuffled boundaries), then extra
    doors: 60 % of the remaining boundaries onto a corridor, 15 % of the others."""
    fits = [b for b in boundaries if b.hi - b.lo >= DOOR_W + WALL_T + 0.4]
    parent = list(range(n_cells))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    doors = []
    for k in rng.permutation(len(fits)):
        a, b = (root(c) for c in fits[k].cells)
        onto_corridor = corridor[fits[k].cells[0]] or corridor[fits[k].cells[1]]
        if a != b:
            parent[a] = b
            doors.append(_door_in(fits[k], rng))
        elif rng.random() < (0.6 if onto_corridor else 0.15):
            doors.append(_door_in(fits[k], rng))
    if len({root(i) for i in range(n_cells)}) != 1:
        raise RuntimeError("the floor plan cannot be connected by doors; its cells are too small")
    return doors


# ---------------------------------------------------------------- geometry


def _wall(boundary: Boundary, door: Door | None, height: float) -> list[Part]:
    """One inner wall, extended by half a thickness at both ends to close the junctions, with a
    door gap under a lintel if it has a door."""
    def piece(u0: float, u1: float, z0: float, z1: float, label: str) -> Part:
        t = WALL_T / 2.0
        if boundary.axis == "x":
            return slab(u0, boundary.at - t, u1, boundary.at + t, z0, z1, label)
        return slab(boundary.at - t, u0, boundary.at + t, u1, z0, z1, label)

    lo, hi = boundary.lo - WALL_T / 2.0, boundary.hi + WALL_T / 2.0
    if door is None:
        return [piece(lo, hi, 0.0, height, "wall")]
    u = door.center[0] if boundary.axis == "x" else door.center[1]
    d0, d1 = u - door.width / 2.0, u + door.width / 2.0
    return [piece(lo, d0, 0.0, height, "wall"), piece(d1, hi, 0.0, height, "wall"), piece(d0, d1, DOOR_H, height, "lintel")]


def _shell(outline: Rect, height: float) -> list[Part]:
    """Outer walls, the floor slab (top at z = 0) and the ceiling slab (underside at ``height``)."""
    o, t = outline, WALL_T / 2.0
    return [
        slab(o.x0 - t, o.y0 - t, o.x1 + t, o.y1 + t, -0.2, 0.0, "floor"),
        slab(o.x0 - t, o.y0 - t, o.x1 + t, o.y1 + t, height, height + 0.2, "ceiling"),
        slab(o.x0 - t, o.y0 - t, o.x1 + t, o.y0 + t, 0.0, height, "outer wall"),
        slab(o.x0 - t, o.y1 - t, o.x1 + t, o.y1 + t, 0.0, height, "outer wall"),
        slab(o.x0 - t, o.y0 - t, o.x0 + t, o.y1 + t, 0.0, height, "outer wall"),
        slab(o.x1 - t, o.y0 - t, o.x1 + t, o.y1 + t, 0.0, height, "outer wall"),
    ]


def _table(r: Rect) -> list[Part]:
    """A table top on four legs: the floor under it is seen only from low down."""
    legs = [slab(x - 0.03, y - 0.03, x + 0.03, y + 0.03, 0.0, 0.72, "table leg")
            for x in (r.x0 + 0.08, r.x1 - 0.08) for y in (r.y0 + 0.08, r.y1 - 0.08)]
    return legs + [slab(r.x0, r.y0, r.x1, r.y1, 0.72, 0.77, "table top")]


def _shelf(r: Rect, height: float, back: str) -> list[Part]:
    """An open shelf unit: back panel on side ``back`` ('x0', 'x1', 'y0', 'y1'), two sides and four
    boards; what stands on the boards is seen from in front only."""
    t = 0.04
    parts = [slab(r.x0, r.y0, r.x1, r.y1, z, z + t, "shelf board") for z in np.linspace(0.1, height - t, 4)]
    if back in ("x0", "x1"):
        x = r.x0 if back == "x0" else r.x1 - t
        parts += [slab(x, r.y0, x + t, r.y1, 0.0, height, "shelf back"),
                  slab(r.x0, r.y0, r.x1, r.y0 + t, 0.0, height, "shelf side"),
                  slab(r.x0, r.y1 - t, r.x1, r.y1, 0.0, height, "shelf side")]
    else:
        y = r.y0 if back == "y0" else r.y1 - t
        parts += [slab(r.x0, y, r.x1, y + t, 0.0, height, "shelf back"),
                  slab(r.x0, r.y0, r.x0 + t, r.y1, 0.0, height, "shelf side"),
                  slab(r.x1 - t, r.y0, r.x1, r.y1, 0.0, height, "shelf side")]
    return parts


def _door_zones(doors: list[Door]) -> list[Rect]:
    """Where no shelf may stand: 1.2 m either side of each door, a little wider than the door."""
    zones = []
    for door in doors:
        x, y = door.center
        half, depth = door.width / 2.0 + 0.3, 1.2
        hx, hy = (half, depth) if door.axis == "x" else (depth, half)
        zones.append(Rect(x - hx, y - hy, x + hx, y + hy))
    return zones


def _shelf_against_wall(room: Rect, rng: np.random.Generator) -> tuple[Rect, str] | None:
    """A shelf footprint against a random wall of ``room`` (0.4 m deep), or None if it does not fit."""
    side = ("x0", "x1", "y0", "y1")[int(rng.integers(4))]
    length = float(rng.uniform(1.2, 2.4))
    inner = room.shrunk(WALL_T / 2.0 + 0.05)
    along = inner.size[1] if side in ("x0", "x1") else inner.size[0]
    if along < length + 0.2:
        return None
    u = float(rng.uniform(0.1, along - length - 0.1))
    if side == "x0":
        return Rect(inner.x0, inner.y0 + u, inner.x0 + 0.4, inner.y0 + u + length), side
    if side == "x1":
        return Rect(inner.x1 - 0.4, inner.y0 + u, inner.x1, inner.y0 + u + length), side
    if side == "y0":
        return Rect(inner.x0 + u, inner.y0, inner.x0 + u + length, inner.y0 + 0.4), side
    return Rect(inner.x0 + u, inner.y1 - 0.4, inner.x0 + u + length, inner.y1), side


def _in_the_middle(room: Rect, size: np.ndarray, rng: np.random.Generator) -> Rect | None:
    """A footprint of ``size`` at a random place in the room's middle (at least ``LANE`` from its walls)."""
    middle = room.shrunk(LANE)
    room_left = middle.size - size
    if np.any(room_left < 0.0):
        return None
    x, y = middle.x0 + rng.uniform(0.0, room_left[0]), middle.y0 + rng.uniform(0.0, room_left[1])
    return Rect(float(x), float(y), float(x + size[0]), float(y + size[1]))


def _furnish(room: Rect, count: int, zones: list[Rect], plan: FloorPlan, rng: np.random.Generator) -> list[Part]:
    """Up to ``count`` items (shelves, tables, crates) in one room; an item that would overlap
    another item or a pillar, or (for shelves) a door zone, is dropped rather than moved."""
    parts, taken = [], [p for p in plan.pillars if room.overlaps(p)]
    first_new = len(taken)
    for _ in range(count):
        kind = ("shelf", "table", "crate")[int(rng.choice(3, p=[0.4, 0.4, 0.2]))]
        if kind == "shelf":
            found = _shelf_against_wall(room, rng)
            if found is None or any(found[0].overlaps(z) for z in zones):
                continue
            footprint = found[0]
        else:
            size = rng.uniform((1.2, 0.8), (2.0, 1.2)) if kind == "table" else rng.uniform(0.5, 1.1, 2)
            footprint = _in_the_middle(room, size[::-1] if rng.random() < 0.5 else size, rng)
            if footprint is None:
                continue
        if any(footprint.overlaps(other, 0.3) for other in taken):
            continue
        taken.append(footprint)
        if kind == "shelf":
            parts += _shelf(footprint, float(rng.uniform(1.8, 2.1)), found[1])
        elif kind == "table":
            parts += _table(footprint)
        else:
            f = footprint
            parts.append(slab(f.x0, f.y0, f.x1, f.y1, 0.0, float(rng.uniform(0.4, 1.2)), "crate"))
    plan.furniture += taken[first_new:]
    return parts


def _pillars(room: Rect, height: float, plan: FloorPlan) -> list[Part]:
    """A row of square pillars along a big room's long axis, inside its middle."""
    middle = room.shrunk(LANE + 0.3)
    if np.min(middle.size) < 0.0 or np.max(room.size) < 7.0:
        return []
    count = int(np.max(room.size) // 3.5)
    c = room.center
    along = np.linspace(0.0, 1.0, count + 2)[1:-1]
    if room.size[0] >= room.size[1]:
        centers = [(middle.x0 + f * middle.size[0], c[1]) for f in along]
    else:
        centers = [(c[0], middle.y0 + f * middle.size[1]) for f in along]
    feet = [Rect(x - 0.2, y - 0.2, x + 0.2, y + 0.2) for x, y in centers]
    plan.pillars += feet
    return [slab(f.x0, f.y0, f.x1, f.y1, 0.0, height, "pillar") for f in feet]


def indoor_floor(seed: int = 0, level: str = "normal") -> PartsScene:
    """A multi-room floor at a difficulty ``level`` ('simple', 'normal', 'hard', 'insane'): higher
    levels have a bigger outline, more rooms, more and longer corridors, more furniture and more
    pillars. Walls ~3 m high with 1 m doors; explore it with a planar robot at 1.4 m."""
    if level not in LEVELS:
        raise ValueError(f"level must be one of {sorted(LEVELS)}, got {level!r}")
    spec, rng = LEVELS[level], np.random.default_rng(seed)
    width, depth = (float(v * rng.uniform(0.92, 1.08)) for v in spec.size)
    height = round(float(rng.uniform(2.8, 3.2)), 2)
    outline = Rect(-width / 2.0, -depth / 2.0, width / 2.0, depth / 2.0)
    cells, corridor = _subdivide(outline, spec, rng)
    boundaries = _boundaries(cells)
    plan = FloorPlan(outline, cells, corridor, wall_height=height)
    plan.doors = _place_doors(boundaries, corridor, len(cells), rng)
    door_of = {door.cells: door for door in plan.doors}
    parts = _shell(outline, height)
    for boundary in boundaries:
        parts += _wall(boundary, door_of.get(boundary.cells), height)
    zones = _door_zones(plan.doors)
    for cell, is_corridor in zip(cells, corridor):
        if is_corridor:
            continue
        if rng.random() < spec.pillar_chance:
            parts += _pillars(cell, height, plan)
        parts += _furnish(cell, int(rng.integers(spec.furniture[0], spec.furniture[1] + 1)), zones, plan, rng)
    return PartsScene(name=f"indoor_{level}", parts=parts, kind="indoor", robot="planar", floor_z=0.0,
                      ceiling_z=height, camera_height=CAMERA_HEIGHT, plan=plan)
